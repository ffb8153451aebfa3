"""``phalanx synth`` and ``phalanx train motion|classifier|segmenter``: the data a tracker needs."""
from __future__ import annotations

from pathlib import Path

import click

from coordinator.cli.base import friendly


@click.command()
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--variant", type=click.Choice(["rps", "easy", "pen"]), default="rps", show_default=True,
              help="rock-paper-scissors transitions (3.1), the hand rotating while the fingers flex (easy, 5.0), or that "
                   "with an occluding pen (5.0).")
@click.option("--kind", type=click.Choice(["silhouette", "rgb"]), default="silhouette", show_default=True,
              help="Silhouette masks, or colour frames plus masks/ for training a segmenter.")
@click.option("--cameras", "num_cameras", type=click.IntRange(1, 16), default=5, show_default=True,
              help="Number of cameras, spread around the hand.")
@click.option("--size", "image_size", type=click.IntRange(16, 4096), default=128, show_default=True,
              help="Image width and height in pixels.")
@click.option("--transitions", type=click.IntRange(6), default=60, show_default=True,
              help="Gesture transitions (rps; a multiple of 6).")
@click.option("--frames-per-transition", type=click.IntRange(3), default=20, show_default=True,
              help="Frames each transition takes.")
@click.option("--frames", type=click.IntRange(2), default=None, help="Total frames (overrides the above).")
@click.option("--faults/--no-faults", default=False, show_default=True,
              help="Segmentation faults: ragged contour, small holes and blobs.")
@click.option("--keypoint-noise", type=click.FloatRange(0), default=0.5, show_default=True,
              help="Label noise of keypoints2d.json, pixels.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed of the poses and the noise.")
@click.option("--scene", type=click.IntRange(0), default=None,
              help="rgb only: scene N's backgrounds and lighting, the same for every --seed (takes of one "
                   "static rig; another N: other background cloths and a cooler or warmer light). Default: "
                   "the seed's own scene.")
@click.option("--plate", is_flag=True, default=False,
              help="rgb only: the scene without the hand (a background plate, for `phalanx train segmenter "
                   "--kind background`); the masks are empty.")
@click.option("--light-shift", type=click.FloatRange(-0.5, 0.5), default=0.0, show_default=True,
              help="rgb only: the light turns warmer by this share on top of the scene's (red x (1 + S), blue "
                   "x (1 - S); cooler where negative), as between two takes of one rig.")
@click.option("--renderer", type=click.Choice(["phalanx", "foreign"]), default="phalanx", show_default=True,
              help="Who draws the hand: phalanx's own capsule model (the tracker's), or an independent mesh hand "
                   "with its own kinematics and surface (tapered elliptical fingers, a thick palm, webs, a "
                   "forearm stub), for scoring the tracker on a hand it did not draw.")
@click.option("--object", "held_object", type=click.Choice(["none", "ball", "pen"]), default=None,
              help="Foreign renderer only: an object held in the hand (default: a pen for --variant pen, else none).")
@friendly
def synth(out, variant, kind, num_cameras, image_size, transitions, frames_per_transition, frames, faults,
          keypoint_noise, seed, scene, plate, light_shift, renderer, held_object):
    """Write a synthetic multi-camera sequence to OUT (silhouettes, labels, keypoints, truth)."""
    from coordinator.synthesis.synth import SynthSettings, synthesize

    s = SynthSettings(variant=variant, kind=kind, num_cameras=num_cameras, image_size=image_size,
                      transitions=transitions, frames_per_transition=frames_per_transition,
                      frames=frames, faults=faults, keypoint_noise=keypoint_noise, seed=seed,
                      scene=scene, plate=plate, light_shift=light_shift, name=Path(out).name)
    if renderer == "foreign":
        from coordinator.synthesis.foreign import ForeignSettings, synthesize_foreign

        r = synthesize_foreign(out, ForeignSettings.from_synth(s, held_object=held_object))
    elif held_object is not None:
        raise click.UsageError("--object: only the foreign renderer draws held objects (--renderer foreign)")
    else:
        r = synthesize(out, s)
    click.echo(f"wrote {len(r.poses)} frames x {num_cameras} cameras to {out}")


@click.group()
def train() -> None:
    """Train the motion model, the gesture classifier, the skin segmenter."""


def _truth_of(seq_dir: str):
    from common.sequence import Sequence

    seq = Sequence.open(seq_dir)
    truth = seq.truth()
    if truth is None:
        raise ValueError(f"{seq_dir}: no truth.npz (solve the ground truth first: `phalanx solve-truth`)")
    return seq, truth


@train.command("motion")
@click.argument("sequences", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Motion model file (.npz).")
@click.option("-k", "--clusters", type=click.IntRange(1), default=3, show_default=True,
              help="k-means clusters of the training poses (eq. 4.8).")
@click.option("--sigma", type=click.FloatRange(0, min_open=True), default=1.0, show_default=True,
              help="Noise scale of the model (eq. 4.10: sqrt(sigma) L_c v).")
@click.option("--seed", type=int, default=0, show_default=True, help="k-means random state.")
@friendly
def train_motion(sequences, out, clusters, sigma, seed):
    """Fit the motion model (seed 4.8-4.10) to the ground truth of SEQUENCES."""
    from coordinator.filter.dynamics import MotionModel

    poses = [_truth_of(s)[1].poses for s in sequences]
    mm = MotionModel(n_clusters=clusters, sigma=sigma, random_state=seed).fit(poses)
    mm.save(out)
    click.echo(f"motion model: {clusters} clusters from {sum(len(p) for p in poses)} poses, "
               f"sizes {list(map(int, mm.counts_))} -> {out}")


@train.command("classifier")
@click.argument("sequences", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Classifier file (.npz).")
@friendly
def train_classifier(sequences, out):
    """Fit the rock/paper/scissors SVM (4.1) to the labelled ground-truth poses of SEQUENCES."""
    import numpy as np

    from coordinator.evaluation.metrics import GestureClassifier, labelled_poses

    X, y = [], []
    for s in sequences:
        seq, truth = _truth_of(s)
        Xs, ys = labelled_poses(seq.labels(), truth.frames, truth.poses)
        X.extend(Xs)
        y.extend(ys)
    if not X:
        raise ValueError(f"no labelled rock/paper/scissors frames with truth in {list(sequences)}")
    clf = GestureClassifier().fit(np.asarray(X), y)
    clf.save(out)
    counts = {g: y.count(g) for g in sorted(set(y))}
    click.echo(f"classifier: {len(y)} labelled poses {counts} -> {out}")


@train.command("segmenter")
@click.argument("seqs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Segmenter file to write (.npz).")
@click.option("--kind", type=click.Choice(["skin", "background", "both"]), default="skin", show_default=True,
              help="Skin colour histograms (seed 3.1); a per-camera background image for static cameras "
                   "(the median of the frames' background pixels; trains without masks/ too); or both, hand "
                   "where skin AND foreground.")
@click.option("--threshold", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.5,
              show_default=True, help="A pixel is skin where P(skin | colour) exceeds this.")
@click.option("--smoothing", type=click.FloatRange(0), default=1.0, show_default=True,
              help="Gaussian blur of the histograms, in bins (0: none).")
@click.option("--prior-strength", type=click.FloatRange(0), default=0.01, show_default=True,
              help="Pseudo-count of the skin-fraction prior in every bin.")
@click.option("--background-threshold", type=click.FloatRange(0, min_open=True), default=30.0,
              show_default=True,
              help="Background kinds: a pixel is foreground where a channel differs from the background "
                   "image by more than this many grey levels.")
@click.option("--median", type=click.IntRange(0), default=0, show_default=True,
              help="Median filter size applied to each mask (0: none; odd, e.g. 3).")
@click.option("--every", type=click.IntRange(1), default=1, show_default=True,
              help="Train on every N-th frame only.")
@click.option("--holdout", type=click.IntRange(0), default=4, show_default=True,
              help="Hold every N-th frame out of training and report the scores on those frames (0: none).")
@friendly
def segmenter(seqs: tuple[str, ...], out: str, kind: str, threshold: float, smoothing: float,
              prior_strength: float, background_threshold: float, median: int, every: int,
              holdout: int) -> None:
    """Train a segmenter from rgb sequences SEQS (with masks/): per-camera skin colour
    histograms (seed 3.1), a background model, or both; report its scores on held-out frames."""
    from common.segmentation import SkinSegmenter

    from coordinator.calibration.segmenter import report_line, train_segmenter

    seg = SkinSegmenter(threshold=threshold, prior_strength=prior_strength, smoothing=smoothing, median=median,
                        kind=kind, background_threshold=background_threshold)
    reports = train_segmenter(seqs, out, seg, every=every, holdout=holdout)
    for cam in sorted(reports):
        click.echo(report_line(cam, reports[cam]))
    click.echo(f"wrote {out} ({kind}, {len(reports)} cameras)")
