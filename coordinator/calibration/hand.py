"""Hand-shape calibration from labelled keypoints (seed 3.4, eq. 3.5).

    min_{h, p^f}  sum_f [ sum_c sum_i w_ci^f || C(P_i(p^f; h), theta_c) - x_ci^f ||^2 + K_pose(p^f) ] + K_shape(h)

Steps (as in the seed): a start h0 from Buchholz's proportions with the
phalanx lengths measured on the triangulated labels, one pose per frame by
eq. 3.2 (``keypoint_pose.fit_pose``), then h and all poses jointly.

K_shape is the seed's list of gauge constraints (the hand frame and each digit
frame may turn without changing a single keypoint).  Here they are hard, built
into the parametrisation, because a removed null direction cannot slow the
solver down or drift:

* the wrist points stay on the start's wrist line, symmetric about its midpoint
  (origin at the wrist midpoint, the wrist segment along x); only their distance
  is solved;
* the middle MCP keeps the start's z, which fixes the roll about the wrist line;
* the first flexion axis of every digit keeps its start direction in the digit
  frame, which fixes the digit frame's roll about its own y (the rest rotation
  absorbs it);
* the finger PIP/DIP axes and the MCP abduction axis, and the thumb MCP/IP axes,
  turn only about the digit's y, so they keep no y component (they stay in the
  xz plane of the digit frame);
* the thumb's abduction axis turns only about its flexion axis, so the two base
  axes stay perpendicular.

A weak pull towards h0 completes K_shape: directions that the labelled poses
never excite (an abduction axis of a finger that never spreads) stay at
Buchholz's values instead of wandering.  Capsule radii are not solved: the
keypoints do not see them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from common.camera import Camera
from common.gestures import GESTURES, gesture_local
from common.hand import (BUCHHOLZ_RATIOS, MAX_TIP_INSET, HandShape, axis_angle_matrices, forward_kinematics,
                         matrix_to_euler)
from common.pose import NUM_DOF, soft_penalty_residuals

from coordinator.calibration.cameras import CalibrationError
from coordinator.calibration.keypoint_pose import fit_pose, kabsch, triangulate

MIDDLE = 2
# parameter blocks of the shape vector, in order
_N_LEN, _N_BASE, _N_WRIST, _N_REST, _N_AXES, _N_FOLD = 15, 14, 1, 15, 15, 2
N_SHAPE = _N_LEN + _N_BASE + _N_WRIST + _N_REST + _N_AXES + _N_FOLD
# the weak pull to h0 (K_shape's last term), per unit and per degree; small next
# to one pixel of one label so that it only decides unobserved directions
PRIOR_PER_UNIT = 0.05
PRIOR_PER_DEGREE = 0.01


@dataclass
class HandCalibrationResult:
    shape: HandShape
    poses: dict[int, np.ndarray]  # frame -> (27,)
    rms_px: dict[str, float]  # weighted RMS reprojection error per camera, joint solve
    rms_px_start: dict[str, float]  # the same with h0 and the per-frame poses
    keypoint_error: dict[int, float]  # frame -> mean distance of the model keypoints to the triangulated labels
    cost: float
    success: bool
    message: str = ""
    frames: list[int] = field(default_factory=list)

    @property
    def max_rms_px(self) -> float:
        return max(self.rms_px.values())


class _ShapeModel:
    """h(theta): the gauge-fixed shape parameters around a start h0."""

    def __init__(self, h0: HandShape) -> None:
        self.h0 = h0
        self.mid = h0.wrist.mean(axis=0)
        half = (h0.wrist[0] - h0.wrist[1]) / 2
        self.half_width0 = float(np.linalg.norm(half))
        self.wrist_dir = half / self.half_width0
        self.base_free = np.ones((5, 3), dtype=bool)
        self.base_free[MIDDLE, 2] = False
        # two directions perpendicular to the start's fold axis, to tilt it
        u = np.cross(h0.fold_axis, [1.0, 0, 0] if abs(h0.fold_axis[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        self.fold_perp = np.stack([u, np.cross(h0.fold_axis, u)])

    def theta0(self) -> np.ndarray:
        h = self.h0
        return np.concatenate([h.lengths.ravel(), h.bases[self.base_free], [self.half_width0],
                               h.rest_rotation.ravel(), np.zeros(_N_AXES), np.zeros(_N_FOLD)])

    def scales(self) -> np.ndarray:
        """Prior weights per parameter (a unit of length or a degree)."""
        return np.concatenate([np.full(_N_LEN + _N_BASE + _N_WRIST, PRIOR_PER_UNIT),
                               np.full(_N_REST + _N_AXES, PRIOR_PER_DEGREE),
                               np.full(_N_FOLD, PRIOR_PER_DEGREE)])

    def shape(self, theta: np.ndarray) -> HandShape:
        h0 = self.h0
        i = 0
        lengths = theta[i:i + _N_LEN].reshape(5, 3)
        i += _N_LEN
        bases = h0.bases.copy()
        bases[self.base_free] = theta[i:i + _N_BASE]
        i += _N_BASE
        d = theta[i]
        i += _N_WRIST
        # wrist_radial, wrist_ulnar = m +- d u: on the start's wrist line, about its midpoint
        wrist = np.stack([self.mid + d * self.wrist_dir, self.mid - d * self.wrist_dir])
        rest = theta[i:i + _N_REST].reshape(5, 3)
        i += _N_REST
        ang = theta[i:i + _N_AXES].reshape(5, 3)
        i += _N_AXES
        y = np.array([0.0, 1.0, 0.0])
        axes = h0.axes.copy()
        for dg in range(5):
            # flex1, flex2 turn about the digit's y: they keep their (zero) y component
            Ry = axis_angle_matrices(y, ang[dg, 1:3])
            axes[dg, 1] = Ry[0] @ h0.axes[dg, 1]
            axes[dg, 2] = Ry[1] @ h0.axes[dg, 2]
            if dg == 0:
                # thumb abduction turns about the flexion axis: the base axes stay perpendicular
                axes[0, 3] = axis_angle_matrices(h0.axes[0, 0], ang[0, 0:1])[0] @ h0.axes[0, 3]
            else:
                axes[dg, 3] = axis_angle_matrices(y, ang[dg, 0:1])[0] @ h0.axes[dg, 3]
        tilt = np.radians(theta[i:i + _N_FOLD])
        fold = h0.fold_axis + tilt @ self.fold_perp
        # |.|: a finite-difference step must not make a short phalanx negative
        lengths = np.abs(lengths) + 1e-6
        # every other field (radii, the palm's widths and offset, the fold) as the start's
        return dataclasses.replace(h0, lengths=lengths, bases=bases, wrist=wrist, rest_rotation=rest, axes=axes,
                                   fold_axis=fold,
                                   tip_inset=np.minimum(h0.tip_inset, MAX_TIP_INSET * lengths[:, 2]))


def _weighted_rms(res: np.ndarray, w: np.ndarray) -> float:
    """res (..., 2) already multiplied by sqrt(w); w (...)."""
    return float(np.sqrt(np.sum(res ** 2) / max(float(np.sum(w)), 1e-12)))


def initial_shape(cameras: list[Camera], labels: np.ndarray) -> HandShape:
    """Buchholz's hand scaled to the labels: length and width fitted to the measured
    phalanges and knuckle spread, the phalanx lengths the measured means (seed 3.4)."""
    pts = []
    for lab in labels:
        try:
            pts.append(triangulate(cameras, lab))
        except ValueError:
            continue  # a frame with a keypoint in fewer than two cameras says nothing here
    if not pts:
        raise CalibrationError("no labelled frame has every keypoint in two cameras; cannot measure the hand")
    X = np.stack(pts)  # (F, 22, 3)
    idx = np.arange(5)[:, None] * 4 + np.arange(3)[None, :]
    seg = np.linalg.norm(X[:, idx + 1] - X[:, idx], axis=-1).mean(axis=0)  # (5, 3)
    ratios = BUCHHOLZ_RATIOS[:, 1:]
    # least-squares hand length: seg ~ L * ratios
    L = float(np.sum(seg * ratios) / np.sum(ratios ** 2))
    spread = float(np.linalg.norm(X[:, 4] - X[:, 16], axis=-1).mean())
    # the default spreads index..little MCPs over 0.70 of the width
    W = spread / 0.70
    if not (np.isfinite(L) and L > 0 and np.isfinite(W) and W > 0):
        raise CalibrationError("the triangulated labels give no usable hand length")
    h = HandShape.default(L, W)
    h.lengths = np.clip(seg, 0.05 * L, None)
    return h


def _template_start(cameras: list[Camera], labels: np.ndarray, h: HandShape) -> np.ndarray | None:
    """The gesture template, rigidly placed on the triangulated labels, that fits them best.

    fit_pose would otherwise solve from every template; choosing one here by a
    cheap rigid fit over all 22 keypoints makes the per-frame starts three times faster."""
    try:
        world = triangulate(cameras, labels)
    except ValueError:
        return None  # fit_pose finds its own start (and reports what is missing)
    best, best_err = None, np.inf
    for g in GESTURES:
        local = np.concatenate([gesture_local(g), np.zeros(6)])
        kp_local = forward_kinematics(local, h).keypoints[0]
        R, t = kabsch(kp_local, world)
        err = float(np.sum((kp_local @ R.T + t - world) ** 2))
        if err < best_err:
            best, best_err = np.concatenate([gesture_local(g), matrix_to_euler(R), t]), err
    return best


def calibrate_hand(cameras: list[Camera], labels: dict[int, np.ndarray], shape: HandShape | None = None,
                   max_rms_px: float = 5.0, min_frames: int = 3, max_nfev: int = 50,
                   start_nfev: int = 60) -> HandCalibrationResult:
    """Solve eq. 3.5: the hand shape and every labelled frame's pose.

    ``labels[frame]`` is (C, 22, 3) rows [x, y, w] for ``cameras``.  ``shape`` is the
    start (default: Buchholz's proportions fitted to the labels).  Raises
    CalibrationError when the labels cannot be explained by one hand (final RMS
    reprojection error above ``max_rms_px`` in some camera) or are too few."""
    C = len(cameras)
    frames = sorted(int(f) for f in labels)
    if len(frames) < min_frames:
        raise CalibrationError(f"hand calibration needs at least {min_frames} labelled frames, got {len(frames)}")
    L = np.stack([np.asarray(labels[f], dtype=np.float64) for f in frames])
    if L.shape[1:] != (C, 22, 3):
        raise ValueError(f"labels: expected (C, 22, 3) per frame with C = {C}, got {L.shape[1:]}")
    if not np.all(np.isfinite(L)) or np.any(L[..., 2] < 0):
        raise ValueError("labels: contain non-finite values or negative weights")
    F = len(frames)
    h0 = shape if shape is not None else initial_shape(cameras, L)
    model = _ShapeModel(h0)

    # eq. 3.2 per frame with h0: the poses' start
    starts: list[np.ndarray] = []
    for j, f in enumerate(frames):
        s0 = _template_start(cameras, L[j], h0)
        if s0 is None:
            if not starts:
                raise CalibrationError(f"frame {f}: some keypoint is labelled in fewer than two cameras, and "
                                       "no earlier frame gives its pose a start; label it or leave it out")
            s0 = starts[-1]  # a partly labelled frame starts from its predecessor
        starts.append(fit_pose(cameras, L[j], h0, start=s0, max_nfev=start_nfev).pose)
    poses0 = np.stack(starts)
    sqrt_w = np.sqrt(L[..., 2])  # (F, C, 22)
    xy = L[..., :2]

    def reprojection(h: HandShape, poses: np.ndarray) -> np.ndarray:
        kp = forward_kinematics(poses, h).keypoints  # (F, 22, 3)
        # sqrt(w_ci^f) (C(P_i(p^f; h), theta_c) - x_ci^f), all frames and cameras at once
        proj = np.stack([cam.project(kp) for cam in cameras], axis=1)  # (F, C, 22, 2)
        return (proj - xy) * sqrt_w[..., None]

    theta0 = model.theta0()
    prior_w = model.scales()
    n_frame_rows = C * 22 * 2 + NUM_DOF

    def residuals(x: np.ndarray) -> np.ndarray:
        theta = x[:N_SHAPE]
        poses = x[N_SHAPE:].reshape(F, NUM_DOF)
        rep = reprojection(model.shape(theta), poses).reshape(F, -1)
        # K_pose of eq. 3.3 per frame, then K_shape's pull to h0
        per_frame = np.concatenate([rep, soft_penalty_residuals(poses)], axis=1)
        return np.concatenate([per_frame.ravel(), prior_w * (theta - theta0)])

    # the poses of different frames are independent given h: block-diagonal in the poses
    n_rows = F * n_frame_rows + N_SHAPE
    S = lil_matrix((n_rows, N_SHAPE + F * NUM_DOF), dtype=np.int8)
    for j in range(F):
        r0 = j * n_frame_rows
        S[r0:r0 + n_frame_rows, :N_SHAPE] = 1
        S[r0:r0 + n_frame_rows, N_SHAPE + j * NUM_DOF:N_SHAPE + (j + 1) * NUM_DOF] = 1
    S[F * n_frame_rows + np.arange(N_SHAPE), np.arange(N_SHAPE)] = 1

    x0 = np.concatenate([theta0, poses0.ravel()])
    start = reprojection(h0, poses0)
    # ftol 1e-6: the keypoints settle to well under a tenth of a unit long before 1e-8
    sol = least_squares(residuals, x0, jac_sparsity=S.tocsr(), method="trf", x_scale="jac",
                        ftol=1e-6, max_nfev=max_nfev)
    theta = sol.x[:N_SHAPE]
    poses = sol.x[N_SHAPE:].reshape(F, NUM_DOF).copy()
    poses[:, 21:24] = (poses[:, 21:24] + 180.0) % 360.0 - 180.0
    h = model.shape(theta)
    rep = reprojection(h, poses)
    rms = {cam.name: _weighted_rms(rep[:, c], L[:, c, :, 2]) for c, cam in enumerate(cameras)}
    rms_start = {cam.name: _weighted_rms(start[:, c], L[:, c, :, 2]) for c, cam in enumerate(cameras)}
    kp = forward_kinematics(poses, h).keypoints
    kerr = {}
    for j, f in enumerate(frames):
        try:
            kerr[f] = float(np.linalg.norm(kp[j] - triangulate(cameras, L[j]), axis=1).mean())
        except ValueError:
            kerr[f] = float("nan")
    result = HandCalibrationResult(h, {f: poses[j] for j, f in enumerate(frames)}, rms, rms_start, kerr,
                                   float(sol.cost), bool(sol.success), str(sol.message), frames)
    bad = {n: r for n, r in rms.items() if not np.isfinite(r) or r > max_rms_px}
    if bad:
        raise CalibrationError(
            "no single hand explains the labels with these cameras: RMS reprojection error "
            + ", ".join(f"{n} {r:.2f} px" for n, r in bad.items()) + f" exceeds {max_rms_px} px")
    return result


__all__ = ["calibrate_hand", "HandCalibrationResult", "initial_shape"]
