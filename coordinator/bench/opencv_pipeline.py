"""The naive render-and-compare pipeline the seed avoids (issue 4's yardstick).

Each (candidate, camera) is rasterised into a full image with OpenCV (thick
lines with round caps for the capsules, filled + thick outlined polygons for
the rounded palm), then ``cv2.distanceTransform`` of the rendering gives the
rendered-side distances.  It approximates ``common.render`` up to
rasterisation (about a pixel at the boundary), and costs a full-image pass per
candidate whatever the hand's size, which is what the Warp kernel avoids.
"""
from __future__ import annotations

import cv2
import numpy as np

from common.render import ChamferSettings, check_primitives, check_shape

SHIFT = 4  # fixed-point fraction bits for cv2 drawing: 1/16 px vertex precision
_SCALE = float(1 << SHIFT)
_LIMIT = 1.0e5  # keeps off-image coordinates inside cv2's int32 fixed point


def _fixed(points: np.ndarray) -> np.ndarray:
    return np.round(np.clip(points, -_LIMIT, _LIMIT) * _SCALE).astype(np.int32)


def rasterize(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Binary rendering (H, W) uint8 of one candidate in one camera."""
    width, height = size
    img = np.zeros((height, width), dtype=np.uint8)
    ends = _fixed(caps[:, :4])
    for (ax, ay, bx, by), r in zip(ends.tolist(), caps[:, 4].tolist()):
        cv2.line(img, (ax, ay), (bx, by), 1, max(1, int(round(2.0 * r))), cv2.LINE_8, SHIFT)
    for vertices, r in zip(polys, poly_r.tolist()):
        pts = _fixed(vertices).reshape(-1, 1, 2)
        cv2.fillPoly(img, [pts], 1, cv2.LINE_8, SHIFT)
        cv2.polylines(img, [pts], True, 1, max(1, int(round(2.0 * r))), cv2.LINE_8, SHIFT)
    return img


def camera_distance(sil: np.ndarray, penalty: float) -> np.ndarray:
    """cv2 distance (H, W) float32 to the nearest silhouette pixel (penalty if none)."""
    if not sil.any():
        return np.full(sil.shape, penalty, dtype=np.float32)
    return cv2.distanceTransform((~sil).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def opencv_distances(
    caps: np.ndarray,
    polys: np.ndarray,
    poly_r: np.ndarray,
    sils: np.ndarray,
    settings: ChamferSettings | None = None,
) -> np.ndarray:
    """Chamfer distances (C, P) float64 of the naive pipeline (metric ``chamfer`` only)."""
    settings = ChamferSettings() if settings is None else settings
    if settings.metric != "chamfer":
        raise ValueError(f"opencv_distances: only the chamfer metric, got {settings.metric!r}")
    num_candidates, num_cameras = check_primitives(caps, polys, poly_r)
    check_shape("sils", sils, (num_cameras, None, None))
    height, width = np.shape(sils)[1:]
    penalty = settings.penalty_for((width, height))
    out = np.empty((num_cameras, num_candidates), dtype=np.float64)
    for c in range(num_cameras):
        sil = np.asarray(sils[c], dtype=bool)
        dist_camera = camera_distance(sil, penalty)
        sil_u8 = sil.astype(np.uint8)
        n_sil = int(sil_u8.sum())
        for p in range(num_candidates):
            img = rasterize(caps[p, c], polys[p, c], poly_r[p, c], (width, height))
            n_rendered = int(cv2.countNonZero(img))
            # d_half(rendered, camera) and d_half(camera, rendered), each a full-image pass
            term_rendered = cv2.mean(dist_camera, img)[0] if n_rendered else penalty
            term_camera = 0.0
            if n_sil:
                if n_rendered:
                    dist_rendered = cv2.distanceTransform(1 - img, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
                    term_camera = cv2.mean(dist_rendered, sil_u8)[0]
                else:
                    term_camera = penalty
            out[c, p] = settings.w1 * term_rendered + settings.w2 * term_camera
    return out
