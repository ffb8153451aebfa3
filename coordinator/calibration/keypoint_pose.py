"""Hand pose from labelled 2D keypoints (seed eq. 3.2 with the soft constraints 3.3-3.4).

    min_p  sum_c sum_i w_ci || C(P_i(p; h), theta_c) - x_ci ||^2  +  K_pose(p)

solved with scipy's trust-region least squares.  The start comes from the
labels themselves: keypoints triangulated over the cameras, a rigid fit
(Kabsch) of the palm keypoints of each gesture template, and one solve per
template; the best is kept.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from common.camera import Camera
from common.gestures import GESTURES, gesture_local
from common.hand import HandShape, forward_kinematics, matrix_to_euler
from common.pose import NUM_DOF, soft_penalty_residuals

PALM_KEYPOINTS = [0, 4, 8, 12, 16, 20, 21]  # thumb CMC, finger MCPs, wrist points


@dataclass
class PoseFit:
    pose: np.ndarray  # (27,)
    rms_px: float  # weighted RMS reprojection error over the labels
    cost: float
    success: bool
    message: str


def triangulate(cameras: list[Camera], labels: np.ndarray) -> np.ndarray:
    """World points (K, 3) from labels (C, K, 3) [x, y, w] by weighted linear triangulation
    (distortion is ignored for this starting value)."""
    C, K, _ = labels.shape
    out = np.zeros((K, 3))
    for k in range(K):
        rows = []
        for c, cam in enumerate(cameras):
            x, y, w = labels[c, k]
            if w <= 0:
                continue
            P = cam.matrix @ np.hstack([cam.R_cam_from_world, cam.translation[:, None]])
            rows.append(np.sqrt(w) * (x * P[2] - P[0]))
            rows.append(np.sqrt(w) * (y * P[2] - P[1]))
        if len(rows) < 4:
            raise ValueError(f"keypoint {k} is labelled with positive weight in fewer than two cameras")
        _, _, vt = np.linalg.svd(np.asarray(rows))
        X = vt[-1]
        out[k] = X[:3] / X[3]
    return out


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising || R src + t - dst || (points as rows)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def _reprojection(flat: np.ndarray, shape: HandShape, cameras: list[Camera], labels: np.ndarray,
                  sqrt_w: np.ndarray) -> np.ndarray:
    """Eq. 3.2's weighted reprojection residuals of the poses ``flat`` (n, 27): (n, C, 22, 2)."""
    kp = forward_kinematics(flat, shape).keypoints  # (n, 22, 3)
    return np.stack([(cam.project(kp) - labels[c, :, :2]) * sqrt_w[c][:, None] for c, cam in enumerate(cameras)],
                    axis=1)


def _residuals(p: np.ndarray, shape: HandShape, cameras: list[Camera], labels: np.ndarray,
               sqrt_w: np.ndarray) -> np.ndarray:
    """Eq. 3.2's weighted reprojection residuals and eq. 3.3's soft penalty of
    the poses ``p`` (..., 27): (..., C * 22 * 2 + 27)."""
    p = np.asarray(p, dtype=np.float64)
    flat = p.reshape(-1, NUM_DOF)
    res = _reprojection(flat, shape, cameras, labels, sqrt_w)
    out = np.concatenate([res.reshape(len(flat), -1), soft_penalty_residuals(flat)], axis=1)
    return out.reshape(p.shape[:-1] + (-1,))


def reprojection_cost(poses: np.ndarray, shape: HandShape, cameras: list[Camera], labels: np.ndarray) -> np.ndarray:
    """(N,) eq. 3.2's sum_c,k w_ck |P_c(FK(x)_k) - u_ck|^2 (pixels^2) of each of ``poses``
    (N, 27) against ``labels`` (C, 22, 3) rows [x, y, w] (negative weights count as 0)."""
    labels = np.asarray(labels, dtype=np.float64)
    flat = np.asarray(poses, dtype=np.float64).reshape(-1, NUM_DOF)
    res = _reprojection(flat, shape, cameras, labels, np.sqrt(np.clip(labels[:, :, 2], 0, None)))
    return (res * res).reshape(len(flat), -1).sum(axis=1)


def _jacobian(p: np.ndarray, *args) -> np.ndarray:
    """Forward differences of ``_residuals``, as ``least_squares``' "2-point"
    takes them (step sqrt(eps) * max(1, |p|)), with the 27 shifted poses in one
    batched forward kinematics instead of 27 calls."""
    h = _FD_STEP * np.where(p >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(p))
    h = (p + h) - p  # the step the shifted pose actually takes
    r0 = _residuals(p, *args)
    shifted = _residuals(p + np.diag(h), *args)  # row j: p with p_j moved by h_j
    return ((shifted - r0) / h[:, None]).T


_FD_STEP = float(np.sqrt(np.finfo(np.float64).eps))


def fit_pose(cameras: list[Camera], labels: np.ndarray, shape: HandShape,
             start: np.ndarray | None = None, max_nfev: int = 400) -> PoseFit:
    """Solve eq. 3.2 for one frame.  ``labels`` is (C, 22, 3) rows [x, y, w]."""
    labels = np.asarray(labels, dtype=np.float64)
    if labels.shape != (len(cameras), 22, 3):
        raise ValueError(f"labels: expected shape ({len(cameras)}, 22, 3), got {labels.shape}")
    if not np.all(np.isfinite(labels)):
        raise ValueError("labels: contain non-finite values")
    sqrt_w = np.sqrt(np.clip(labels[:, :, 2], 0, None))
    starts = []
    if start is not None:
        starts.append(np.asarray(start, dtype=np.float64))
    else:
        world = triangulate(cameras, labels)
        for g in GESTURES:
            local = np.concatenate([gesture_local(g), np.zeros(6)])
            kp_local = forward_kinematics(local, shape).keypoints[0]
            R, t = kabsch(kp_local[PALM_KEYPOINTS], world[PALM_KEYPOINTS])
            starts.append(np.concatenate([gesture_local(g), matrix_to_euler(R), t]))
    best = None
    for s0 in starts:
        r = least_squares(_residuals, s0, jac=_jacobian, args=(shape, cameras, labels, sqrt_w),
                          method="trf", x_scale=np.r_[np.full(24, 10.0), np.full(3, 1.0)],
                          max_nfev=max_nfev)
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    n = max(float(np.sum(labels[:, :, 2] > 0)), 1.0)
    proj_res = best.fun[:-NUM_DOF].reshape(-1, 2)
    wsum = float(np.sum(labels[:, :, 2]))
    rms = float(np.sqrt(np.sum(proj_res ** 2) / max(wsum, 1e-12))) if n else float("nan")
    pose = best.x.copy()
    pose[21:24] = (pose[21:24] + 180.0) % 360.0 - 180.0
    return PoseFit(pose, rms, float(best.cost), bool(best.success), str(best.message))
