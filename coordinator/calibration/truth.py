"""Ground truth for training from sparse keypoint labels (seed 3.5, eq. 3.6).

The particle filter with hard constraints (eq. 4.4-4.6) run as an annealing
solver.  For frame f it minimises

    J_f(p) = sum_c d_cfr(r_c(p), c_c^f)                       (the images)
           + ||p - p^{f-1}||^2 + ||p - p^{f+1}||^2              (the neighbours; omitted at the ends)
           + sum_c sum_i w_ci^f ||C(P_i(p; h), theta_c) - x_ci^f||^2   (labelled frames only)

with the likelihood L ∝ exp(-0.1 J_f).  Rotations enter the neighbour terms
as wrapped differences.  The keypoint residuals are weighted by the labels'
weights w (0 = not labelled), as in eq. 3.2.

Per frame: the particles start from the current solutions of frames f-2..f+2
(those that exist), then ``iterations`` rounds of propagate (constrained
model) / evaluate J / weight / resample; the weighted mean of the last round
replaces the frame's pose only when its J_f is lower than the current one's.
Passes alternate forwards and backwards until no frame improves by more than
``tol`` or ``max_passes`` is reached.

Because J_f holds exactly the terms of the total energy

    E = sum_f [images_f + keypoints_f] + sum_f ||p^f - p^{f+1}||^2

that depend on p^f, accepting only improvements of J_f never raises E: the
per-pass totals reported are non-increasing.

Last, optionally (``smooth`` > 0 frames): a Gaussian over time.  Each frame's
estimate is the weighted mean of a few dozen particles, so it carries the
sampler's noise from frame to frame; on the synthetic take of the pipeline
tests the solved poses moved 2.5 times as far from frame to frame as the true
ones, and a motion model trained on them learned that noise as motion.
Smoothing over 2 frames brought the frame-to-frame motion back to the true
one's (4.4 -> 1.8 degrees a joint, true 1.7) and lowered the joint error
(6.1 -> 5.4 degrees).  Rotations are unwrapped first, so no filter runs
across the +-180 degree seam.

Start: every labelled frame's pose from its keypoints (eq. 3.2,
``keypoint_pose.fit_pose``), linearly interpolated between labels (rotations
along the shorter way round), held constant before the first and after the
last label.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from common.camera import Camera, load_calibration, select_cameras
from common.hand import HandShape, forward_kinematics
from common.pose import NUM_DOF, WRAP_MASK, wrap_degrees
from common.render import ChamferSettings
from common.segmentation import SkinSegmenter, check_segmentable, load_silhouettes
from common.wrist import cut_beyond_wrist
from common.sequence import Sequence, Truth

from coordinator.filter.dynamics import ConstrainedModel, apply_hard_constraints
from coordinator.filter.sir import compute_weights, weighted_mean_pose
from coordinator.calibration.keypoint_pose import fit_pose, reprojection_cost

LIKELIHOOD_SCALE = 0.1  # the 0.1 of eq. 3.6
POSITION_HALF_RANGE = 40.0
# Term weights.  Eq. 3.6 adds the terms unweighted, in the seed's units.  Here a
# chamfer sum over the cameras is a few pixels while a neighbour difference is
# degrees squared over 27 DoFs (thousands between labels 6 frames apart), so
# unweighted the neighbour terms would pin every frame to the interpolation of
# its neighbours.  These defaults make one pixel of chamfer worth about 10 deg^2
# of neighbour difference and keep the keypoint term in squared pixels.
IMAGE_WEIGHT = 10.0
NEIGHBOUR_WEIGHT = 0.01
KEYPOINT_WEIGHT = 1.0  # world units around the labelled positions, as the tracker's working volume

__all__ = ["SolveResult", "TruthObjective", "initial_poses", "smooth_poses", "solve_truth",
           "solve_truth_detailed"]


def _pose_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b with the rotations wrapped (a 179 -> -179 step is 2 degrees)."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    d[..., WRAP_MASK] = wrap_degrees(d[..., WRAP_MASK])
    return d


def smooth_poses(poses: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Poses (T, 27) filtered over time by a Gaussian of ``sigma_frames``; wrapped
    DoFs are unwrapped first and wrapped back after."""
    from scipy.ndimage import gaussian_filter1d

    poses = np.asarray(poses, dtype=np.float64)
    if sigma_frames <= 0 or len(poses) < 2:
        return poses.copy()
    work = poses.copy()
    work[:, WRAP_MASK] = np.degrees(np.unwrap(np.radians(work[:, WRAP_MASK]), axis=0))
    out = gaussian_filter1d(work, float(sigma_frames), axis=0, mode="nearest")
    out[:, WRAP_MASK] = wrap_degrees(out[:, WRAP_MASK])
    return out


def interpolate_poses(frames: np.ndarray, key_frames: list[int], key_poses: list[np.ndarray]) -> np.ndarray:
    """Poses (T, 27) for ``frames``: linear between the keys, constant outside them."""
    frames = np.asarray(frames)
    order = np.argsort(key_frames)
    kf = np.asarray(key_frames)[order]
    kp = np.stack([np.asarray(key_poses[i], dtype=np.float64) for i in order])
    # unwrap the rotations along the keys so each step takes the shorter way
    un = kp.copy()
    for j in range(1, len(un)):
        un[j] = un[j - 1] + _pose_diff(kp[j], kp[j - 1])
    out = np.empty((len(frames), NUM_DOF))
    for d in range(NUM_DOF):
        out[:, d] = np.interp(frames, kf, un[:, d])
    out[:, WRAP_MASK] = wrap_degrees(out[:, WRAP_MASK])
    return out


class TruthObjective:
    """J_f of eq. 3.6 for a batch of candidate poses of one frame (without the 0.1)."""

    def __init__(self, evaluator, shape: HandShape, cameras: list[Camera], image_weight: float = 1.0,
                 neighbour_weight: float = 1.0, keypoint_weight: float = 1.0):
        self.image_weight = float(image_weight)
        self.neighbour_weight = float(neighbour_weight)
        self.keypoint_weight = float(keypoint_weight)
        self.evaluator = evaluator
        self.shape = shape
        self.cameras = cameras
        self._frame: int | None = None
        self._labels: np.ndarray | None = None

    def set_frame(self, frame: int, silhouettes: np.ndarray, labels: np.ndarray | None) -> None:
        self.evaluator.set_frame(frame, silhouettes)
        self._frame = frame
        self._labels = None if labels is None else np.asarray(labels, dtype=np.float64)

    def image_terms(self, poses: np.ndarray) -> np.ndarray:
        d = np.asarray(self.evaluator.evaluate(np.asarray(poses, dtype=np.float32)), dtype=np.float64)
        with np.errstate(invalid="ignore", over="ignore"):
            s = d.sum(axis=0)
        return np.where(np.isfinite(s), s, np.inf)

    def keypoint_terms(self, poses: np.ndarray) -> np.ndarray:
        if self._labels is None:
            return np.zeros(len(poses))
        # sum_c,i w_ci ||C(P_i(p), theta_c) - x_ci||^2, eq. 3.2's term
        return reprojection_cost(poses, self.shape, self.cameras, self._labels)

    def __call__(self, poses: np.ndarray, neighbours: list[np.ndarray]) -> np.ndarray:
        poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        j = self.image_weight * self.image_terms(poses)
        if self._labels is not None:
            j = j + self.keypoint_weight * self.keypoint_terms(poses)
        for q in neighbours:
            # ||p^f - p^{f+-1}||^2
            j = j + self.neighbour_weight * np.sum(_pose_diff(poses, q[None]) ** 2, axis=1)
        return j


@dataclass
class SolveResult:
    truth: Truth
    objective: np.ndarray  # (T,) final J_f per frame
    pass_totals: list[float] = field(default_factory=list)  # total energy E after the start and each pass
    pass_improved: list[int] = field(default_factory=list)  # frames improved in each pass
    accepted: list[tuple[int, int, float, float]] = field(default_factory=list)  # (pass, frame, old J, new J)
    start_poses: np.ndarray | None = None
    labelled_frames: list[int] = field(default_factory=list)


def _total_energy(data: np.ndarray, poses: np.ndarray, neighbour_weight: float) -> float:
    pair = neighbour_weight * np.sum(_pose_diff(poses[1:], poses[:-1]) ** 2) if len(poses) > 1 else 0.0
    return float(np.sum(data) + pair)


def initial_poses(cameras: list[Camera], labels: dict[int, np.ndarray], shape: HandShape,
                  frames: np.ndarray, log: Callable[[str], None] = print) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The labelled frames' eq. 3.2 fits, interpolated over ``frames``."""
    if not labels:
        raise ValueError("solve-truth needs keypoint labels (keypoints2d.json) on at least one frame")
    fits: dict[int, np.ndarray] = {}
    prev = None
    for f in sorted(labels):
        fit = fit_pose(cameras, labels[f], shape)
        if prev is not None:
            # the previous frame's pose is a second start: keeps a chain of labels consistent
            alt = fit_pose(cameras, labels[f], shape, start=prev)
            if alt.cost < fit.cost:
                fit = alt
        fits[f] = fit.pose
        prev = fit.pose
    fs = sorted(fits)
    return interpolate_poses(frames, fs, [fits[f] for f in fs]), fits


def solve_truth_detailed(seq_dir: str | Path, hand: HandShape, out_path: str | Path | None = None,
                         segmenter: SkinSegmenter | str | Path | None = None, particles: int = 64,
                         iterations: int = 20, max_passes: int = 6, seed: int = 0, progress: bool = True,
                         log: Callable[[str], None] = print, sigma: float = 0.1, tol: float = 1e-3,
                         calibration: str | Path | None = None, backend: str = "warp", device: str = "cpu",
                         threads: int | None = None, max_frames: int | None = None,
                         image_weight: float = IMAGE_WEIGHT, neighbour_weight: float = NEIGHBOUR_WEIGHT,
                         keypoint_weight: float = KEYPOINT_WEIGHT, anneal_to: float = 0.1,
                         smooth: float = 0.0, kernel: dict | None = None,
                         wrist_cut: float | None = None, forearm: float | None = None) -> SolveResult:
    """Solve eq. 3.6 for every frame of ``seq_dir``; write ``out_path`` (truth.npz) if given
    (``kernel``: KernelConfig fields of the Warp evaluator, ``--kernel``; ``wrist_cut``
    and ``forearm`` as the tracker's, ``common.wrist``)."""
    from worker.evaluators import LocalEvaluator

    if particles < 1 or iterations < 1 or max_passes < 0:
        raise ValueError("particles and iterations must be >= 1 and max_passes >= 0")
    if not np.isfinite(smooth) or smooth < 0:
        raise ValueError(f"smooth: expected a number of frames >= 0, got {smooth}")
    seq_dir = Path(seq_dir)
    say = log if progress else (lambda m: None)
    seq = Sequence.open(seq_dir)
    try:
        names = list(seq.info.cameras)
        cameras = select_cameras(load_calibration(calibration or seq.calibration_path), names)
        if isinstance(segmenter, (str, Path)):
            segmenter = SkinSegmenter.load(segmenter)
        check_segmentable(seq, names, segmenter)
        frames = np.asarray(seq.frames, dtype=np.int64)
        if max_frames is not None:
            frames = frames[:max_frames]
        T = len(frames)
        kp = seq.keypoints2d()
        labels = {} if kp is None else {int(f): kp.stack(int(f), names) for f in kp.frames
                                          if int(f) in set(frames.tolist())}
        poses, fits = initial_poses(cameras, labels, hand, frames, log=say)
        say(f"solve-truth: {T} frames, {len(labels)} labelled ({sorted(labels)[:8]}"
            f"{' ...' if len(labels) > 8 else ''}), {particles} particles x {iterations} iterations")
        start = poses.copy()
        raw = [load_silhouettes(seq, int(f), names, segmenter) for f in frames]

        def sils_of(i: int) -> np.ndarray:
            """Frame i's silhouettes, without the forearm beyond its current pose's wrist (common/wrist.py)."""
            return raw[i] if wrist_cut is None else cut_beyond_wrist(raw[i], poses[i], hand, cameras, wrist_cut)

        ev = LocalEvaluator(hand, cameras, ChamferSettings(forearm=forearm), backend=backend, device=device, threads=threads,
                            kernel=kernel)
        obj = TruthObjective(ev, hand, cameras, image_weight, neighbour_weight, keypoint_weight)
        centre = np.mean([p[24:27] for p in fits.values()], axis=0)
        bounds = np.stack([centre - POSITION_HALF_RANGE, centre + POSITION_HALF_RANGE], axis=1)
        dyn = ConstrainedModel(sigma=sigma, position_bounds=bounds)
        std = np.sqrt(dyn.sigma * dyn.variance)  # the constrained model's noise, eq. 4.3
        rng = np.random.default_rng(seed)
        poses = apply_hard_constraints(poses, bounds)

        def neighbours(i: int) -> list[np.ndarray]:
            return [poses[j] for j in (i - 1, i + 1) if 0 <= j < T]

        # data terms (images + keypoints) of the current poses, for the total energy
        data = np.empty(T)
        for i, f in enumerate(frames):
            obj.set_frame(int(f), sils_of(i), labels.get(int(f)))
            data[i] = obj(poses[i], [])[0]
        result = SolveResult(truth=None, objective=np.empty(T), start_poses=start,  # type: ignore[arg-type]
                             labelled_frames=sorted(labels))
        result.pass_totals.append(_total_energy(data, poses, neighbour_weight))
        say(f"start: objective total {result.pass_totals[-1]:.2f}")
        n = int(particles)
        for p in range(max_passes):
            order = range(T) if p % 2 == 0 else range(T - 1, -1, -1)
            improved = 0
            for i in order:
                f = int(frames[i])
                obj.set_frame(f, sils_of(i), labels.get(f))
                nb = neighbours(i)
                current = float(obj(poses[i], nb)[0])
                # initialise from the current solutions of frames f-2..f+2 that exist
                seeds = poses[max(0, i - 2):min(T, i + 3)]
                x = seeds[np.arange(n) % len(seeds)].copy()
                last_x = last_w = None
                for r in range(iterations):
                    # annealing: the noise shrinks geometrically to anneal_to of its start
                    frac = r / max(iterations - 1, 1)
                    x = x + rng.standard_normal(x.shape) * (std * anneal_to ** frac)
                    x = apply_hard_constraints(x, bounds)
                    j = obj(x, nb)
                    w, _, _ = compute_weights(j[None], LIKELIHOOD_SCALE)
                    last_x, last_w = x, w
                    x = x[rng.choice(n, size=n, p=w)]
                mean = apply_hard_constraints(weighted_mean_pose(last_x, last_w), bounds)
                new = float(obj(mean, nb)[0])
                if new < current:
                    # keep the result only when its score is better than the old one
                    if current - new > tol:
                        improved += 1
                    result.accepted.append((p, f, current, new))
                    poses[i] = mean
                    data[i] = float(obj(mean, [])[0])
            result.pass_totals.append(_total_energy(data, poses, neighbour_weight))
            result.pass_improved.append(improved)
            say(f"pass {p + 1} ({'forward' if p % 2 == 0 else 'backward'}): objective total "
                f"{result.pass_totals[-1]:.2f}, {improved} of {T} frames improved")
            if improved == 0:
                break
        if smooth > 0:
            poses[:] = apply_hard_constraints(smooth_poses(poses, smooth), bounds)
            say(f"smoothed over time (Gaussian, sigma {smooth:g} frames)")
        for i, f in enumerate(frames):
            obj.set_frame(int(f), sils_of(i), labels.get(int(f)))
            result.objective[i] = float(obj(poses[i], neighbours(i))[0])
        ev.close()
    finally:
        seq.close()
    kp3d = forward_kinematics(poses, hand).keypoints
    truth = Truth(frames=frames, poses=poses, keypoints3d=kp3d)
    result.truth = truth
    if out_path is not None:
        truth.to_npz(out_path)  # atomic
    return result


def solve_truth(seq_dir: str | Path, hand: HandShape, out_path: str | Path | None,
                segmenter: SkinSegmenter | str | Path | None = None, particles: int = 64,
                iterations: int = 20, max_passes: int = 6, seed: int = 0, progress: bool = True,
                log: Callable[[str], None] = print, **kwargs) -> Truth:
    """Solve the ground truth of ``seq_dir`` (seed 3.5) and write it to ``out_path``."""
    return solve_truth_detailed(seq_dir, hand, out_path, segmenter=segmenter, particles=particles,
                                iterations=iterations, max_passes=max_passes, seed=seed, progress=progress,
                                log=log, **kwargs).truth
