"""Camera calibration from labelled hand keypoints (seed 3.3, eq. 3.1).

    min  sum_f [ sum_c sum_i w_ci^f || C(W_i^f, theta_c) - x_ci^f ||^2  +  (||W_a^f - W_b^f|| - L)^2 ]

over the extrinsics theta_c of every camera (and, optionally, one field of view
per camera) and the 3D keypoints W_i^f of the labelled frames.  Camera 0 is the
world frame (origin at its centre, axes its axes), as in the seed; the scale is
fixed by a segment of known length (the index MCP-PIP phalanx, 5 units).

The seed squares the whole reprojection sum once more and leaves the length
term unsquared; neither keeps the problem a least-squares one, so this solver
uses the ordinary residuals sqrt(w) (C(W) - x) and (||W_a - W_b|| - L).  Scale
is a pure gauge of the reprojection term, so the length residuals only choose
it; the result is rescaled afterwards so that the mean solved length is exactly L.

The start needs no guess: the essential matrix between camera 0 and each
other camera (from the points both labelled), its decomposition into R and a
unit t, and the known segment to give t its length.  All cameras and points are
then refined jointly with a sparse Jacobian (a point only touches the rows of
its own observations).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from common.camera import Camera, matrix_to_rodrigues, rodrigues_to_matrix


class CalibrationError(ValueError):
    """The labels cannot determine what was asked for (too few, degenerate or inconsistent)."""


@dataclass
class CalibrationResult:
    cameras: list[Camera]
    points: dict[int, np.ndarray]  # frame -> (22, 3) world keypoints, NaN where undetermined
    rms_px: dict[str, float]  # weighted RMS reprojection error per camera
    num_points: dict[str, int]  # labelled observations (w > 0) used per camera
    scale_lengths: np.ndarray  # solved scale-segment length per frame that has it
    cost: float
    success: bool
    message: str = ""
    frames: list[int] = field(default_factory=list)

    @property
    def max_rms_px(self) -> float:
        return max(self.rms_px.values())


# --------------------------------------------------------------------------- helpers

def _check_labels(labels: dict[int, np.ndarray], num_cameras: int) -> tuple[list[int], np.ndarray]:
    if not labels:
        raise CalibrationError("no labelled frames given")
    frames = sorted(int(f) for f in labels)
    stack = []
    for f in frames:
        a = np.asarray(labels[f], dtype=np.float64)
        if a.shape != (num_cameras, 22, 3):
            raise ValueError(f"labels[{f}]: expected shape ({num_cameras}, 22, 3), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"labels[{f}]: contains non-finite values")
        if np.any(a[:, :, 2] < 0):
            raise ValueError(f"labels[{f}]: weights must be non-negative")
        stack.append(a)
    return frames, np.stack(stack)  # (F, C, 22, 3)


def _projection(R: np.ndarray, t: np.ndarray, focal: np.ndarray, centre: np.ndarray,
                cam_idx: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixels (M, 2) of points X (M, 3) in the cameras cam_idx (M,)."""
    # X_cam = R_c X + t_c ; u = f x/z + c  (the seed's pinhole: no skew, no distortion)
    Xc = np.einsum("mij,mj->mi", R[cam_idx], X) + t[cam_idx]
    z = np.where(np.abs(Xc[:, 2]) < 1e-9, 1e-9, Xc[:, 2])
    return focal[cam_idx, None] * Xc[:, :2] / z[:, None] + centre[cam_idx]


def _rotations(rvecs: np.ndarray) -> np.ndarray:
    return np.stack([rodrigues_to_matrix(r) for r in rvecs])


def _triangulate_points(P: np.ndarray, obs_cam: np.ndarray, obs_pt: np.ndarray, obs_xy: np.ndarray,
                        obs_w: np.ndarray, num_points: int) -> np.ndarray:
    """Weighted linear (DLT) triangulation of every point from its observations."""
    # rows sqrt(w) (x P_3 - P_1), sqrt(w) (y P_3 - P_2); accumulate A^T A per point
    Pm = P[obs_cam]
    sw = np.sqrt(obs_w)[:, None]
    r1 = sw * (obs_xy[:, 0:1] * Pm[:, 2] - Pm[:, 0])
    r2 = sw * (obs_xy[:, 1:2] * Pm[:, 2] - Pm[:, 1])
    M = np.einsum("mi,mj->mij", r1, r1) + np.einsum("mi,mj->mij", r2, r2)
    AtA = np.zeros((num_points, 4, 4))
    np.add.at(AtA, obs_pt, M)
    _, _, vt = np.linalg.svd(AtA)
    Xh = vt[:, -1]
    return Xh[:, :3] / np.where(np.abs(Xh[:, 3:4]) < 1e-12, 1e-12, Xh[:, 3:4])


FLAT = ("the labelled keypoints are (nearly) coplanar or collinear in 3D; label frames with the hand in "
        "different poses and places")
# a homography's median transfer error over the fundamental matrix's median Sampson
# distance, camera 0 to each other camera: 2-6 for keypoints on one plane, 18-170 for a
# hand's, at 0.5-2 px of label noise (tests/test_calibration.py's rigs); 10 lies between
FLAT_RATIO = 10.0


def _views_flat(L: np.ndarray, seen: np.ndarray) -> bool:
    """Whether every camera's labels follow from camera 0's by a homography about as
    well as by any relative pose: keypoints on (nearly) one plane, whose essential
    matrices leave the relative poses ambiguous.  Asked only once a start from them
    has failed, to say why."""
    import cv2

    ratios = []
    for c in range(1, L.shape[1]):
        both = seen[:, 0] & seen[:, c]
        if both.sum() < 8:
            continue
        p0 = np.ascontiguousarray(L[:, 0][both][:, :2], dtype=np.float64)
        pc = np.ascontiguousarray(L[:, c][both][:, :2], dtype=np.float64)
        H, _ = cv2.findHomography(p0, pc, cv2.RANSAC, 3.0)
        Fm, _ = cv2.findFundamentalMat(p0, pc, cv2.FM_RANSAC, 3.0, 0.9999)
        if H is None or Fm is None or Fm.shape != (3, 3):
            return False
        transfer = np.linalg.norm(cv2.perspectiveTransform(p0[None], H)[0] - pc, axis=1)
        h0, hc = np.c_[p0, np.ones(len(p0))], np.c_[pc, np.ones(len(pc))]
        l0, lc = h0 @ Fm.T, hc @ Fm
        sampson = np.abs(np.sum(hc * l0, axis=1)) / np.sqrt(
            l0[:, 0] ** 2 + l0[:, 1] ** 2 + lc[:, 0] ** 2 + lc[:, 1] ** 2 + 1e-300)
        ratios.append(np.median(transfer) / max(float(np.median(sampson)), 0.05))
    return bool(ratios) and max(ratios) < FLAT_RATIO


def _spread_px(xy: np.ndarray) -> float:
    """Smallest standard deviation of 2D points over all directions."""
    if len(xy) < 2:
        return 0.0
    s = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    return float(s[-1] / math.sqrt(len(xy)))


# --------------------------------------------------------------------------- solver

def calibrate_cameras(labels: dict[int, np.ndarray], camera_names: list[str], image_size: tuple[int, int],
                      fov_deg: float = 28.0, initial: list[Camera] | None = None, solve_fov: bool = False,
                      scale_segment: tuple[int, int] = (4, 5), scale_length: float = 5.0,
                      min_points: int = 15, min_spread_px: float = 2.0, max_rms_px: float = 4.0,
                      max_nfev: int = 200) -> CalibrationResult:
    """Solve eq. 3.1 for all cameras and the labelled frames' 3D keypoints.

    ``labels[frame]`` is (C, 22, 3) rows [x, y, w] in the order of ``camera_names``;
    w = 0 means "not labelled".  ``initial`` (cameras in the same order) replaces the
    essential-matrix start and gives the intrinsics; otherwise every camera is the
    seed's pinhole of ``fov_deg``.  Raises CalibrationError when the labels cannot
    determine the cameras."""
    import cv2

    C = len(camera_names)
    if C < 2:
        raise CalibrationError(f"camera calibration needs at least two cameras, got {C}")
    frames, L = _check_labels(labels, C)
    F = len(frames)
    a, b = scale_segment
    W, H = int(image_size[0]), int(image_size[1])
    if initial is not None:
        if len(initial) != C:
            raise ValueError(f"initial: expected {C} cameras, got {len(initial)}")
        focal0 = np.array([cam.focal for cam in initial])
        centre = np.array([cam.matrix[:2, 2] for cam in initial])
    else:
        f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
        focal0 = np.full(C, f)
        centre = np.tile([(W - 1) / 2, (H - 1) / 2], (C, 1))

    # ---- which points can be solved: labelled (w > 0) in at least two cameras
    w = L[:, :, :, 2]  # (F, C, 22)
    seen = w > 0
    solvable = seen.sum(axis=1) >= 2  # (F, 22)
    pt_index = -np.ones((F, 22), dtype=np.int64)
    pt_index[solvable] = np.arange(int(solvable.sum()))
    P = int(solvable.sum())
    fi, ci, ki = np.nonzero(seen & solvable[:, None, :])
    obs_cam, obs_pt = ci, pt_index[fi, ki]
    obs_xy, obs_w = L[fi, ci, ki, :2], w[fi, ci, ki]

    counts = np.bincount(obs_cam, minlength=C)
    for c in range(C):
        if counts[c] < min_points:
            raise CalibrationError(
                f"camera {camera_names[c]!r} has {counts[c]} labelled keypoints that another camera "
                f"also labels; at least {min_points} are needed to determine it")
        # repeated clicks add rows but no information: count distinct positions
        distinct = len(np.unique(np.round(obs_xy[obs_cam == c] * 2), axis=0))
        if distinct < min_points:
            raise CalibrationError(
                f"camera {camera_names[c]!r}: its labelled keypoints are degenerate (only {distinct} distinct "
                f"positions; at least {min_points} are needed)")
        spread = _spread_px(obs_xy[obs_cam == c])
        if spread < min_spread_px:
            raise CalibrationError(
                f"camera {camera_names[c]!r}: its labelled keypoints are degenerate (they spread only "
                f"{spread:.2f} px in their narrowest direction; need {min_spread_px} px)")
    scale_frames = [j for j in range(F) if solvable[j, a] and solvable[j, b]]
    if not scale_frames:
        raise CalibrationError(f"no frame labels both keypoints {a} and {b} in two cameras, "
                               "so the scale cannot be fixed")

    # ---- start: camera 0 is the world; the others from essential matrices
    rvecs = np.zeros((C, 3))
    tvecs = np.zeros((C, 3))
    if initial is not None:
        R0 = initial[0].R_cam_from_world
        t0 = initial[0].translation
        for c, cam in enumerate(initial):
            # re-express every camera relative to camera 0: R_c0 = R_c R_0^T, t_c0 = t_c - R_c0 t_0
            Rc0 = cam.R_cam_from_world @ R0.T
            rvecs[c] = matrix_to_rodrigues(Rc0)
            tvecs[c] = cam.translation - Rc0 @ t0
    else:
        for c in range(1, C):
            both = seen[:, 0] & seen[:, c]  # (F, 22)
            if both.sum() < max(min_points, 8):
                raise CalibrationError(
                    f"camera {camera_names[c]!r} shares only {int(both.sum())} labelled keypoints with "
                    f"camera {camera_names[0]!r}; at least {max(min_points, 8)} are needed for its start")
            x0 = (L[:, 0][both][:, :2] - centre[0]) / focal0[0]
            xc = (L[:, c][both][:, :2] - centre[c]) / focal0[c]
            E, inl = cv2.findEssentialMat(x0, xc, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                          threshold=3.0 / focal0[c])
            if E is None or E.shape != (3, 3):
                raise CalibrationError(f"camera {camera_names[c]!r}: the labels admit no unique relative "
                                       f"pose to camera {camera_names[0]!r} (degenerate essential matrix)")
            n_good, R, t, _ = cv2.recoverPose(E, x0, xc, np.eye(3), mask=inl.copy())
            if n_good < 0.5 * len(x0):
                raise CalibrationError(
                    f"camera {camera_names[c]!r}: only {n_good} of {len(x0)} shared keypoints are consistent "
                    f"with one relative pose to camera {camera_names[0]!r}")
            # t has unit length: give it the length that makes the known segment L long
            Pm = np.stack([np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R, t])])
            pair = np.zeros((F, 22), dtype=bool)
            pair[both] = True
            idx = -np.ones((F, 22), dtype=np.int64)
            idx[pair] = np.arange(int(pair.sum()))
            pf, pk = np.nonzero(pair)
            X = _triangulate_points(
                Pm, np.r_[np.zeros(len(pf), int), np.ones(len(pf), int)], np.r_[idx[pf, pk], idx[pf, pk]],
                np.r_[(L[pf, 0, pk, :2] - centre[0]) / focal0[0], (L[pf, c, pk, :2] - centre[c]) / focal0[c]],
                np.ones(2 * len(pf)), int(pair.sum()))
            segs = [np.linalg.norm(X[idx[j, a]] - X[idx[j, b]]) for j in range(F) if pair[j, a] and pair[j, b]]
            if not segs or np.median(segs) < 1e-9:
                raise CalibrationError(f"camera {camera_names[c]!r}: the scale segment {scale_segment} is "
                                       f"never labelled in it and camera {camera_names[0]!r}")
            rvecs[c] = matrix_to_rodrigues(R)
            tvecs[c] = t.ravel() * scale_length / float(np.median(segs))

    def projection_matrices(rv: np.ndarray, tv: np.ndarray, fc: np.ndarray) -> np.ndarray:
        Rs = _rotations(rv)
        K = np.zeros((C, 3, 3))
        K[:, 0, 0] = K[:, 1, 1] = fc
        K[:, :2, 2] = centre
        K[:, 2, 2] = 1
        return np.einsum("cij,cjk->cik", K, np.concatenate([Rs, tv[:, :, None]], axis=2))

    X0 = _triangulate_points(projection_matrices(rvecs, tvecs, focal0), obs_cam, obs_pt, obs_xy, obs_w, P)
    # a flat point set leaves the relative poses ambiguous (a homography fits too)
    sv = np.linalg.svd(X0 - X0.mean(axis=0), compute_uv=False)
    if sv[0] <= 0 or sv[2] / sv[0] < 1e-2:
        raise CalibrationError(FLAT)

    # ---- joint refinement
    n_cam = 6 * (C - 1)
    n_fov = C if solve_fov else 0
    sa, sb = pt_index[scale_frames, a], pt_index[scale_frames, b]
    sqrt_w = np.sqrt(obs_w)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rv = np.vstack([np.zeros(3), x[:n_cam].reshape(C - 1, 6)[:, :3]])
        tv = np.vstack([np.zeros(3), x[:n_cam].reshape(C - 1, 6)[:, 3:]])
        fc = focal0 * np.exp(x[n_cam:n_cam + n_fov]) if solve_fov else focal0
        return rv, tv, fc, x[n_cam + n_fov:].reshape(P, 3)

    def residuals(x: np.ndarray) -> np.ndarray:
        rv, tv, fc, X = unpack(x)
        # sqrt(w) (C(W_i, theta_c) - x_ci): the first term of eq. 3.1 per observation
        rep = (_projection(_rotations(rv), tv, fc, centre, obs_cam, X[obs_pt]) - obs_xy) * sqrt_w[:, None]
        # ||W_a - W_b|| - L: the scale term of eq. 3.1, one per frame that has the segment
        scale = np.linalg.norm(X[sa] - X[sb], axis=1) - scale_length
        return np.concatenate([rep.ravel(), scale])

    M = len(obs_cam)
    n_x = n_cam + n_fov + 3 * P
    S = lil_matrix((2 * M + len(sa), n_x), dtype=np.int8)
    rows = np.arange(M)
    for k in range(2):
        r = 2 * rows + k
        for j in range(6):
            m = obs_cam > 0
            S[r[m], 6 * (obs_cam[m] - 1) + j] = 1
        if solve_fov:
            S[r, n_cam + obs_cam] = 1
        for j in range(3):
            S[r, n_cam + n_fov + 3 * obs_pt + j] = 1
    for j in range(3):
        S[2 * M + np.arange(len(sa)), n_cam + n_fov + 3 * sa + j] = 1
        S[2 * M + np.arange(len(sa)), n_cam + n_fov + 3 * sb + j] = 1

    x_start = np.concatenate([np.hstack([rvecs[1:], tvecs[1:]]).ravel(), np.zeros(n_fov), X0.ravel()])
    sol = least_squares(residuals, x_start, jac_sparsity=S.tocsr(), method="trf", x_scale="jac",
                        max_nfev=max_nfev)
    rv, tv, fc, X = unpack(sol.x)
    # the scale is a gauge of the reprojection term: make the mean segment exactly L
    s = scale_length / float(np.mean(np.linalg.norm(X[sa] - X[sb], axis=1)))
    X, tv = X * s, tv * s

    rep = _projection(_rotations(rv), tv, fc, centre, obs_cam, X[obs_pt]) - obs_xy
    Rs = _rotations(rv)
    depth = (np.einsum("mij,mj->mi", Rs[obs_cam], X[obs_pt]) + tv[obs_cam])[:, 2]
    rms = {}
    for c in range(C):
        m = obs_cam == c
        rms[camera_names[c]] = float(np.sqrt(np.sum(obs_w[m, None] * rep[m] ** 2) / np.sum(obs_w[m])))
    cameras = []
    for c in range(C):
        K = np.array([[fc[c], 0, centre[c, 0]], [0, fc[c], centre[c, 1]], [0, 0, 1]])
        cameras.append(Camera(camera_names[c], (W, H), K, np.zeros(5), rv[c], tv[c]))
    points = {}
    for j, f in enumerate(frames):
        pts = np.full((22, 3), np.nan)
        pts[solvable[j]] = X[pt_index[j, solvable[j]]]
        points[f] = pts
    result = CalibrationResult(cameras, points, rms, {camera_names[c]: int(counts[c]) for c in range(C)},
                               np.linalg.norm(X[sa] - X[sb], axis=1), float(sol.cost), bool(sol.success),
                               str(sol.message), frames)
    def refused(message: str) -> CalibrationError:
        # keypoints on one plane pass the flatness test above when the essential
        # matrices' start is wrong (its triangulation is not flat): say so here
        return CalibrationError(FLAT if initial is None and _views_flat(L, seen) else message)

    if np.mean(depth <= 0) > 0.05:
        raise refused(f"{np.mean(depth <= 0):.0%} of the solved keypoints lie behind a camera that "
                      "labels them: the labels are inconsistent with any rig")
    bad = {n: r for n, r in rms.items() if not np.isfinite(r) or r > max_rms_px}
    if bad:
        raise refused("the labels are inconsistent with the camera model: RMS reprojection error "
                      + ", ".join(f"{n} {r:.2f} px" for n, r in bad.items()) + f" exceeds {max_rms_px} px")
    return result


def sequence_labels(seq, frames: list[int] | None) -> dict[int, np.ndarray]:
    """(C, 22, 3) labels per frame of an open Sequence (all labelled frames by default)."""
    kp = seq.keypoints2d()
    if kp is None:
        raise CalibrationError(f"{seq.root}: the sequence has no keypoints2d labels")
    have = sorted(kp.frames)
    if frames is None:
        frames = have
    missing = [f for f in frames if f not in kp.frames]
    if missing:
        raise CalibrationError(f"frames {missing} have no keypoint labels (labelled: {have})")
    return {f: kp.stack(f, seq.info.cameras) for f in frames}
