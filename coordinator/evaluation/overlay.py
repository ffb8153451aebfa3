"""Pictures of a track: the estimated hand drawn over the camera silhouettes."""
from __future__ import annotations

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


def overlay(silhouette: np.ndarray, pose: np.ndarray, shape: HandShape, camera: Camera,
            scale: int = 2) -> np.ndarray:
    """BGR image: the silhouette in dark grey, the pose's skeleton and capsule outlines on top."""
    H, W = silhouette.shape
    img = np.where(silhouette[..., None], np.uint8(90), np.uint8(20)).repeat(3, axis=2)
    img = cv2.resize(img, (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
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


def contact_sheet(path: str | Path, rows: list[tuple[int, np.ndarray, np.ndarray]], shape: HandShape,
                  cameras: list[Camera], scale: int = 2, caption: str = "") -> Path:
    """One row per (frame, silhouettes (C,H,W), pose), one column per camera, written as PNG."""
    tiles = []
    for frame, sils, pose in rows:
        row = [overlay(sils[c], pose, shape, cam, scale) for c, cam in enumerate(cameras)]
        strip = np.hstack(row)
        cv2.putText(strip, f"frame {frame}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(strip)
    sheet = np.vstack(tiles)
    if caption:
        bar = np.zeros((22, sheet.shape[1], 3), np.uint8)
        cv2.putText(bar, caption, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        sheet = np.vstack([bar, sheet])
    ok, buf = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), buf.tobytes())
    return Path(path)
