"""The synthetic camera rig: cameras on an arc in front of the palm, looking at the hand.

World frame of the synthetic rig: the hand at rest sits at the origin with its
fingers along +y (shown upwards in every image) and its palm facing +z, where
the cameras are, as in the seed's rig (Figure 3.1).
"""
from __future__ import annotations

import math

import numpy as np

from .camera import Camera

# azimuth (around +y, from +z) and elevation of the seed-like five-camera arc
_ARC = [(-70.0, 15.0), (-35.0, -10.0), (0.0, 20.0), (35.0, -5.0), (70.0, 10.0)]


def default_rig(num_cameras: int = 5, image_size: tuple[int, int] = (128, 128),
                distance: float = 60.0, fov_deg: float = 28.0) -> list[Camera]:
    """``num_cameras`` cameras spread around the hand (the seed's 28 degree field of view)."""
    if num_cameras < 1:
        raise ValueError(f"num_cameras must be at least 1, got {num_cameras}")
    if num_cameras <= len(_ARC):
        picks = [_ARC[i] for i in np.linspace(0, len(_ARC) - 1, num_cameras).round().astype(int)] \
            if num_cameras > 1 else [_ARC[2]]
    else:
        az = np.linspace(-80, 80, num_cameras)
        picks = [(float(a), 15.0 * math.sin(i * 1.7)) for i, a in enumerate(az)]
    cams = []
    for i, (az, el) in enumerate(picks):
        a, e = math.radians(az), math.radians(el)
        eye = distance * np.array([math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])
        target = np.array([0.0, 9.0, 0.0])  # the middle of the hand, not the wrist
        cams.append(Camera.look_at(f"cam_{i}", image_size, fov_deg, eye + target, target, up=(0, 1, 0)))
    return cams
