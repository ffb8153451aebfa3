"""The 27-value hand pose of the seed (Section 2.1.1, Table 3.1): names and bounds.

Layout (Table 3.1 order): four values per digit (thumb, index, middle, ring,
little), then the palm fold, three global Euler angles (degrees) and the global
position (world units).

Table 3.1 gives the bounds but does not name the joints.  The per-digit order
used here follows the ranges printed there: for the fingers
``[MCP flexion, PIP flexion, DIP flexion, MCP abduction]`` (-40..130, -20..140,
-45..105 and -40..60 degrees: the three flexions and a symmetric-ish spread);
the thumb is treated as a finger (Section 2.1.1): its CMC plays the MCP, its
MCP the PIP, its IP the DIP.
"""
from __future__ import annotations

import numpy as np

DIGITS = ("thumb", "index", "middle", "ring", "little")
_THUMB_JOINTS = ("cmc_flex", "mcp_flex", "ip_flex", "cmc_abd")
_FINGER_JOINTS = ("mcp_flex", "pip_flex", "dip_flex", "mcp_abd")

DOF_NAMES: tuple[str, ...] = tuple(
    [f"thumb_{j}" for j in _THUMB_JOINTS]
    + [f"{d}_{j}" for d in DIGITS[1:] for j in _FINGER_JOINTS]
    + ["palm_fold", "rot_x", "rot_y", "rot_z", "pos_x", "pos_y", "pos_z"]
)
NUM_DOF = 27
assert len(DOF_NAMES) == NUM_DOF

# index ranges into the pose vector
FINGER_SLICE = slice(0, 20)
PALM_FOLD = 20
ROT_SLICE = slice(21, 24)
POS_SLICE = slice(24, 27)
# every entry but the position is an angle in degrees
ANGLE_MASK = np.zeros(NUM_DOF, dtype=bool)
ANGLE_MASK[:24] = True
WRAP_MASK = np.zeros(NUM_DOF, dtype=bool)
WRAP_MASK[ROT_SLICE] = True

# Table 3.1: (upper, lower) per entry for 0..23; the position rows belong to the
# seed's rig and are not used (the working volume of the rig bounds position).
_TABLE_3_1_UPPER = [70, 85, 115, 60] + [130, 140, 105, 60] * 4 + [20, 180, 180, 180]
_TABLE_3_1_LOWER = [0, 0, -20, 0] + [-40, -20, -45, -40] * 4 + [-45, -180, -180, -180]

SOFT_LOWER = np.array(_TABLE_3_1_LOWER + [-np.inf] * 3, dtype=np.float64)
SOFT_UPPER = np.array(_TABLE_3_1_UPPER + [np.inf] * 3, dtype=np.float64)

HARD_MARGIN_DEG = 20.0
HARD_LOWER = SOFT_LOWER.copy()
HARD_UPPER = SOFT_UPPER.copy()
HARD_LOWER[:21] -= HARD_MARGIN_DEG
HARD_UPPER[:21] += HARD_MARGIN_DEG

# 22 keypoints (Section 3.2) in the order the files keep (README.md, "File formats")
_KP_FINGER = ("mcp", "pip", "dip", "tip")
_KP_THUMB = ("cmc", "mcp", "ip", "tip")
KEYPOINT_NAMES: tuple[str, ...] = tuple(
    [f"thumb_{k}" for k in _KP_THUMB]
    + [f"{d}_{k}" for d in DIGITS[1:] for k in _KP_FINGER]
    + ["wrist_radial", "wrist_ulnar"]
)
NUM_KEYPOINTS = 22
assert len(KEYPOINT_NAMES) == NUM_KEYPOINTS


def wrap_degrees(a: np.ndarray) -> np.ndarray:
    """Map angles to [-180, 180)."""
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def outside_wrap_range(a: np.ndarray) -> np.ndarray:
    """Where an angle lies outside [-180, 180), the range ``wrap_degrees`` maps to."""
    return (a < -180.0) | (a >= 180.0)


def wrap_in_place(a: np.ndarray) -> np.ndarray:
    """``wrap_degrees`` of a float array, in place and only where an entry is
    outside [-180, 180): the others stay as they are, bit for bit (the round
    trip through +180, mod 360, -180 rounds them, e.g. 1e-17 to 0), and an
    array that needs no wrap costs two comparisons, not a remainder an entry."""
    outside = outside_wrap_range(a)
    if outside.any():
        a[outside] = wrap_degrees(a[outside])
    return a


def soft_violation(poses: np.ndarray) -> np.ndarray:
    """k_j(p_j) of eq. 3.4 for every entry (0 inside the soft bounds)."""
    p = np.asarray(poses, dtype=np.float64)
    below = np.minimum(p - SOFT_LOWER, 0.0)
    above = np.maximum(p - SOFT_UPPER, 0.0)
    k = np.where(np.isfinite(below), below, 0.0) + np.where(np.isfinite(above), above, 0.0)
    return k


def soft_penalty_residuals(poses: np.ndarray) -> np.ndarray:
    """Residuals whose squares sum to K_pose of eq. 3.3: 0.01 * k_j(p_j)."""
    return 0.01 * soft_violation(poses)


def check_poses(poses: np.ndarray, what: str = "poses") -> np.ndarray:
    """Return ``poses`` as a float array of shape (..., 27), or raise ValueError."""
    p = np.asarray(poses)
    if p.shape[-1:] != (NUM_DOF,):
        raise ValueError(f"{what}: expected shape (..., {NUM_DOF}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what}: contains non-finite values")
    return p
