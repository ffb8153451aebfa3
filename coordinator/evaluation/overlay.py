"""Pictures of a track: the estimated hand drawn over the camera images.

``overlay`` draws one camera's view (the silhouette in grey, or a colour
image, with the pose's skeleton and capsule outlines on top); ``caption_bar``
and ``grid`` put views and a line of text together.  ``contact_sheet`` (a PNG,
one row a frame) and ``coordinator.evaluation.video`` (an overlay video, one
grid a frame) are built from them.
"""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from common.atomic import atomic_write_bytes
from common.camera import Camera
from common.hand import HandShape, forward_kinematics
from common.primitives import project_skeleton

# BGR per digit, then the palm
_COLOURS = [(60, 60, 230), (60, 200, 60), (230, 160, 40), (40, 200, 230), (200, 80, 200)]
_PALM = (200, 200, 200)
_TEXT = (255, 255, 255)
CAPTION_HEIGHT = 22


def background(image: np.ndarray, scale: int = 2) -> np.ndarray:
    """A BGR canvas of ``scale`` times the size of ``image``: a silhouette (H, W)
    (bool, or nonzero = hand) in dark grey on black, a colour image (H, W, 3) as it is."""
    a = np.asarray(image)
    if a.ndim == 2:
        img = np.where(a[..., None].astype(bool), np.uint8(90), np.uint8(20)).repeat(3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        img = np.ascontiguousarray(a)
    else:
        raise ValueError(f"expected a silhouette (H, W) or a BGR uint8 image (H, W, 3), got {a.dtype} {a.shape}")
    H, W = img.shape[:2]
    return cv2.resize(img, (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)


def draw_pose(img: np.ndarray, pose: np.ndarray, shape: HandShape, camera: Camera, scale: int = 2) -> np.ndarray:
    """Draw the pose's skeleton and capsule outlines into ``img`` (BGR, ``scale``
    times the camera's image size), in place; returns ``img``."""
    prims = project_skeleton(forward_kinematics(pose, shape), [camera])
    caps, polys = prims.caps[0, 0] * scale, prims.polys[0, 0] * scale
    s = 4  # cv2 shift bits: sub-pixel drawing

    def pt(p):
        return tuple(int(round(v * (1 << s))) for v in p)
    for poly in polys:
        cv2.polylines(img, [np.round(poly * (1 << s)).astype(np.int32)], True, _PALM, 1, cv2.LINE_AA, s)
    for i, cap in enumerate(caps):
        colour = _COLOURS[i // 3]
        cv2.line(img, pt(cap[:2]), pt(cap[2:4]), colour, max(1, int(round(cap[4] * 2 / scale))), cv2.LINE_AA, s)
        cv2.circle(img, pt(cap[2:4]), max(2, scale), colour, -1, cv2.LINE_AA, s)
    return img


def overlay(silhouette: np.ndarray, pose: np.ndarray, shape: HandShape, camera: Camera,
            scale: int = 2) -> np.ndarray:
    """BGR image: the silhouette in dark grey (or a colour image), the pose's skeleton and capsule outlines on top."""
    return draw_pose(background(silhouette, scale), pose, shape, camera, scale)


def put_text(img: np.ndarray, text: str, org: tuple[int, int] = (4, 14)) -> np.ndarray:
    """White text at ``org`` (its baseline's left end), in place."""
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, _TEXT, 1, cv2.LINE_AA)
    return img


def caption_bar(width: int, text: str) -> np.ndarray:
    """A black strip ``CAPTION_HEIGHT`` pixels high and ``width`` wide with ``text`` on it."""
    return put_text(np.zeros((CAPTION_HEIGHT, width, 3), np.uint8), text, (4, 15))


def grid(tiles: list[np.ndarray], columns: int | None = None) -> np.ndarray:
    """Equal-sized BGR tiles in rows of ``columns`` (default: ceil(sqrt(n))), row by
    row; the cells left over in the last row are black."""
    if not tiles:
        raise ValueError("grid: no tiles")
    n = len(tiles)
    cols = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    h, w = tiles[0].shape[:2]
    out = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        if tile.shape[:2] != (h, w):
            raise ValueError(f"grid: tile {i} is {tile.shape[1]}x{tile.shape[0]}, the first {w}x{h}")
        r, c = divmod(i, cols)
        out[r * h:(r + 1) * h, c * w:(c + 1) * w] = tile
    return out


def contact_sheet(path: str | Path, rows: list[tuple[int, np.ndarray, np.ndarray]], shape: HandShape,
                  cameras: list[Camera], scale: int = 2, caption: str = "") -> Path:
    """One row per (frame, silhouettes (C,H,W), pose), one column per camera, written as PNG."""
    tiles = []
    for frame, sils, pose in rows:
        row = [overlay(sils[c], pose, shape, cam, scale) for c, cam in enumerate(cameras)]
        tiles.append(put_text(np.hstack(row), f"frame {frame}"))
    sheet = np.vstack(tiles)
    if caption:
        sheet = np.vstack([caption_bar(sheet.shape[1], caption), sheet])
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), buf.tobytes())
    return Path(path)
