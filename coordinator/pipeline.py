"""``phalanx pipeline TRAIN TEST --out DIR``: the seed's whole protocol on a captured data set.

Steps, each writing one product into DIR and skipped when it is already there
(so an interrupted pipeline continues where it stopped):

1. segmenter.npz    skin histograms from TRAIN's masks (rgb sequences only; seed 3.1)
2. calibration.toml the cameras from TRAIN's keypoints (only with --calibrate-cameras; eq. 3.1)
3. hand_keypoints.toml the hand's lengths and joints from TRAIN's keypoints (eq. 3.5)
4. truth_train.npz  TRAIN's ground truth (seed 3.5, eq. 3.6) with that hand, the
                    forearm cut out of every silhouette at each frame's pose (``wrist_cut``)
5. hand.toml        the hand the test take is tracked with: with ``fit_shape``, the
                    widths the silhouettes see (capsule radii, palm thickness, knuckle
                    and wrist width) fitted to TRAIN's silhouettes at those poses
                    (``calibration.shape``); without, the keypoint hand
6. motion.npz       the motion model (eq. 4.8-4.10) on the truth
7. classifier.npz   the rock/paper/scissors SVM (4.1) on the labelled truth poses
8. tracks.npz       TEST tracked from its first-frame keypoints, with the cut and
                    every candidate's own forearm (``forearm``)
9. report.json      the evaluation, with summary.md and overlay images

Eq. 3.5 sees only keypoints, so it leaves every width at Buchholz's
defaults; a user's hand is never those, and the silhouette term of every
later step (the tracker's likelihood, eq. 2.11) would pull correct poses
towards a silhouette that is not the hand's.  The widths are fitted after
the truth because they need poses; the truth is not solved again with them
(it would double the pipeline's longest step).  Fitted at poses solved
without the forearm cut, the widths made the foreign renderer's test take
worse (the poses carried the silhouette bias the widths should remove);
fitted at poses solved with it, they bring the tracked keypoints nearer the
truth (README, "Results"), so the fit is on by default.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

__all__ = ["run_pipeline", "STEPS", "PIPELINE_WRIST_CUT", "PIPELINE_FOREARM"]

# The forearm that every camera sees beyond the wrist, and the model lacks.
# Cut out of the training take's silhouettes at each frame's pose, it no
# longer pulls the solved poses along the arm (on the foreign renderer's
# 350-frame training take: 1.90 -> 0.50 cm from the true keypoints); in
# tracking, the cut and each candidate's own forearm together (README,
# "Results").  World units (cm) proximal of the wrist; None: off.
PIPELINE_WRIST_CUT = 1.5
PIPELINE_FOREARM = 1.5

STEPS = ("segmenter", "cameras", "hand", "truth", "shape", "motion", "classifier", "track", "report")


def _test_view(test_dir: Path, calibration: Path, view: Path) -> Path:
    """TEST seen through other cameras: a folder of links to TEST's files with our calibration.toml."""
    from common.atomic import atomic_write_bytes

    view.mkdir(parents=True, exist_ok=True)
    for entry in test_dir.iterdir():
        if entry.name == "calibration.toml":
            continue
        link = view / entry.name
        if not link.exists() and not link.is_symlink():
            os.symlink(entry.resolve(), link)
    target = view / "calibration.toml"
    atomic_write_bytes(target, calibration.read_bytes())
    return view


def run_pipeline(train_dir: str | Path, test_dir: str | Path, out_dir: str | Path,
                 calibrate_cameras_too: bool = False, segmenter_from_masks: bool | None = None,
                 particles: int = 256, repeat: int = 5, gamma: float = 6.0, seed: int = 0,
                 refine: int = 3, truth_particles: int = 64, truth_passes: int = 6, truth_iterations: int = 20,
                 truth_smooth: float = 2.0, fit_shape: bool = True, shape_frames: int = 40,
                 wrist_cut: float | None = PIPELINE_WRIST_CUT, forearm: float | None = PIPELINE_FOREARM,
                 clusters: int = 3, log: Callable[[str], None] = print, progress: bool = True,
                 device: str = "cpu") -> dict:
    from common.atomic import atomic_write_bytes
    from common.camera import load_calibration, save_calibration, select_cameras
    from common.hand import HandShape
    from common.segmentation import SkinSegmenter, load_silhouettes
    from common.sequence import Sequence, Truth
    from common.tracks import load_tracks

    from coordinator.calibration.cameras import calibrate_cameras, sequence_labels
    from coordinator.calibration.hand import calibrate_hand
    from coordinator.calibration.shape import calibrate_shape
    from coordinator.filter.dynamics import MotionModel
    from coordinator.evaluation.metrics import GestureClassifier, labelled_poses
    from coordinator.evaluation.overlay import contact_sheet
    from coordinator.evaluation.report import evaluate_files, format_report
    from coordinator.calibration.segmenter import report_line, train_segmenter
    from coordinator.calibration.truth import solve_truth
    from coordinator.track import TrackSettings, run_track

    train_dir, test_dir, out = Path(train_dir), Path(test_dir), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train = Sequence.open(train_dir)
    test = Sequence.open(test_dir)
    names = list(train.info.cameras)
    rgb = train.info.kind == "rgb" or test.info.kind == "rgb"
    if segmenter_from_masks is None:
        segmenter_from_masks = rgb
    done: list[str] = []
    skipped: list[str] = []

    def skip(step: str, product: Path) -> bool:
        if product.exists():
            log(f"skip {step}: {product.name} exists")
            skipped.append(step)
            return True
        log(f"step {step} -> {product.name}")
        done.append(step)
        return False

    # 1. segmenter
    seg_path = out / "segmenter.npz"
    if segmenter_from_masks:
        if not skip("segmenter", seg_path):
            scores = train_segmenter([train_dir], seg_path, SkinSegmenter(), log=log)
            for cam in sorted(scores):
                log(f"  {report_line(cam, scores[cam])}")
    segmenter = SkinSegmenter.load(seg_path) if seg_path.exists() else None

    # 2. cameras
    cal_path = out / "calibration.toml"
    if calibrate_cameras_too:
        if not skip("cameras", cal_path):
            res = calibrate_cameras(sequence_labels(train, None), names, train.info.image_size)
            save_calibration(cal_path, res.cameras)
            for n, r in res.rms_px.items():
                log(f"  {n}: RMS {r:.3f} px")
        calibration = cal_path
    else:
        calibration = train.calibration_path
    cameras = select_cameras(load_calibration(calibration), names)

    # 3. hand: lengths and joints from the keypoints
    keypoint_hand_path = out / "hand_keypoints.toml"
    if not skip("hand", keypoint_hand_path):
        res = calibrate_hand(cameras, sequence_labels(train, None))
        res.shape.save(keypoint_hand_path)
        log(f"  {len(res.frames)} labelled frames, RMS " +
            ", ".join(f"{n} {r:.2f} px" for n, r in res.rms_px.items()))
    keypoint_hand = HandShape.load(keypoint_hand_path)

    # 4. ground truth
    truth_path = out / "truth_train.npz"
    if not skip("truth", truth_path):
        solve_truth(train_dir, keypoint_hand, truth_path, segmenter=segmenter, particles=truth_particles,
                    iterations=truth_iterations, max_passes=truth_passes, seed=seed, progress=progress,
                    log=log, calibration=calibration, smooth=truth_smooth, wrist_cut=wrist_cut, device=device)
    truth = Truth.from_npz(truth_path)

    # 5. hand: the widths from the silhouettes at the solved poses
    hand_path = out / "hand.toml"
    if fit_shape and not skip("shape", hand_path):
        fitted, shape_report = calibrate_shape(train, keypoint_hand, truth, num_frames=shape_frames,
                                               calibration=calibration, wrist_cut=wrist_cut,
                                               segmenter=segmenter, log=log, device=device)
        for line in shape_report.lines():
            log("  " + line)
        atomic_write_bytes(out / "shape_report.json", json.dumps(shape_report.to_dict(), indent=1).encode())
        fitted.save(hand_path)
    elif not fit_shape and not hand_path.exists():
        atomic_write_bytes(hand_path, keypoint_hand_path.read_bytes())
    hand = HandShape.load(hand_path)

    # 6. motion model
    motion_path = out / "motion.npz"
    if not skip("motion", motion_path):
        mm = MotionModel(n_clusters=clusters, random_state=seed).fit([truth.poses])
        mm.save(motion_path)
        log(f"  {clusters} clusters from {len(truth.poses)} poses, sizes {list(map(int, mm.counts_))}")

    # 7. classifier
    clf_path = out / "classifier.npz"
    if not skip("classifier", clf_path):
        X, y = labelled_poses(train.labels(), truth.frames, truth.poses)
        if not y:
            raise ValueError(f"{train_dir}: no labelled rock/paper/scissors frames to train the classifier")
        GestureClassifier().fit(X, y).save(clf_path)
        log(f"  {len(y)} labelled poses " + str({g: y.count(g) for g in sorted(set(y))}))

    # 8. track
    test_seq_dir = _test_view(test_dir, cal_path, out / "test_view") if calibrate_cameras_too else test_dir
    tracks_path = out / "tracks.npz"
    if tracks_path.exists() and not load_tracks(tracks_path).complete:
        log(f"{tracks_path.name}: incomplete (interrupted run); tracking again")
        tracks_path.unlink()
    if not skip("track", tracks_path):
        settings = TrackSettings(model="motion", motion_model=str(motion_path), particles=particles,
                                 repeat=repeat, gamma=gamma, seed=seed, init="keypoints", hand=str(hand_path),
                                 refine=refine,
                                 wrist_cut=wrist_cut, forearm=forearm, device=device,
                                 segmenter=str(seg_path) if segmenter is not None else None)
        summary = run_track(test_seq_dir, tracks_path, settings, progress=progress, log=log)
        log("  " + summary.line())

    # 9. report, summary and overlays
    report_path = out / "report.json"
    if not skip("report", report_path):
        report = evaluate_files(str(tracks_path), str(test_seq_dir), str(clf_path))
        if calibrate_cameras_too:
            report["note"] = ("cameras calibrated from keypoints: the world frame is camera 0's, so the "
                              "keypoint distances to a synthetic truth are not comparable")
        tracks = load_tracks(tracks_path)
        view = Sequence.open(test_seq_dir)
        cams = select_cameras(load_calibration(view.calibration_path), list(view.info.cameras))
        tracked = set(int(f) for f in tracks.frames)
        labels = view.labels()
        picks: list[int] = []
        for g in ("rock", "paper", "scissors"):
            fs = [f for f, lab in sorted(labels.items()) if lab == g and f in tracked]
            if fs:
                picks.append(fs[len(fs) // 2])
        if int(tracks.frames[-1]) not in picks:
            picks.append(int(tracks.frames[-1]))
        rows = [(f, load_silhouettes(view, f, [c.name for c in cams], segmenter),
                 tracks.poses[tracks.index_of(f)]) for f in picks]
        sheet = contact_sheet(out / "overlays.png", rows, hand, cams,
                              caption="phalanx pipeline: tracked hand over the test silhouettes")
        text = format_report(report)
        md = ["# phalanx pipeline", "",
              f"- training sequence: `{train_dir}`", f"- test sequence: `{test_dir}`",
              f"- steps run this time: {', '.join(done) or 'none'}; skipped: {', '.join(skipped) or 'none'}",
              "", "## Evaluation", "", "```", text, "```", "",
              f"![overlays]({sheet.name})", "", f"Overlay frames: {', '.join(map(str, picks))}", ""]
        atomic_write_bytes(out / "summary.md", "\n".join(md).encode())
        atomic_write_bytes(report_path, json.dumps(report, indent=2, default=float).encode())
        log(text)
    report = json.loads(report_path.read_text())
    report["pipeline"] = {"done": done, "skipped": skipped}
    train.close()
    test.close()
    return report
