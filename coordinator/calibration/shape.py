"""The widths the silhouettes see: shape calibration from solved poses (extends seed 3.4).

Eq. 3.5 fits the hand's lengths and joint positions to labelled 2D keypoints;
keypoints say nothing about how thick a finger is, how wide the palm is or how
thick it looks edge-on, so those stay at Buchholz-scaled defaults.  When they
are wrong the silhouette term of every later stage (eq. 2.1-2.3 inside
solve-truth's eq. 3.6 and the tracker's likelihood) pulls correct poses away
to make the wrong capsules cover the silhouette.  This stage fits them, on a
set of frames whose poses are known (``truth.npz`` from ``solve-truth``),
against those frames' silhouettes:

    min_theta  (1 / FC) sum_f sum_c d_fc(h(theta), p^f) + K_taper(theta) + K_prior(theta)

where ``d_fc`` is the two-sided chamfer of eq. 2.1 (``ChamferSettings``) of
camera c in frame f, ``p^f`` the frame's pose held fixed, and ``h(theta)`` the
start hand (eq. 3.5's result) with

* the 15 capsule radii, ``r_ds = r0_ds exp(theta_ds)``;
* the palm's rounding radius (half the palm's thickness seen edge-on),
  ``palm_radius = palm_radius0 exp(theta_p)``;
* how far each fingertip closes past its tip keypoint, ``reach_d = reach0_d
  exp(theta_t)`` (``tip_reach``): a capsule ends in a cap of its radius, while
  a keypoint at the end of the distal phalanx sits some millimetres inside
  the fingertip, so the distal capsule's axis stops ``r - reach`` short of the
  keypoint (``HandShape.tip_inset``; never past it).  Without it the fit thins
  the distal capsules until their caps stop where the skin does;
* how far the palm's outline reaches past the quad of its keypoints (wrist
  points, index and little MCPs), at its sides and wrist ``palm_reach`` and
  past the knuckle line ``knuckle_reach`` (each ``reach0 exp(theta)``): the
  quad's edges move ``palm_radius`` less the reach inwards
  (``HandShape.palm_inset``, ``knuckle_inset``), so the palm can be as thick
  as it is seen edge-on and still as broad and as long as it is seen face-on;
* the rounding radius of the palm's triangle (the thenar and the web to the
  thumb), ``triangle_radius = triangle_radius0 exp(theta)``, apart from the
  quad's: the web is thin where the palm is thick;
* where the palm lies along its normal, ``palm_offset = palm_offset0 +
  palm_radius0 theta`` (``HandShape.palm_offset``, within +-palm_radius): a
  palm whose middle lies palmar of its keypoints (the joint centres sit nearer
  the back of the hand than its palmar pads) is seen thinner from the back
  and thicker from the front than a palm centred on them, and without the
  offset the fit takes the thinner (a foreign palm with one true thickness,
  its middle 0.05-0.3 cm palmar of the keypoints: 0.90 of that thickness;
  its middle moved halfway to the keypoints: 1.01);
* the palm's width: the x coordinates (across the hand) of the thumb and
  finger bases scaled about the wrist midpoint by ``exp(theta_w)`` (the fold
  axis and ``hand_width`` with them), and those of the two wrist points by
  ``exp(theta_wrist)``, on its own as a wrist is narrower than the knuckles.  The segment
  lengths of eq. 3.5 do not change; the keypoints across the palm do, so
  ``width_prior`` can hold the scale near the start where the keypoints fixed it.

The objective is the mean of d_fc (the sum the tracker's likelihood sees,
eq. 2.1 summed over cameras), minimised by Hooke and Jeeves' pattern search in
theta.  Measured on a take drawn from a known hand (5 cameras, 128 px, 40
frames, radii off by 15-25% either way): the pattern search brings every
width within 2% of the truth, while least squares on the per-(frame, camera)
values with finite differences stopped with most radii at their start (trust
region collapsed at 0.02 px): the chamfer is flat to within its pixel steps
for a single radius shrunk inside the silhouette and steep for one grown out
of it, which a linear model of the residuals cannot follow.

K_taper (off by default) pulls the second difference of log-radius along each
digit to the start's: a digit that tapers smoothly lets a segment that the
silhouettes rarely see alone (a proximal phalanx beside the palm) borrow from
its neighbours.  K_prior is a tie-break towards the start, so a width that no
frame sees stays where it was.

Poses solved with the wrong widths are biased towards them, and a shape fitted
to noisy poses comes out thin (a capsule that misses the silhouette's edge by
a pose error costs more grown than shrunk).  So by default the width fit
alternates with a local random search on each frame's pose, a block of the
pose at a time (``refine_poses``), against the current widths (fit, then
``alternations`` times search and fit), and each width fit leaves out the
quarter of the frames that the current shape and poses explain worst
(``trim``): there the pose is wrong by more than any width can mend.

Measured on a take of 60 frames (5 cameras, 128 px) drawn from a hand with
radii 15-25% off the default either way, palm 30% thicker, knuckles 20% wider
and wrist 15% narrower, 40 frames used:

* the true poses: every radius within 2.1% (mean 1.0%), palm radius 2.2%,
  knuckle spread 0.2%, wrist 1.3%, without the pose search;
* poses with 5 degrees of noise a joint (2.5 of global rotation, 0.25 units
  of position): radii 21% off on average (up to 54%) by the width fit alone,
  4.8% (up to 12%) with the search (4 rounds, 2 alternations, no trim);
* poses from ``solve-truth`` with the default hand (32 particles, 3 passes;
  keypoints 1.55 units off the truth): with 4 rounds, 2 alternations and no
  trim the radii came out 10.9% off on average (up to 41%, the distal
  phalanges thin); with 6 rounds, 3 alternations and the trim (the defaults)
  6.4% (up to 19%; the thumb's metacarpal, which lies along the palm, 17%
  thin), palm radius 4%, knuckle spread 5%, wrist 4%, and the poses' keypoints
  0.64 units off.

On the foreign renderer's hand (``coordinator.synthesis.foreign``: a mesh of
its own kinematics, sections and palm), 5 cameras, poses fitted to the
labelled keypoints, no pose search, 36 frames, 192 px, 18 used: with round
digits every radius within 2.3-8.1% of the true one, each fingertip's reach
within 1.5 mm, the palm 1.016 of its thickness and 1.03 of its breadth
(offset 0.20 cm palmar); with its elliptical digits the radii 0.90-0.98 of
their mean caliper half-widths (side by side the fingers hide each other's
breadth), the palm 1.006 of its thickness.  Before the fingertips' reach the
distal radii came out 0.78-0.84; before the palm's offset and the rendered
half measured to the uncut silhouette, the palm 0.81-0.84 of its thickness.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from common.camera import Camera, load_calibration, rig_image_size, select_cameras
from common.errors import FormatError
from common.hand import MAX_TIP_INSET, HandShape
from common.pose import DIGITS, HARD_LOWER, HARD_UPPER, NUM_DOF, WRAP_MASK, wrap_degrees
from common.render import ChamferSettings
from common.sequence import Sequence, Truth


DEFAULT_NUM_FRAMES = 40
# K_taper per unit of log-radius second difference squared, K_prior per unit of
# log-width squared, both in pixels of mean chamfer: K_prior is a tie-break
# (a 10% change costs 1e-5 px), far below what one visible segment moves
TAPER_WEIGHT = 0.0
PRIOR_WEIGHT = 0.03
WIDTH_PRIOR = 0.03
# the pattern search's first and last steps in log-width (16% and 1%)
STEP = 0.16
MIN_STEP = 0.01
MAX_EVALUATIONS = 1500
# the least reach the fit starts from, times the distal radius
MIN_REACH = 0.1
# no width may leave [start / BOUND, start * BOUND]
BOUND = 3.0
# the local pose search's first spread: joint angles, global rotation (degrees), position (units)
POSE_SIGMA = (4.0, 2.0, 0.2)
# rounds of that search between width fits (0: the poses stay as given), how
# many times the two alternate, and the share of the worst-explained frames
# each width fit leaves out
POSE_ROUNDS = 6
ALTERNATIONS = 3
TRIM = 0.25


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ShapeParameters:
    """Which widths are fitted; the vector theta is laid out in this order."""

    radii: bool = True
    palm_radius: bool = True
    tips: bool = True  # how far each fingertip's skin closes past its keypoint
    palm_reach: bool = True  # how far the palm's outline reaches past its keypoints' quad: sides, knuckles
    triangle_radius: bool = True  # the palm triangle's rounding (the thenar and the thumb's web)
    palm_offset: bool = True  # where the palm lies along its normal, palmar or dorsal of its keypoints
    width: bool = True  # the digit bases' spread across the hand
    wrist: bool = True  # the wrist points' spread, on its own: a wrist is narrower than the knuckles

    @property
    def size(self) -> int:
        return (15 * self.radii + self.palm_radius + 5 * self.tips + 2 * self.palm_reach + self.triangle_radius
                + self.palm_offset + self.width + self.wrist)

    def names(self) -> list[str]:
        out: list[str] = []
        if self.radii:
            out += [f"{d}.radii[{s}]" for d in DIGITS for s in range(3)]
        if self.palm_radius:
            out.append("palm_radius")
        if self.tips:
            out += [f"{d}.tip_reach" for d in DIGITS]
        if self.palm_reach:
            out += ["palm_reach", "knuckle_reach"]
        if self.triangle_radius:
            out.append("triangle_radius")
        if self.palm_offset:
            out.append("palm_offset")
        if self.width:
            out.append("width_scale")
        if self.wrist:
            out.append("wrist_scale")
        return out


def width_scaled(shape: HandShape, scale: float, wrist_scale: float | None = None) -> HandShape:
    """``shape`` with the palm spread across the hand: the x of the digit bases
    by ``scale`` and of the wrist points by ``wrist_scale`` (default ``scale``),
    both about the wrist midpoint; the fold axis with the bases (it stays the
    line through the same two points) and ``hand_width`` with ``scale``.
    Segment lengths and everything along y and z stay."""
    s = float(scale)
    sw = s if wrist_scale is None else float(wrist_scale)
    mid = float(shape.wrist[:, 0].mean())
    wrist = shape.wrist.copy()
    bases = shape.bases.copy()
    wrist[:, 0] = mid + sw * (wrist[:, 0] - mid)
    bases[:, 0] = mid + s * (bases[:, 0] - mid)
    fold = shape.fold_axis * np.array([s, 1.0, 1.0])
    return dataclasses.replace(shape, bases=bases, wrist=wrist, fold_axis=fold, hand_width=shape.hand_width * s)


def apply_parameters(h0: HandShape, which: ShapeParameters, theta: np.ndarray) -> HandShape:
    """h(theta): the start shape with the fitted widths (log-ratios to the start; the offset in start palm radii)."""
    theta = np.asarray(theta, dtype=np.float64)
    i = 0
    radii = h0.radii.copy()
    palm = h0.palm_radius
    if which.radii:
        radii = h0.radii * np.exp(theta[i:i + 15].reshape(5, 3))
        i += 15
    if which.palm_radius:
        palm = h0.palm_radius * math.exp(float(theta[i]))
        i += 1
    inset = h0.tip_inset
    if which.tips:
        inset = tip_inset(radii, start_reach(h0) * np.exp(theta[i:i + 5]), h0.lengths)
        i += 5
    insets = [min(h0.palm_inset, palm), min(h0.knuckle_inset, palm)]
    if which.palm_reach:
        for k, start in enumerate((h0.palm_inset, h0.knuckle_inset)):
            reach = max(h0.palm_radius - start, MIN_REACH * h0.palm_radius) * math.exp(float(theta[i]))
            insets[k] = min(max(palm - reach, 0.0), palm)
            i += 1
    triangle = h0.triangle_radius
    if which.triangle_radius:
        triangle = h0.triangle_radius * math.exp(float(theta[i]))
        i += 1
    offset = min(max(h0.palm_offset, -palm), palm)
    if which.palm_offset:
        offset = min(max(h0.palm_offset + h0.palm_radius * float(theta[i]), -palm), palm)
        i += 1
    h = dataclasses.replace(h0, radii=radii, palm_radius=palm, tip_inset=inset, palm_inset=insets[0],
                            knuckle_inset=insets[1], triangle_radius=triangle, palm_offset=offset)
    scale = wrist_scale = 1.0
    if which.width:
        scale = math.exp(float(theta[i]))
        i += 1
    if which.wrist:
        wrist_scale = math.exp(float(theta[i]))
        i += 1
    if which.width or which.wrist:
        h = width_scaled(h, scale, wrist_scale)
    return h


def tip_reach(shape: HandShape) -> np.ndarray:
    """How far (5,) each fingertip's capsule closes past its tip keypoint: the
    distal radius less the capsule's inset."""
    return shape.radii[:, 2] - shape.tip_inset


def start_reach(shape: HandShape) -> np.ndarray:
    """The reach the fit's log-ratios start from: ``tip_reach``, at least a
    tenth of the distal radius (a reach of 0, a keypoint on the skin's end,
    would pin a log-ratio)."""
    return np.maximum(tip_reach(shape), MIN_REACH * shape.radii[:, 2])


def tip_inset(radii: np.ndarray, reach: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The distal capsules' insets (5,) that close them ``reach`` past the tip
    keypoints, within the hand's limits (none negative: a capsule does not
    grow past its phalanx; none beyond MAX_TIP_INSET of the phalanx)."""
    return np.clip(radii[:, 2] - reach, 0.0, MAX_TIP_INSET * lengths[:, 2])


def palm_spread(shape: HandShape) -> float:
    """Index to little MCP distance across the hand (the keypoint part of the palm's width)."""
    return float(abs(shape.bases[1, 0] - shape.bases[4, 0]))


# --------------------------------------------------------------------------- scoring


class FrameScorer:
    """Chamfer values (F, C) of fixed frames' poses for any hand shape.

    Each frame's silhouettes are uploaded once, into an evaluator of their own;
    one kernel takes each new shape (``set_shape``: its hand model alone is
    uploaded) and reads the frames' tables (``adopt_frame``) instead of uploading
    them again (an upload costs some twenty launches at 128 px).
    ``rendered_to``: each frame's silhouettes before the forearm was cut out of
    them (``calibrate_shape``'s ``wrist_cut``), which the rendered half measures to."""

    def __init__(self, cameras: list[Camera], silhouettes: list[np.ndarray], settings: ChamferSettings | None = None,
                 backend: str = "warp", device: str = "cpu", kernel: dict | None = None,
                 rendered_to: list[np.ndarray] | None = None) -> None:
        from worker.evaluators import LocalEvaluator
        from worker.kernel_config import KernelConfig
        from worker.pose_chamfer import WarpPoseChamfer

        self.kernel = kernel  # KernelConfig fields (``--kernel``)
        self.cameras = list(cameras)
        self.settings = settings or ChamferSettings()
        self.backend = backend
        self.device = device
        self.silhouettes = [np.asarray(s, dtype=bool) for s in silhouettes]
        if rendered_to is not None and len(rendered_to) != len(self.silhouettes):
            raise ValueError(f"rendered_to: expected {len(self.silhouettes)} frames, got {len(rendered_to)}")
        self.rendered_to = None if rendered_to is None else [np.asarray(s, dtype=bool) for s in rendered_to]
        self.evaluations = 0
        self._banks = []
        self._kernel = None  # the Warp kernel that renders each shape asked for
        if backend == "warp":
            for j, sils in enumerate(self.silhouettes):
                ev = LocalEvaluator(HandShape.default(), self.cameras, self.settings, backend="warp",
                                    device=device, threads=1, kernel=kernel)
                ev.set_frame(j, sils, self._rendered_to(j))
                self._banks.append(ev)
            # without CUDA graphs: a graph is captured for one frame, and this kernel moves
            # to another frame on every call (two H200s: 6.2-7.8 ms a shape of 14 frames
            # at 192 px without, 9.7-11.8 with)
            self._kernel = WarpPoseChamfer(HandShape.default(), self.cameras, self.settings, device=device,
                                           config=KernelConfig.from_dict(kernel or {}, device,
                                                                         rig_image_size(self.cameras)),
                                           use_graphs=False)
        else:
            LocalEvaluator(HandShape.default(), self.cameras, self.settings, backend=backend)  # checks the backend

    @property
    def num_frames(self) -> int:
        return len(self.silhouettes)

    def _rendered_to(self, j: int) -> np.ndarray | None:
        return None if self.rendered_to is None else self.rendered_to[j]

    def evaluate(self, shape: HandShape, poses: list[np.ndarray] | np.ndarray,
                 frames: list[int] | None = None) -> list[np.ndarray]:
        """Distances (C, P_j) of candidate poses (P_j, 27) for ``shape``: ``poses[i]``
        in frame ``frames[i]`` (default: frame i)."""
        from worker.evaluators import LocalEvaluator

        self.evaluations += 1
        frames = list(range(len(poses))) if frames is None else list(frames)
        out = []
        if self.backend == "warp":
            kernel = self._kernel
            kernel.set_shape(shape)
            for j, p in zip(frames, poses):
                kernel.adopt_frame(self._banks[j].kernels[0])
                out.append(np.asarray(kernel.evaluate_poses(np.atleast_2d(p)), dtype=np.float64))
            return out
        ev = LocalEvaluator(shape, self.cameras, self.settings, backend=self.backend)
        for j, p in zip(frames, poses):
            ev.set_frame(j, self.silhouettes[j], self._rendered_to(j))
            out.append(np.asarray(ev.evaluate(np.atleast_2d(p)), dtype=np.float64))
        return out

    def distances(self, shape: HandShape, poses: np.ndarray, frames: list[int] | None = None) -> np.ndarray:
        """(F, C) chamfer of one pose a frame: ``poses[i]`` in frame ``frames[i]`` (default i)."""
        return np.stack([d[:, 0] for d in self.evaluate(shape, list(poses), frames)])

    def close(self) -> None:
        for ev in self._banks:
            ev.close()
        self._banks = []
        self._kernel = None


# --------------------------------------------------------------------------- frames and poses


def spread_frames(frames: np.ndarray, poses: np.ndarray, count: int) -> list[int]:
    """``count`` frames whose poses are far apart (farthest-point order in the
    joint angles and the global rotation, degrees): views and gestures as varied
    as the take has, which a uniform step in time need not give."""
    frames = np.asarray(frames)
    if count >= len(frames):
        return sorted(int(f) for f in frames)
    ang = np.asarray(poses, dtype=np.float64)[:, :24]
    chosen = [0]
    d = np.full(len(frames), np.inf)
    for _ in range(count - 1):
        diff = ang - ang[chosen[-1]]
        diff[:, 21:24] = wrap_degrees(diff[:, 21:24])
        d = np.minimum(d, np.linalg.norm(diff, axis=1))
        d[chosen] = -1.0
        chosen.append(int(np.argmax(d)))
    return sorted(int(frames[i]) for i in chosen)


def _pose_table(poses, source: str) -> dict[int, np.ndarray]:
    if isinstance(poses, Truth):
        return {int(f): p for f, p in zip(poses.frames, poses.poses)}
    if isinstance(poses, Mapping):
        out = {}
        for f, p in poses.items():
            a = np.asarray(p, dtype=np.float64)
            if a.shape != (NUM_DOF,) or not np.all(np.isfinite(a)):
                raise FormatError(source, f"poses[{f}]", f"expected {NUM_DOF} finite numbers, got shape {a.shape}")
            out[int(f)] = a
        return out
    raise TypeError(f"poses: expected a Truth or a mapping frame -> pose, got {type(poses).__name__}")


# the pose's blocks for the local search: the global rotation and position, then
# each digit's four angles (the little finger's with the palm fold)
POSE_BLOCKS = (np.arange(21, 27), np.arange(0, 4), np.arange(4, 8), np.arange(8, 12), np.arange(12, 16),
               np.arange(16, 21))


def refine_poses(scorer: FrameScorer, shape: HandShape, poses: np.ndarray, rounds: int = 4, candidates: int = 24,
                 sigma: tuple[float, float, float] = POSE_SIGMA, seed: int = 0) -> np.ndarray:
    """A few rounds of local random search per frame against ``shape``, a block
    of the pose at a time (``POSE_BLOCKS``: a digit's silhouette hardly depends
    on the other digits' angles, so a block's candidates are not drowned by
    noise in 27 dimensions): each block draws ``candidates`` poses around the
    current one, the spread halving every round, and keeps the best if its
    chamfer sum is lower."""
    rng = np.random.default_rng(seed)
    poses = np.array(poses, dtype=np.float64)
    std = np.empty(NUM_DOF)
    std[:21], std[21:24], std[24:27] = sigma
    best = scorer.distances(shape, poses).sum(axis=1)
    for r in range(rounds):
        for block in POSE_BLOCKS:
            cand = np.repeat(poses[:, None, :], candidates, axis=1)
            cand[..., block] += rng.standard_normal((len(poses), candidates, len(block))) * (std[block] * 0.5 ** r)
            cand[..., :21] = np.clip(cand[..., :21], HARD_LOWER[:21], HARD_UPPER[:21])
            cand[..., WRAP_MASK] = wrap_degrees(cand[..., WRAP_MASK])
            d = scorer.evaluate(shape, list(cand))
            for j in range(len(poses)):
                s = d[j].sum(axis=0)
                k = int(np.argmin(s))
                if s[k] < best[j]:
                    best[j] = s[k]
                    poses[j] = cand[j, k]
    return poses


# --------------------------------------------------------------------------- the fit


@dataclass
class ShapeReport:
    """What ``calibrate_shape`` did: per-camera chamfer (mean over the frames, pixels)
    with the start shape and the fitted one, and the fitted values."""

    cameras: list[str]
    frames: list[int]
    residual_before: dict[str, float]  # the start shape, the given poses
    residual_after: dict[str, float]  # the fitted shape, the poses the fit ended with
    residual_given_poses: dict[str, float]  # the fitted shape, the given poses
    start: dict[str, object]
    fitted: dict[str, object]
    parameters: list[str]
    cost_before: float  # mean chamfer over frames and cameras, pixels
    cost_after: float
    evaluations: int
    seconds: float
    message: str = ""
    pose_rounds: int = 0
    pose_change: float = 0.0  # mean keypoint move of the refined poses, units
    poses: np.ndarray | None = None  # (F, 27) the frames' poses the fit ended with


    def lines(self) -> list[str]:
        out = [f"shape from silhouettes: {len(self.frames)} frames x {len(self.cameras)} cameras, "
               f"{len(self.parameters)} parameters, {self.evaluations} evaluations, {self.seconds:.1f} s"]
        for c in self.cameras:
            out.append(f"  {c}: chamfer {self.residual_before[c]:.3f} -> {self.residual_after[c]:.3f} px"
                       + (f" ({self.residual_given_poses[c]:.3f} with the given poses)" if self.pose_rounds else ""))
        out.append(f"  palm_radius {self.start['palm_radius']:.3f} -> {self.fitted['palm_radius']:.3f}, "
                   f"insets: sides {self.start['palm_inset']:.3f} -> {self.fitted['palm_inset']:.3f}, "
                   f"knuckles {self.start['knuckle_inset']:.3f} -> {self.fitted['knuckle_inset']:.3f}, "
                   f"triangle radius {self.start['triangle_radius']:.3f} -> {self.fitted['triangle_radius']:.3f}, "
                   f"offset {self.start.get('palm_offset', 0.0):+.3f} -> {self.fitted.get('palm_offset', 0.0):+.3f}, "
                   f"palm spread {self.start['palm_spread']:.3f} -> {self.fitted['palm_spread']:.3f}, "
                   f"wrist width {self.start['wrist_width']:.3f} -> {self.fitted['wrist_width']:.3f}, "
                   f"hand_width {self.start['hand_width']:.3f} -> {self.fitted['hand_width']:.3f}")
        for d, name in enumerate(DIGITS):
            r0, r1 = self.start["radii"][d], self.fitted["radii"][d]
            out.append(f"  {name} radii " + ", ".join(f"{a:.3f} -> {b:.3f}" for a, b in zip(r0, r1))
                       + f", tip reach {self.start['tip_reach'][d]:.3f} -> {self.fitted['tip_reach'][d]:.3f}")
        return out

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "poses"}
        out["poses"] = None if self.poses is None else self.poses.tolist()
        return out


def _values(h: HandShape) -> dict[str, object]:
    return {"radii": h.radii.tolist(), "palm_radius": float(h.palm_radius), "hand_width": float(h.hand_width),
            "tip_inset": h.tip_inset.tolist(), "tip_reach": tip_reach(h).tolist(),
            "palm_inset": float(h.palm_inset), "knuckle_inset": float(h.knuckle_inset),
            "triangle_radius": float(h.triangle_radius), "palm_offset": float(h.palm_offset),
            "palm_spread": palm_spread(h), "wrist_width": float(abs(h.wrist[0, 0] - h.wrist[1, 0]))}


def _camera_means(d: np.ndarray, cameras: list[Camera]) -> dict[str, float]:
    return {cam.name: float(d[:, c].mean()) for c, cam in enumerate(cameras)}


def pattern_search(f: Callable[[np.ndarray], float], x0: np.ndarray, step: float, min_step: float,
                   max_evaluations: int, bound: float) -> tuple[np.ndarray, float, int, str]:
    """Hooke and Jeeves' pattern search on [-bound, bound]^n: a sweep of one
    step up or down in each coordinate (the direction that last worked first),
    then moves along the sweep's whole displacement, doubling while they improve;
    the step halves after a sweep that finds nothing.  No derivatives: the
    chamfer moves in pixel steps, and its slopes on either side of the optimum
    differ several-fold (a capsule grown past the silhouette pays the camera's
    whole distance, one shrunk inside it only the thin strip it uncovers)."""
    x = np.clip(np.asarray(x0, dtype=np.float64), -bound, bound)
    fx = f(x)
    evaluations = 1
    sign = np.ones(len(x))
    while step >= min_step:
        base, f_base = x.copy(), fx
        for k in range(len(x)):
            for s in (sign[k], -sign[k]):
                if evaluations >= max_evaluations:
                    return x, fx, evaluations, "evaluation limit"
                u = x.copy()
                u[k] = np.clip(u[k] + s * step, -bound, bound)
                if u[k] == x[k]:
                    continue
                fu = f(u)
                evaluations += 1
                if fu < fx:
                    x, fx, sign[k] = u, fu, s
                    break
        if fx >= f_base:
            step /= 2
            continue
        d = x - base
        while evaluations < max_evaluations:
            u = np.clip(x + d, -bound, bound)
            fu = f(u)
            evaluations += 1
            if fu >= fx:
                break
            x, fx = u, fu
            d = 2 * d
    return x, fx, evaluations, "step below min_step"


def fit_widths(scorer: FrameScorer, h0: HandShape, poses: np.ndarray, which: ShapeParameters = ShapeParameters(),
               taper_weight: float = TAPER_WEIGHT, prior_weight: float = PRIOR_WEIGHT,
               width_prior: float = WIDTH_PRIOR, step: float = STEP, min_step: float = MIN_STEP,
               max_evaluations: int = MAX_EVALUATIONS, theta0: np.ndarray | None = None,
               log: Callable[[str], None] | None = None, every_s: float = 10.0,
               frames: list[int] | None = None) -> tuple[np.ndarray, float, int, str]:
    """Solve for theta with the poses held fixed: the mean chamfer over frames
    (``frames``: those of the scorer's to use, default all) and cameras plus
    K_taper and K_prior, by ``pattern_search``.  Returns (theta, objective,
    evaluations, why it stopped)."""
    frames = list(range(scorer.num_frames)) if frames is None else list(frames)
    poses = np.asarray(poses)[frames]
    n = which.size
    prior = np.full(n, prior_weight)
    k = which.width + which.wrist
    if k:
        prior[n - k:] = max(prior_weight, width_prior)

    state = {"n": 0, "best": math.inf, "last": time.monotonic()}

    def objective(theta: np.ndarray) -> float:
        d = scorer.distances(apply_parameters(h0, which, theta), poses, frames)
        j = float(d.mean()) + float(np.sum((prior * theta) ** 2))
        if which.radii and taper_weight > 0:
            lr = theta[:15].reshape(5, 3)
            j += taper_weight * float(np.sum((lr[:, 0] - 2 * lr[:, 1] + lr[:, 2]) ** 2))
        state["n"] += 1
        state["best"] = min(state["best"], j)
        if log is not None and time.monotonic() - state["last"] >= every_s:
            state["last"] = time.monotonic()
            log(f"shape: {state['n']} evaluations, objective {state['best']:.4f}")
        return j

    x0 = np.zeros(n) if theta0 is None else np.asarray(theta0, dtype=np.float64)
    return pattern_search(objective, x0, step, min_step, max_evaluations, math.log(BOUND))


def calibrate_shape(sequence: str | Path | Sequence, shape: HandShape, poses, frames: list[int] | None = None, *,
                    num_frames: int = DEFAULT_NUM_FRAMES, cameras: list[Camera] | None = None,
                    calibration: str | Path | None = None, segmenter=None,
                    settings: ChamferSettings | None = None, backend: str = "warp", device: str = "cpu",
                    which: ShapeParameters = ShapeParameters(), taper_weight: float = TAPER_WEIGHT,
                    prior_weight: float = PRIOR_WEIGHT, width_prior: float = WIDTH_PRIOR,
                    step: float = STEP, min_step: float = MIN_STEP,
                    max_evaluations: int = MAX_EVALUATIONS, pose_rounds: int = POSE_ROUNDS,
                    alternations: int = ALTERNATIONS, trim: float = TRIM,
                    poses_source: str = "<poses>", kernel: dict | None = None, wrist_cut: float | None = None,
                    log: Callable[[str], None] | None = None) -> tuple[HandShape, ShapeReport]:
    """Fit the widths of ``shape`` to the silhouettes of ``sequence`` on frames with known poses.

    ``poses``: a ``Truth`` (``truth.npz``) or a mapping frame -> pose (27,).
    ``frames``: the frames to fit on (each must have a pose); default
    ``num_frames`` of the posed frames, as far apart in pose as possible.
    ``cameras``: default the sequence's cameras from ``calibration`` (default
    the sequence's calibration.toml).  ``pose_rounds`` > 0 alternates the width
    fit with that many rounds of local pose search per frame (``alternations``
    times).  ``trim`` leaves the worst-explained fraction of the frames out of
    each width fit (chosen afresh before each).  ``kernel``: KernelConfig fields
    of the Warp chamfer (``--kernel``).
    Returns the new shape and a report; the shape differs from ``shape`` only in
    the fitted widths."""
    t0 = time.perf_counter()
    say = log or (lambda m: None)
    if which.size == 0:
        raise ValueError("which: nothing to fit")
    if not 0 <= trim < 1:
        raise ValueError(f"trim: expected a fraction in [0, 1), got {trim}")
    seq = sequence if isinstance(sequence, Sequence) else Sequence.open(sequence)
    try:
        names = list(seq.info.cameras)
        cal_path = Path(calibration) if calibration is not None else seq.calibration_path
        if cameras is None:
            try:
                cameras = select_cameras(load_calibration(cal_path), names)
            except ValueError as e:
                if isinstance(e, FormatError):
                    raise
                raise FormatError(cal_path, "cameras", f"{e}; the sequence {seq.root} has {names}") from None
        cam_names = [c.name for c in cameras]
        if cam_names != names:
            raise FormatError(cal_path, "cameras", f"expected the sequence's cameras {names}, got {cam_names}")
        sizes = {tuple(c.size) for c in cameras}
        if sizes != {tuple(seq.info.image_size)}:
            raise FormatError(cal_path, "image_size",
                              f"the cameras' image sizes {sorted(sizes)} differ from the sequence's "
                              f"{tuple(seq.info.image_size)} ({seq.root / 'sequence.toml'})")
        table = _pose_table(poses, poses_source)
        if not table:
            raise FormatError(poses_source, "frames", "no posed frames")
        if frames is None:
            posed = np.array(sorted(f for f in table if seq.info.has_frame(f)), dtype=np.int64)
            if len(posed) == 0:
                raise FormatError(poses_source, "frames", f"no posed frame lies in the sequence {seq.root}")
            frames = spread_frames(posed, np.stack([table[int(f)] for f in posed]), num_frames)
        frames = [int(f) for f in frames]
        missing = [f for f in frames if f not in table]
        if missing:
            raise FormatError(poses_source, "frames", f"frames {missing[:8]}{' ...' if len(missing) > 8 else ''} "
                              f"have no pose (it has {len(table)} frames, {min(table)}..{max(table)})")
        outside = [f for f in frames if not seq.info.has_frame(f)]
        if outside:
            raise FormatError(seq.root / "sequence.toml", "num_frames",
                              f"frames {outside[:8]} are outside the sequence")
        from common.segmentation import check_segmentable, load_silhouettes

        check_segmentable(seq, names, segmenter)
        sils = [load_silhouettes(seq, f, names, segmenter) for f in frames]
        whole = None
        if wrist_cut is not None:
            from common.wrist import cut_beyond_wrist

            # the forearm no width of the hand explains (common/wrist.py), out of
            # the camera half only: the cut keeps what the start's rendering
            # covers, and a true palm thicker than the start's loses its edge in
            # views along the arm, where the rendered half measured to the cut
            # silhouette would count a thicker palm off it (a foreign palm with
            # one true thickness: 0.92 of it with the cut in both halves, 1.01
            # with the rendered half measured to the whole silhouette)
            whole = sils
            sils = [cut_beyond_wrist(s, table[f], shape, cameras, wrist_cut) for s, f in zip(sils, frames)]
    finally:
        if not isinstance(sequence, Sequence):
            seq.close()
    P = np.stack([table[f] for f in frames])
    say(f"shape: {len(frames)} frames x {len(cameras)} cameras, {which.size} parameters ({backend})")
    scorer = FrameScorer(cameras, sils, settings, backend=backend, device=device, kernel=kernel, rendered_to=whole)
    try:
        d0 = scorer.distances(shape, P)
        P0 = P.copy()
        theta = None
        message = ""
        stages = 1 + (int(alternations) if pose_rounds > 0 else 0)
        for stage in range(stages):
            if stage > 0:
                P = refine_poses(scorer, apply_parameters(shape, which, theta), P, rounds=pose_rounds, seed=stage)
            used = list(range(len(P)))
            if trim > 0:
                # the frames the current shape and poses explain worst are the
                # likeliest to hold a pose that no width can mend
                per = scorer.distances(apply_parameters(shape, which, np.zeros(which.size) if theta is None
                                                        else theta), P).mean(axis=1)
                keep = max(1, int(round(len(P) * (1 - trim))))
                used = sorted(int(j) for j in np.argsort(per)[:keep])
            theta, _, _, message = fit_widths(scorer, shape, P, which, taper_weight, prior_weight, width_prior,
                                              step if stage == 0 else step / 4, min_step, max_evaluations,
                                              theta0=theta, log=say, frames=used)
            d_stage = scorer.distances(apply_parameters(shape, which, theta), P)
            say(f"shape: stage {stage + 1}/{stages}: mean chamfer {d0.mean():.3f} -> {d_stage.mean():.3f} px")
        fitted = apply_parameters(shape, which, theta)
        d1 = scorer.distances(fitted, P)
        d_shape = d1 if stages == 1 else scorer.distances(fitted, P0)
        evaluations = scorer.evaluations
    finally:
        scorer.close()
    from common.hand import keypoints3d

    move = float(np.linalg.norm(keypoints3d(P, fitted) - keypoints3d(P0, fitted), axis=-1).mean())
    report = ShapeReport(cameras=[c.name for c in cameras], frames=frames,
                         residual_before=_camera_means(d0, cameras), residual_after=_camera_means(d1, cameras),
                         residual_given_poses=_camera_means(d_shape, cameras),
                         start=_values(shape), fitted=_values(fitted), parameters=which.names(),
                         cost_before=float(np.mean(d0)), cost_after=float(np.mean(d1)),
                         evaluations=evaluations, seconds=time.perf_counter() - t0, message=message,
                         pose_rounds=int(pose_rounds), pose_change=move, poses=P)
    return fitted, report


def calibrate_shape_files(seq: str | Path, hand: str | Path | None, truth: str | Path, out: str | Path, *,
                          frames: list[int] | None = None, num_frames: int = DEFAULT_NUM_FRAMES,
                          calibration: str | Path | None = None, segmenter: str | Path | None = None,
                          backend: str = "warp", device: str = "cpu", pose_rounds: int = POSE_ROUNDS,
                          report_out: str | Path | None = None, log: Callable[[str], None] | None = None,
                          **kwargs) -> ShapeReport:
    """``phalanx calibrate shape SEQ --hand hand.toml --truth truth.npz --out hand.toml``:
    read the inputs, fit, print the report through ``log`` (default click.echo)
    and write the new hand.toml atomically (``out`` may be ``hand``), and the
    report as JSON to ``report_out`` if given.  ``hand`` None means SEQ/hand.toml
    if there is one, else the default hand (as ``track`` and ``solve-truth`` read it);
    ``kwargs`` go to ``calibrate_shape``."""
    import click

    say = log or click.echo
    seq = Path(seq)
    hand_path = Path(hand) if hand is not None else seq / "hand.toml"
    shape = HandShape.load(hand_path) if hand_path.exists() or hand is not None else HandShape.default()
    truth_obj = Truth.from_npz(truth)
    seg = None
    if segmenter is not None:
        from common.segmentation import SkinSegmenter

        seg = SkinSegmenter.load(segmenter)
    fitted, report = calibrate_shape(seq, shape, truth_obj, frames, num_frames=num_frames, calibration=calibration,
                                     segmenter=seg, backend=backend, device=device, pose_rounds=pose_rounds,
                                     poses_source=str(truth), log=say, **kwargs)
    for line in report.lines():
        say(line)
    fitted.save(out)  # atomic
    say(f"wrote {out}")
    if report_out is not None:
        import json

        from common.atomic import atomic_write_bytes

        atomic_write_bytes(Path(report_out), json.dumps(report.to_dict(), indent=1).encode())
        say(f"wrote {report_out}")
    return report


__all__ = ["calibrate_shape", "calibrate_shape_files", "ShapeReport", "ShapeParameters", "FrameScorer",
           "apply_parameters", "width_scaled", "spread_frames", "refine_poses", "fit_widths",
           "pattern_search", "palm_spread"]
