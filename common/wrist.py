"""The silhouette beyond the wrist: what every camera sees of the forearm.

The hand model (seed 2.1.2) ends at the wrist, but a camera's silhouette goes
on into the forearm as far as the sleeve or the image border.  Those pixels
enter the camera half of the chamfer (eq. 2.1's d_half(camera, rendered):
the mean over silhouette pixels of max(R, 0)) with no part of the model that
could explain them, so every frame's likelihood (eq. 2.11) pulls the hand
towards the forearm: on the foreign renderer's takes, whose hands have a
forearm stub, the tracked keypoints sat 1.3-1.5 cm proximal of the truth on
average (README, "Results").

``cut_beyond_wrist`` removes from each silhouette the projection of a
cylinder about the hand's axis (the wrist midpoint to the mean of the finger
MCPs), placed with the previous frame's estimate: from ``margin`` world units
proximal of the wrist to ``FOREARM_LENGTH`` beyond, of ``FOREARM_RADIUS``
half wrist widths.  A cylinder is convex, so its image is the convex hull of
the images of its two end circles.  Where the estimate's own rendering
covers a pixel of that image (within ``KEEP_PX``), the hand lies in front of
or beside the forearm there and the pixel stays: a camera looking along the
arm from the fingers sees the whole hand inside the cylinder's image.  The
camera half is then taken over the silhouette pixels left; the rendered half
is unchanged.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import Camera
from .hand import HandShape, keypoints3d
from .primitives import pose_primitives
from .render import primitive_sdfs

# keypoint indices (common.pose.KEYPOINT_NAMES): finger MCPs, the two wrist points
FINGER_BASES = (4, 8, 12, 16)
WRIST = (20, 21)
# the forearm's radius in half wrist widths (a forearm is rounder and wider
# than the wrist's radial-ulnar span), and its length in world units
FOREARM_RADIUS = 1.6
FOREARM_LENGTH = 40.0
# points on each end circle of the cylinder
RING = 32
# pixels within this distance of the estimate's rendering are the hand's
KEEP_PX = 2.0


def forearm_cylinder(pose: np.ndarray, shape: HandShape, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The forearm of ``pose`` in world units: (near, far, circle), the axis's
    end points and the (RING, 3) offsets of an end circle from them."""
    kp = keypoints3d(np.asarray(pose, dtype=np.float64), shape)
    wrists = kp[list(WRIST)]
    wrist = wrists.mean(axis=0)
    axis = kp[list(FINGER_BASES)].mean(axis=0) - wrist
    axis /= np.linalg.norm(axis)
    radius = FOREARM_RADIUS * 0.5 * float(np.linalg.norm(wrists[0] - wrists[1]))
    # two unit vectors across the axis
    across = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    other = np.cross(axis, across)
    angles = np.linspace(0.0, 2.0 * np.pi, RING, endpoint=False)
    circle = radius * (np.cos(angles)[:, None] * across + np.sin(angles)[:, None] * other)
    return wrist - margin * axis, wrist - (margin + FOREARM_LENGTH) * axis, circle


def forearm_outline(cylinder: tuple[np.ndarray, np.ndarray, np.ndarray], camera: Camera) -> np.ndarray | None:
    """The image (K, 2) pixels of a ``forearm_cylinder``, a convex polygon;
    None where no part of it lies in front of the camera."""
    near, far, circle = cylinder
    # a forearm reaching towards the camera: keep the part in front of it
    depth_near, depth_far = camera.to_camera(np.stack([near, far]))[:, 2]
    front = 1.0  # world units in front of the camera centre
    if depth_near <= front and depth_far <= front:
        return None
    if depth_far <= front or depth_near <= front:
        t = (depth_near - front) / (depth_near - depth_far)
        point = near + t * (far - near)
        near, far = (near, point) if depth_near > front else (point, far)
    points = np.concatenate([near + circle, far + circle])
    points = points[camera.to_camera(points)[:, 2] > 0]
    if len(points) < 3:
        return None
    hull = cv2.convexHull(camera.project(points).astype(np.float32))
    return hull.reshape(-1, 2).astype(np.float64)


def cut_beyond_wrist(silhouettes: np.ndarray, pose: np.ndarray, shape: HandShape, cameras: list[Camera],
                     margin: float) -> np.ndarray:
    """A copy of ``silhouettes`` (C, H, W) bool without the image of the
    forearm beyond ``margin`` world units proximal of the wrist of ``pose``
    (see the module's docstring)."""
    sils = np.asarray(silhouettes, dtype=bool)
    if sils.ndim != 3 or sils.shape[0] != len(cameras):
        raise ValueError(f"silhouettes: expected shape ({len(cameras)}, H, W), got {sils.shape}")
    if not np.isfinite(margin) or margin < 0:
        raise ValueError(f"margin: expected a non-negative number of world units, got {margin!r}")
    out = sils.copy()
    cylinder = forearm_cylinder(pose, shape, margin)
    prims = None
    for c, cam in enumerate(cameras):
        outline = forearm_outline(cylinder, cam)
        if outline is None:
            continue
        arm = np.zeros(sils.shape[1:], dtype=np.uint8)
        # 4 fractional bits: the polygon's corners to 1/16 px; a pixel is inside
        # when its centre is (integer coordinates are pixel centres)
        cv2.fillConvexPoly(arm, np.round(np.clip(outline, -1e4, 1e4) * 16).astype(np.int32), 1,
                           lineType=cv2.LINE_8, shift=4)
        v, u = np.nonzero((arm != 0) & sils[c])
        if len(v) == 0:
            continue
        if prims is None:
            prims = pose_primitives(np.asarray(pose, dtype=np.float64)[None], shape, cameras)
        # R of the estimate at those pixels (eq. 2.3): the hand's own pixels stay
        r = primitive_sdfs(prims.caps[0, c], prims.polys[0, c], prims.poly_r[0, c], u, v).min(axis=0)
        drop = r > KEEP_PX
        out[c, v[drop], u[drop]] = False
    return out




# --- the forearm as part of every candidate's camera half ----------------------
#
# ``cut_beyond_wrist`` places one cylinder at the last estimate; when that
# estimate has slid along the arm (at a fist, the model's palm stretched into
# the forearm), the cut keeps the forearm under the estimate's rendering and
# every candidate is scored on those pixels, the truth's too (README,
# "Results").  ``ChamferSettings.forearm`` instead gives each candidate its own
# forearm: in every camera, a band from ``margin`` world units proximal of
# the candidate's wrist along its hand axis to beyond the image, of the
# cylinder's radius projected at its near end, ending flat across the arm
# where it starts (``common.render.forearm_covers``: a capsule's record, less
# its round cap there, which would reach a forearm's radius, 3-5 cm, back
# into the palm).  A silhouette pixel inside it is explained (it adds 0 to the
# camera half of eq. 2.1, as a pixel of the hand does); nothing of it is
# rendered, so the rendered half does not ask for a forearm the camera does
# not see (a sleeve, the image border).


def forearm_capsules(poses: np.ndarray, shape: HandShape, cameras: list[Camera], margin: float) -> np.ndarray:
    """Each candidate's forearm in each camera, (P, C, 5) float64 pixels
    (ax, ay, bx, by, r): from the projection of the point ``margin`` world
    units proximal of the wrist along the hand axis, 4 image diagonals along
    the axis's image; r < 0 where that point is not in front of the camera
    (then it explains nothing)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 27)
    kp = keypoints3d(poses, shape)  # (P, 22, 3)
    wrists = kp[:, list(WRIST)]
    wrist = wrists.mean(axis=1)
    axis = kp[:, list(FINGER_BASES)].mean(axis=1) - wrist
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    radius = FOREARM_RADIUS * 0.5 * np.linalg.norm(wrists[:, 0] - wrists[:, 1], axis=1)
    near = wrist - margin * axis
    out = np.empty((len(poses), len(cameras), 5))
    for c, cam in enumerate(cameras):
        w, h = cam.size
        reach = 4.0 * float(np.hypot(w, h))
        near_c = cam.to_camera(near)
        depth = near_c[:, 2]
        ok = depth > 1.0
        a = cam.project_camera(near_c)
        # the image of the axis: one world unit further along the arm, kept in front
        step = cam.to_camera(near - axis)
        step[:, 2] = np.maximum(step[:, 2], 0.5)
        d = cam.project_camera(step) - a
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        d = np.where(norm > 1e-9, d / np.maximum(norm, 1e-9), 0.0)
        out[:, c, 0:2] = a
        out[:, c, 2:4] = a + reach * d
        out[:, c, 4] = np.where(ok, cam.focal * radius / np.where(ok, depth, 1.0), -1.0)
    return out


__all__ = ["cut_beyond_wrist", "forearm_cylinder", "forearm_outline", "forearm_capsules", "FOREARM_RADIUS",
           "FOREARM_LENGTH", "KEEP_PX"]
