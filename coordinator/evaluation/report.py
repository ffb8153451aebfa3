"""Evaluation of a tracks file against a sequence: the report and its text form."""
from __future__ import annotations

import numpy as np

from common.sequence import Sequence
from common.tracks import load_tracks

from coordinator.evaluation.metrics import GestureClassifier, evaluate_tracks


def evaluate_files(tracks_path: str, seq_dir: str, classifier_path: str | None = None,
                   threshold: float = 2.5) -> dict:
    from coordinator.evaluation.video import check_same_take

    tracks = load_tracks(tracks_path)
    seq = Sequence.open(seq_dir)
    check_same_take(tracks, tracks_path, seq)
    truth = seq.truth()
    clf = GestureClassifier.load(classifier_path) if classifier_path else None
    report = evaluate_tracks(tracks.frames, tracks.poses, tracks.keypoints3d,
                             labels=seq.labels() if clf is not None else None,
                             truth=(truth.frames, truth.poses, truth.keypoints3d) if truth is not None else None,
                             classifier=clf, threshold=threshold)
    report["tracks"] = str(tracks_path)
    report["sequence"] = str(seq_dir)
    report["complete"] = bool(tracks.complete)
    report["units"] = seq.info.units  # of the keypoint errors (None: the sequence does not say)
    report["truth_file"] = truth is not None
    report["mean_ess"] = float(np.nanmean(tracks.ess)) if len(tracks) else None
    report["mean_chamfer"] = float(np.nanmean(tracks.chamfer)) if len(tracks) else None
    return report


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.1f}%"


def format_report(report: dict) -> str:
    lines = [f"frames tracked: {report['n_frames']}" + ("" if report.get("complete", True) else " (incomplete run)")]
    cls = report.get("classification")
    if cls:
        lines.append(f"gesture accuracy: {_pct(cls.get('accuracy'))} of {cls.get('n_labelled')} labelled frames")
    elif "units" in report:  # from evaluate_files
        lines.append("gesture accuracy: not scored (no --classifier)")
    tr = report.get("truth")
    if not tr and report.get("truth_file") is False:
        lines.append(f"keypoint errors: not scored ({report.get('sequence', 'the sequence')} has no truth.npz)")
    if tr:
        d = np.asarray([np.nan if v is None else v for v in tr.get("max_keypoint_distance", [])], dtype=float)
        if d.size:
            lines.append(f"max keypoint distance per frame: median {np.nanmedian(d):.2f}, "
                         f"90th percentile {np.nanpercentile(d, 90):.2f}, worst {np.nanmax(d):.2f}")
        lines.append(f"frames under {report['threshold']:g}: {_pct(tr.get('share_under_threshold'))}")
        rk, rj = tr.get("rms_keypoint_error"), tr.get("rms_joint_error")
        if rk is not None:
            lines.append(f"RMS keypoint error: {rk:.2f} {report.get('units') or 'world units'}")
        if rj is not None:
            lines.append(f"RMS joint error: {rj:.2f} (degrees and world units together, as the seed's)")
    if report.get("mean_ess") is not None:
        lines.append(f"mean ESS {report['mean_ess']:.1f}, mean chamfer of the estimate {report['mean_chamfer']:.2f}")
    return "\n".join(lines)


def plot_report(report: dict, path: str) -> None:
    """Per-frame maximum keypoint distance against the threshold, and the ESS, as a PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.atomic import atomic_write_bytes

    tr = report.get("truth") or {}
    frames = tr.get("frames") or []
    dist = [np.nan if v is None else v for v in (tr.get("max_keypoint_distance") or [])]
    fig, ax = plt.subplots(figsize=(10, 3.2), dpi=110)
    if frames and dist:
        ax.plot(frames, dist, lw=1.0, color="tab:blue", label="max keypoint distance")
        ax.axhline(report["threshold"], color="tab:red", lw=1.0, ls="--",
                   label=f"threshold {report['threshold']:g} ({_pct(tr.get('share_under_threshold'))} under)")
        ax.set_ylabel("world units")
    else:
        ax.text(0.5, 0.5, "no ground truth for these frames", ha="center", va="center", transform=ax.transAxes)
    cls = report.get("classification") or {}
    if cls.get("accuracy") is not None:
        ax.set_title(f"gesture accuracy {_pct(cls['accuracy'])} of {cls.get('n_labelled')} labelled frames")
    ax.set_xlabel("frame")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
