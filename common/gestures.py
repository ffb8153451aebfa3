"""Reference joint angles of the seed's rock-paper-scissors protocol (3.1).

Values are degrees in the per-digit order of common.pose:
thumb [cmc_flex, mcp_flex, ip_flex, cmc_abd], fingers [mcp_flex, pip_flex,
dip_flex, mcp_abd] (positive abduction turns a finger towards the little
finger), then the palm fold.  All lie inside the soft bounds of Table 3.1.
"""
from __future__ import annotations

import numpy as np

GESTURES = ("rock", "paper", "scissors")
LABELS = GESTURES + ("transition",)

_OPEN = [4.0, 6.0, 4.0]
_CURLED = [80.0, 95.0, 55.0]

_LOCAL = {
    # digits: thumb, index, middle, ring, little; then palm fold
    "paper": [[8.0, 8.0, 5.0, 35.0], _OPEN + [-10.0], _OPEN + [-2.0], _OPEN + [6.0], _OPEN + [14.0], [0.0]],
    "rock": [[55.0, 45.0, 35.0, 8.0], _CURLED + [0.0], _CURLED + [0.0], _CURLED + [2.0], _CURLED + [4.0], [10.0]],
    "scissors": [[50.0, 40.0, 30.0, 10.0], _OPEN + [-14.0], _OPEN + [8.0], _CURLED + [2.0], _CURLED + [4.0], [6.0]],
}


def gesture_local(name: str) -> np.ndarray:
    """The 21 local values (0..20) of a gesture."""
    if name not in _LOCAL:
        raise ValueError(f"unknown gesture {name!r}; expected one of {GESTURES}")
    return np.concatenate([np.asarray(v, dtype=np.float64) for v in _LOCAL[name]])


def gesture_pose(name: str, rotation=(0.0, 0.0, 0.0), position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Full 27-value pose of a gesture at a global rotation and position."""
    return np.concatenate([gesture_local(name), np.asarray(rotation, float), np.asarray(position, float)])
