"""``phalanx calibrate cameras|hand``, ``solve-truth``, ``pipeline``: the data pipeline of seed chapter 3."""
from __future__ import annotations

from pathlib import Path

import click

from coordinator.cli.base import friendly
from coordinator.pipeline import PIPELINE_FOREARM, PIPELINE_WRIST_CUT
from coordinator.cli.options import forearm_option, kernel_option, kernel_overrides, wrist_cut_option


def parse_frames(text: str | None) -> list[int] | None:
    """"120,285,435" -> [120, 285, 435]; None stays None (all labelled frames)."""
    if text is None:
        return None
    try:
        return [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated frame numbers, got {text!r}",
                                 param_hint="--frames") from None


def check_device(device: str) -> str:
    """cpu, cuda or cuda:N, refused by name before any step runs."""
    import re

    if not re.fullmatch(r"cpu|cuda(:\d+)?", device):
        raise click.BadParameter(f"expected cpu, cuda or cuda:N, got {device!r}", param_hint="--device")
    return device


@click.group()
def calibrate() -> None:
    """Calibrate the cameras and the hand shape from keypoint labels (seed 3.3-3.4)."""


@calibrate.command("cameras")
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--frames", default=None, help="Comma-separated labelled frames to use (default: all).")
@click.option("--fov", "fov_deg", type=float, default=28.0, show_default=True,
              help="Field of view across the width, degrees (the start when --solve-fov).")
@click.option("--solve-fov", is_flag=True, help="Also solve one field of view per camera.")
@click.option("--scale-length", type=float, default=5.0, show_default=True,
              help="Length of the index MCP-PIP segment in world units.")
@click.option("--max-rms", type=float, default=4.0, show_default=True,
              help="Fail when a camera's RMS reprojection error exceeds this (pixels).")
@click.option("--out", type=click.Path(dir_okay=False), default="calibration.toml", show_default=True,
              help="Calibration file to write.")
@friendly
def cameras(seq: str, frames: str | None, fov_deg: float, solve_fov: bool, scale_length: float, max_rms: float,
            out: str) -> None:
    """Solve the cameras of SEQ from its keypoint labels (seed 3.1); camera 0 is the world frame."""
    import math

    import numpy as np

    from common.camera import save_calibration
    from common.sequence import Sequence

    from coordinator.calibration.cameras import calibrate_cameras, sequence_labels

    with Sequence.open(seq) as s:
        labels = sequence_labels(s, parse_frames(frames))
        result = calibrate_cameras(labels, list(s.info.cameras), s.info.image_size, fov_deg=fov_deg,
                                   solve_fov=solve_fov, scale_length=scale_length, max_rms_px=max_rms)
    save_calibration(Path(out), result.cameras)
    click.echo(f"{len(result.frames)} frames, {sum(result.num_points.values())} labelled keypoints")
    for cam in result.cameras:
        fov = math.degrees(2 * math.atan((cam.size[0] / 2) / cam.focal))
        click.echo(f"  {cam.name}: RMS {result.rms_px[cam.name]:.3f} px over {result.num_points[cam.name]} "
                   f"keypoints, fov {fov:.2f} deg, centre {np.round(cam.center_world, 2).tolist()}")
    click.echo(f"scale segment: {np.mean(result.scale_lengths):.3f} +- {np.std(result.scale_lengths):.3f}")
    click.echo(f"wrote {out}")


@calibrate.command("hand")
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="hand.toml to write.")
@click.option("--frames", default=None, help="Comma-separated labelled frames to use (default: all).")
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Cameras (default: SEQ/calibration.toml).")
@click.option("--shape", "shape_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from this hand.toml instead of Buchholz's proportions.")
@click.option("--max-rms", type=float, default=5.0, show_default=True,
              help="Fail when a camera's RMS reprojection error exceeds this (pixels).")
@friendly
def hand(seq: str, out: str, frames: str | None, calibration: str | None, shape_path: str | None,
         max_rms: float) -> None:
    """Solve the hand shape of SEQ and its labelled poses jointly (seed eq. 3.5)."""
    import numpy as np

    from common.camera import load_calibration, select_cameras
    from common.hand import HandShape, forward_kinematics
    from common.sequence import Sequence

    from coordinator.calibration.cameras import sequence_labels
    from coordinator.calibration.hand import calibrate_hand

    with Sequence.open(seq) as s:
        cams = select_cameras(load_calibration(calibration or s.calibration_path), list(s.info.cameras))
        labels = sequence_labels(s, parse_frames(frames))
        start = HandShape.load(shape_path) if shape_path else None
        result = calibrate_hand(cams, labels, start, max_rms_px=max_rms)
        truth = s.truth()
    result.shape.save(Path(out))
    click.echo(f"{len(result.frames)} frames")
    for name, r in result.rms_px.items():
        click.echo(f"  {name}: RMS {r:.3f} px (start {result.rms_px_start[name]:.3f} px)")
    err = np.array(list(result.keypoint_error.values()))
    click.echo(f"model keypoints to triangulated labels: mean {np.nanmean(err):.3f}, max {np.nanmax(err):.3f} units")
    if truth is not None and calibration is None:
        # a synthetic sequence: compare with the true keypoints, which live in the world
        # of the sequence's own calibration.toml (another calibration has another world)
        at = {int(f): i for i, f in enumerate(truth.frames)}
        fs = [f for f in result.frames if f in at]
        if fs:
            kp = forward_kinematics(np.stack([result.poses[f] for f in fs]), result.shape).keypoints
            d = np.linalg.norm(kp - truth.keypoints3d[[at[f] for f in fs]], axis=-1)
            click.echo(f"model keypoints to truth: mean {d.mean():.3f}, max {d.max():.3f} units")
    lengths = result.shape.lengths
    click.echo("segment lengths: " + "; ".join(" ".join(f"{v:.2f}" for v in row) for row in lengths))
    click.echo(f"wrote {out}")


@calibrate.command("shape")
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--hand", "hand_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="The hand to start from, e.g. from `phalanx calibrate hand` (default: SEQ/hand.toml, else "
                   "Buchholz's proportions).")
@click.option("--truth", "truth_path", type=click.Path(exists=True, dir_okay=False), required=True,
              help="Poses of SEQ's frames (truth.npz, e.g. from `phalanx solve-truth`).")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="hand.toml to write (may be the --hand file itself).")
@click.option("--frames", default=None, help="Comma-separated frames to fit on (default: --num-frames spread ones).")
@click.option("--num-frames", type=click.IntRange(1), default=40, show_default=True,
              help="Frames to fit on, chosen as far apart in pose as possible.")
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Cameras (default: SEQ/calibration.toml).")
@click.option("--segmenter", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Skin segmenter for rgb sequences (segmenter.npz).")
@click.option("--device", default="cpu", show_default=True, help="Warp device of the chamfer: cpu or cuda:N.")
@click.option("--report", "report_out", type=click.Path(dir_okay=False), default=None,
              help="Also write the fit's report (per-camera residuals, fitted values) as JSON.")
@kernel_option("Applies to the fit's chamfer evaluations on --device.")
@friendly
def shape(seq, hand_path, truth_path, out, frames, num_frames, calibration, segmenter, device, report_out, kernel):
    """Fit the widths the silhouettes see (capsule radii, palm thickness and width) to SEQ's silhouettes at the
    poses of --truth, the hand's lengths kept (extends seed eq. 3.5)."""
    from coordinator.calibration.shape import calibrate_shape_files

    overrides = kernel_overrides(kernel, device)
    calibrate_shape_files(seq, hand_path, truth_path, out, frames=parse_frames(frames), num_frames=num_frames,
                          calibration=calibration, segmenter=segmenter, device=device, report_out=report_out,
                          log=click.echo, kernel=overrides)


@click.command("solve-truth")
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--hand", "hand_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="hand.toml (from `phalanx calibrate hand`); default: SEQ/hand.toml or the default hand.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="truth.npz to write.")
@click.option("--segmenter", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Skin segmenter (.npz) for kind 'rgb' sequences.")
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Cameras (default: SEQ/calibration.toml).")
@click.option("--particles", type=click.IntRange(1), default=64, show_default=True,
              help="Particles of the annealing solver per frame.")
@click.option("--iterations", type=click.IntRange(1), default=20, show_default=True,
              help="Annealing iterations per frame and pass.")
@click.option("--passes", type=click.IntRange(0), default=6, show_default=True,
              help="At most this many passes (forwards, backwards, ...).")
@click.option("--sigma", type=click.FloatRange(0, min_open=True), default=0.1, show_default=True,
              help="Noise scale of the constrained model at the first iteration (it shrinks to a tenth by the last).")
@click.option("--smooth", type=click.FloatRange(0), default=2.0, show_default=True,
              help="Filter the solution over time with a Gaussian of this many frames (0: off).")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed of the solver.")
@wrist_cut_option("the frame's current pose's", default=PIPELINE_WRIST_CUT)
@forearm_option()
@click.option("--device", default="cpu", show_default=True, help="Warp device: cpu or cuda:N.")
@kernel_option("Applies to the solver's chamfer evaluations on --device.")
@friendly(warp=True)
def solve_truth(seq, hand_path, out, segmenter, calibration, particles, iterations, passes, sigma, smooth,
                seed, wrist_cut, forearm, device, kernel):
    """Solve every frame's pose of SEQ from its keypoint labels and images (seed 3.5, eq. 3.6)."""
    from coordinator.calibration.truth import solve_truth_detailed
    from coordinator.track import load_hand

    overrides = kernel_overrides(kernel, device)
    hand_shape = load_hand(Path(seq), hand_path)
    res = solve_truth_detailed(seq, hand_shape, out, segmenter=segmenter, particles=particles,
                               iterations=iterations, max_passes=passes, seed=seed, sigma=sigma,
                               calibration=calibration, device=device, log=click.echo, smooth=smooth,
                               kernel=overrides, wrist_cut=wrist_cut, forearm=forearm)
    click.echo(f"wrote {out} ({len(res.truth.frames)} frames, final objective total {res.pass_totals[-1]:.2f})")


@click.command("pipeline")
@click.argument("train", type=click.Path(exists=True, file_okay=False))
@click.argument("test", type=click.Path(exists=True, file_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for every product (steps whose product exists are skipped).")
@click.option("--calibrate-cameras", is_flag=True, help="Also calibrate the cameras from TRAIN's keypoints.")
@click.option("--segmenter-from-masks/--no-segmenter-from-masks", default=None,
              help="Train the skin segmenter on TRAIN's masks (default: when a sequence is rgb).")
@click.option("--fit-shape/--no-fit-shape", default=True, show_default=True,
              help="Fit the hand's widths to TRAIN's silhouettes at the solved poses (`phalanx calibrate shape`); "
                   "without it the test take is tracked with the keypoint hand's default widths (README, "
                   "\"Results\", has both measured).")
@wrist_cut_option("the poses'", default=PIPELINE_WRIST_CUT)
@forearm_option("Applies to the tracking step.", default=PIPELINE_FOREARM)
@click.option("--shape-frames", type=click.IntRange(1), default=40, show_default=True,
              help="TRAIN frames the widths are fitted on, as far apart in pose as possible.")
@click.option("--particles", type=click.IntRange(1), default=256, show_default=True,
              help="Particles of the tracking step.")
@click.option("--repeat", type=click.IntRange(1), default=5, show_default=True,
              help="Filter iterations per frame of the tracking step.")
@click.option("--gamma", type=click.FloatRange(0, min_open=True), default=6.0, show_default=True,
              help="Likelihood scale of the tracking step (eq. 2.11); see `phalanx track --gamma`.")
@click.option("--refine", type=click.IntRange(0), default=3, show_default=True,
              help="Rounds of the tracking step's local search about each estimate; see `phalanx track --refine`.")
@click.option("--truth-particles", type=click.IntRange(1), default=64, show_default=True,
              help="Particles of the ground-truth solver; see `phalanx solve-truth --particles`.")
@click.option("--truth-passes", type=click.IntRange(0), default=6, show_default=True,
              help="At most this many ground-truth passes; see `phalanx solve-truth --passes`.")
@click.option("--truth-smooth", type=click.FloatRange(0), default=2.0, show_default=True,
              help="Gaussian over time of the solved truth, in frames (0: off); see `phalanx solve-truth`.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed of every step.")
@click.option("--device", default="cpu", show_default=True,
              help="Warp device of every step that renders (ground truth, shape fit, tracking): cpu, cuda or cuda:N.")
@friendly(warp=True)
def pipeline(train, test, out_dir, calibrate_cameras, segmenter_from_masks, fit_shape, wrist_cut, forearm, shape_frames,
             particles, repeat, gamma, refine,
             truth_particles, truth_passes, truth_smooth, seed, device):
    """Calibrate, solve the ground truth, train, track and evaluate: TRAIN -> TEST (seed ch. 3-4)."""
    from coordinator.pipeline import run_pipeline

    run_pipeline(train, test, out_dir, calibrate_cameras_too=calibrate_cameras,
                 segmenter_from_masks=segmenter_from_masks, particles=particles, repeat=repeat,
                 gamma=gamma, refine=refine, seed=seed, truth_particles=truth_particles, truth_passes=truth_passes,
                 truth_smooth=truth_smooth, fit_shape=fit_shape, shape_frames=shape_frames, wrist_cut=wrist_cut,
                 forearm=forearm, log=click.echo, device=check_device(device))
    click.echo(f"pipeline finished: {Path(out_dir) / 'summary.md'}")
