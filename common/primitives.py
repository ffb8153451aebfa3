"""From 3D skeletons to the 2D primitives the renderers draw (seed 2.4.1).

Segments and polygon vertices are projected with the full camera model
(perspective, distortion); each primitive is then drawn orthographically as a
2D capsule or rounded polygon.  The radius of a primitive is its world radius
scaled by focal / depth at the primitive's centre, so that a finger nearer to
one camera looks thicker there (the seed kept one width; on a rig with cameras
at different distances that would bias the chamfer towards the far cameras).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera
from .hand import HandShape, Skeleton, forward_kinematics

MIN_DEPTH = 1e-3


@dataclass
class Primitives:
    caps: np.ndarray  # (P, C, 15, 5) float32: ax, ay, bx, by, r in pixels
    polys: np.ndarray  # (P, C, 2, 4, 2) float32
    poly_r: np.ndarray  # (P, C, 2) float32

    @property
    def shape(self) -> tuple[int, int]:
        return self.caps.shape[0], self.caps.shape[1]


def project_skeleton(skel: Skeleton, cameras: list[Camera]) -> Primitives:
    n = skel.segments.shape[0]
    C = len(cameras)
    caps = np.empty((n, C, 15, 5), dtype=np.float32)
    polys = np.empty((n, C, 2, 4, 2), dtype=np.float32)
    poly_r = np.empty((n, C, 2), dtype=np.float32)
    for c, cam in enumerate(cameras):
        seg_cam = cam.to_camera(skel.segments)  # (n,15,2,3)
        seg_cam[..., 2] = np.maximum(seg_cam[..., 2], MIN_DEPTH)
        uv = cam.project_camera(seg_cam)  # (n,15,2,2)
        depth = seg_cam[..., 2].mean(axis=-1)  # (n,15)
        caps[:, c, :, 0:2] = uv[:, :, 0]
        caps[:, c, :, 2:4] = uv[:, :, 1]
        caps[:, c, :, 4] = skel.radii[None, :] * cam.focal / depth
        poly_cam = cam.to_camera(skel.polygons)  # (n,2,4,3)
        poly_cam[..., 2] = np.maximum(poly_cam[..., 2], MIN_DEPTH)
        polys[:, c] = cam.project_camera(poly_cam)
        poly_r[:, c] = skel.palm_radii * cam.focal / poly_cam[..., 2].mean(axis=-1)
    return Primitives(caps, polys, poly_r)


def pose_primitives(poses: np.ndarray, shape: HandShape, cameras: list[Camera]) -> Primitives:
    """Forward kinematics then projection, for poses (P, 27)."""
    return project_skeleton(forward_kinematics(poses, shape), cameras)
