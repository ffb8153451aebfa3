"""Tracks in the formats other tools read: CSV, MediaPipe-21 JSON and BVH.

**CSV** (``write_csv``): a header, then one row a frame: ``frame``, the 27
pose values named as in ``common.pose.DOF_NAMES`` (degrees; ``pos_*`` in world
units), ``<keypoint>_x``, ``_y``, ``_z`` for the 22 keypoints of
``common.pose.KEYPOINT_NAMES`` (world units), ``ess`` and ``chamfer``.  A value
that is not available (NaN) is an empty field.

**MediaPipe-21 JSON** (``write_mediapipe``): the 21 hand landmarks of
MediaPipe's hand landmarker, in its order and with its names
(``MEDIAPIPE_NAMES``), in the world frame of the calibration and its units
(phalanx's world units, about 1 cm; MediaPipe's own world landmarks are in
metres about the hand's centre).  phalanx's 22 keypoints map to them as
``MEDIAPIPE_FROM_PHALANX`` says: ``WRIST`` is the midpoint of ``wrist_radial``
and ``wrist_ulnar`` (MediaPipe has one wrist point, phalanx two); every other
landmark is the phalanx keypoint of the same joint::

    WRIST              (wrist_radial + wrist_ulnar) / 2
    THUMB_CMC .. _TIP  thumb_cmc, thumb_mcp, thumb_ip, thumb_tip
    INDEX_FINGER_*     index_mcp, index_pip, index_dip, index_tip
    MIDDLE_FINGER_*    middle_mcp, middle_pip, middle_dip, middle_tip
    RING_FINGER_*      ring_mcp, ring_pip, ring_dip, ring_tip
    PINKY_*            little_mcp, little_pip, little_dip, little_tip

The file::

    {"format": "mediapipe-hand-world-landmarks", "version": 1, "handedness": "Right",
     "units": ..., "landmark_names": [21 names], "mapping": {name: phalanx keypoint(s)},
     "frames": [{"frame": 120, "ess": 97.1, "chamfer": 3.2,
                 "world_landmarks": [{"x": ..., "y": ..., "z": ...}, ... 21]}, ...]}

``ess`` and ``chamfer`` are null where not available.

**BVH** (``write_bvh``): the hand's joint hierarchy with the segment lengths
and joint positions of the hand shape, one line of motion channels a frame.
The root ``hand`` is the origin of the hand frame (``common.hand``: the
midpoint of the wrist points) with the position and the three global angles
(``Zrotation Yrotation Xrotation``: R = Rz Ry Rx, the pose's own convention).
Each digit is a chain of three joints (``thumb_cmc``, ``thumb_mcp``,
``thumb_ip``; ``index_mcp``, ``index_pip``, ``index_dip``; ...) whose bones run
along their local +y (the tips are the chains' End Sites).  The middle, ring
and little fingers hang from a joint ``palm_fold`` at the thumb's base, which
turns them about the hand's fold axis by ``palm_fold``.  A base joint's
rotation is its digit's rest rotation, abduction and first flexion; the next
two joints carry the other flexions; every joint's three angles are its local
rotation as Z, Y, X Euler angles in degrees.  The BVH has one frame time: a
tracks file with gaps between its frames plays them one after another at the
smallest step.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import atomic_write_bytes
from common.errors import FormatError
from common.hand import HandShape, _rodrigues, axis_angle_matrices, forward_kinematics
from common.pose import DIGITS, DOF_NAMES, KEYPOINT_NAMES, NUM_KEYPOINTS
from common.tracks import Tracks, load_tracks

FORMATS = ("csv", "mediapipe", "bvh")

# MediaPipe's hand landmarker, landmarks 0..20
MEDIAPIPE_NAMES: tuple[str, ...] = (
    "WRIST", "THUMB_CMC", "THUMB_MCP", "THUMB_IP", "THUMB_TIP",
    "INDEX_FINGER_MCP", "INDEX_FINGER_PIP", "INDEX_FINGER_DIP", "INDEX_FINGER_TIP",
    "MIDDLE_FINGER_MCP", "MIDDLE_FINGER_PIP", "MIDDLE_FINGER_DIP", "MIDDLE_FINGER_TIP",
    "RING_FINGER_MCP", "RING_FINGER_PIP", "RING_FINGER_DIP", "RING_FINGER_TIP",
    "PINKY_MCP", "PINKY_PIP", "PINKY_DIP", "PINKY_TIP",
)
# the phalanx keypoints (names of common.pose.KEYPOINT_NAMES) each landmark is
# the mean of: one keypoint for all but the wrist
MEDIAPIPE_FROM_PHALANX: tuple[tuple[str, ...], ...] = (
    ("wrist_radial", "wrist_ulnar"),
    *((name,) for name in KEYPOINT_NAMES[:20]),
)
assert len(MEDIAPIPE_NAMES) == len(MEDIAPIPE_FROM_PHALANX) == 21

# keypoints further than this (world units) from the forward kinematics of the
# stored poses through the hand at hand were not made with that hand
HAND_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- CSV

def csv_columns() -> list[str]:
    """The CSV header: frame, the 27 pose values, 22 x 3 keypoint coordinates, ess, chamfer."""
    return (["frame", *DOF_NAMES]
            + [f"{k}_{axis}" for k in KEYPOINT_NAMES for axis in "xyz"]
            + ["ess", "chamfer"])


def _number(v: float) -> str:
    return "" if math.isnan(v) else repr(float(v))


def csv_text(tracks: Tracks) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_columns())
    kp = tracks.keypoints3d.reshape(len(tracks.frames), 3 * NUM_KEYPOINTS)
    for i, frame in enumerate(tracks.frames):
        w.writerow([int(frame), *map(_number, tracks.poses[i]), *map(_number, kp[i]),
                    _number(tracks.ess[i]), _number(tracks.chamfer[i])])
    return buf.getvalue()


def write_csv(path: str | os.PathLike[str], tracks: Tracks) -> Path:
    atomic_write_bytes(Path(path), csv_text(tracks).encode())
    return Path(path)


# --------------------------------------------------------------------------- MediaPipe

def mediapipe_landmarks(keypoints3d: np.ndarray) -> np.ndarray:
    """The 21 MediaPipe landmarks (..., 21, 3) of phalanx's 22 keypoints (..., 22, 3)."""
    kp = np.asarray(keypoints3d, dtype=np.float64)
    if kp.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"keypoints3d: expected shape (..., {NUM_KEYPOINTS}, 3), got {kp.shape}")
    index = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
    return np.stack([kp[..., [index[n] for n in names], :].mean(axis=-2) for names in MEDIAPIPE_FROM_PHALANX],
                    axis=-2)


def _optional(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def mediapipe_document(tracks: Tracks) -> dict:
    lm = mediapipe_landmarks(tracks.keypoints3d)
    return {
        "format": "mediapipe-hand-world-landmarks",
        "version": 1,
        "handedness": "Right",
        "units": "world units of the calibration (phalanx's hand model: about 1 cm)",
        "coordinates": "the world frame of calibration.toml",
        "landmark_names": list(MEDIAPIPE_NAMES),
        "mapping": {name: src[0] if len(src) == 1 else f"mean of {', '.join(src)}"
                    for name, src in zip(MEDIAPIPE_NAMES, MEDIAPIPE_FROM_PHALANX)},
        "frames": [
            {"frame": int(f), "ess": _optional(tracks.ess[i]), "chamfer": _optional(tracks.chamfer[i]),
             "world_landmarks": [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in lm[i]]}
            for i, f in enumerate(tracks.frames)
        ],
    }


def write_mediapipe(path: str | os.PathLike[str], tracks: Tracks) -> Path:
    text = json.dumps(mediapipe_document(tracks), indent=1, allow_nan=False)
    atomic_write_bytes(Path(path), (text + "\n").encode())
    return Path(path)


# --------------------------------------------------------------------------- BVH

BVH_ROTATION = "Zrotation Yrotation Xrotation"
_FINGER_JOINTS = ("mcp", "pip", "dip")
_THUMB_JOINTS = ("cmc", "mcp", "ip")
FOLDED = (2, 3, 4)  # the digits the palm fold turns (common.hand)


def bvh_joint_names(digit: int) -> tuple[str, str, str]:
    """The three joints of a digit's chain, base first."""
    joints = _THUMB_JOINTS if digit == 0 else _FINGER_JOINTS
    return tuple(f"{DIGITS[digit]}_{j}" for j in joints)


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """Angles (..., 3) in degrees, (z, y, x), with R = Rz(z) Ry(y) Rx(x) for rotations R (..., 3, 3).

    At y = +-90 degrees (gimbal lock) x is 0 and z takes the whole turn about the vertical."""
    R = np.asarray(R, dtype=np.float64)
    sy = np.clip(-R[..., 2, 0], -1.0, 1.0)
    cy = np.hypot(R[..., 0, 0], R[..., 1, 0])
    locked = cy < 1e-9
    y = np.arctan2(sy, cy)
    x = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    z = np.where(locked, np.arctan2(-R[..., 0, 1], R[..., 1, 1]), np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    return np.degrees(np.stack([z, y, x], axis=-1))


def bvh_channels(poses: np.ndarray, shape: HandShape) -> np.ndarray:
    """The motion channels (N, 6 + 3 * 16) of poses (N, 27), in the order ``bvh_text`` declares them."""
    p = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    n = len(p)
    cols = [p[:, 24:27], p[:, [23, 22, 21]]]  # the root: position, then rot_z, rot_y, rot_x

    def digit(d: int) -> list[np.ndarray]:
        q = p[:, 4 * d:4 * d + 4]
        base = (np.broadcast_to(_rodrigues(np.radians(shape.rest_rotation[d])), (n, 3, 3))
                @ axis_angle_matrices(shape.axes[d, 3], q[:, 3]) @ axis_angle_matrices(shape.axes[d, 0], q[:, 0]))
        return [euler_zyx(base), euler_zyx(axis_angle_matrices(shape.axes[d, 1], q[:, 1])),
                euler_zyx(axis_angle_matrices(shape.axes[d, 2], q[:, 2]))]

    for d in (0, 1):
        cols += digit(d)
    cols.append(euler_zyx(axis_angle_matrices(shape.fold_axis, p[:, 20])))
    for d in FOLDED:
        cols += digit(d)
    return np.concatenate(cols, axis=1)


def _vec(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def bvh_hierarchy(shape: HandShape) -> str:
    """The HIERARCHY section for ``shape``: offsets are its joint positions and segment lengths."""
    lines = ["HIERARCHY", "ROOT hand", "{", "\tOFFSET 0 0 0",
             f"\tCHANNELS 6 Xposition Yposition Zposition {BVH_ROTATION}"]

    def chain(d: int, offset: np.ndarray, depth: int) -> None:
        names = bvh_joint_names(d)
        at = [offset, [0.0, shape.lengths[d, 0], 0.0], [0.0, shape.lengths[d, 1], 0.0]]
        for j in range(3):
            t = "\t" * (depth + j)
            lines.extend([f"{t}JOINT {names[j]}", f"{t}{{", f"{t}\tOFFSET {_vec(at[j])}",
                          f"{t}\tCHANNELS 3 {BVH_ROTATION}"])
        t = "\t" * (depth + 3)
        lines.extend([f"{t}End Site", f"{t}{{", f"{t}\tOFFSET {_vec([0.0, shape.lengths[d, 2], 0.0])}", f"{t}}}"])
        for j in reversed(range(3)):
            lines.append("\t" * (depth + j) + "}")

    chain(0, shape.bases[0], 1)
    chain(1, shape.bases[1], 1)
    c = shape.bases[0]  # the fold turns about an axis through the thumb's base
    lines += ["\tJOINT palm_fold", "\t{", f"\t\tOFFSET {_vec(c)}", f"\t\tCHANNELS 3 {BVH_ROTATION}"]
    for d in FOLDED:
        chain(d, shape.bases[d] - c, 2)
    lines += ["\t}", "}"]
    return "\n".join(lines) + "\n"


def frame_step(frames: np.ndarray) -> int:
    """The smallest step between consecutive frames (1 for fewer than two)."""
    steps = np.diff(np.asarray(frames, dtype=np.int64))
    return int(steps.min()) if steps.size else 1


def bvh_text(poses: np.ndarray, shape: HandShape, frame_time: float) -> str:
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"frame time must be a positive number of seconds, got {frame_time}")
    channels = bvh_channels(poses, shape) if len(poses) else np.zeros((0, 54))
    motion = ["MOTION", f"Frames: {len(channels)}", f"Frame Time: {frame_time:.10g}"]
    motion += [" ".join(f"{v:.10g}" for v in row) for row in channels]
    return bvh_hierarchy(shape) + "\n".join(motion) + "\n"


def write_bvh(path: str | os.PathLike[str], tracks: Tracks, shape: HandShape, fps: float) -> Path:
    """The tracks' poses through ``shape``, one BVH frame a tracked frame, at ``fps`` / the frame step."""
    text = bvh_text(tracks.poses, shape, frame_step(tracks.frames) / float(fps))
    atomic_write_bytes(Path(path), text.encode())
    return Path(path)


# --------------------------------------------------------------------------- which hand

def hand_mismatch(tracks: Tracks, shape: HandShape) -> float:
    """The largest distance between the stored keypoints and the forward
    kinematics of the stored poses through ``shape`` (0 for no frames)."""
    if not len(tracks.frames):
        return 0.0
    kp = forward_kinematics(tracks.poses, shape).keypoints
    return float(np.max(np.linalg.norm(kp - tracks.keypoints3d, axis=-1)))


def check_hand(tracks: Tracks, shape: HandShape, tracks_path: str | os.PathLike[str], hand_name: str,
               how: str = "--hand hand.toml") -> None:
    """FormatError naming the tracks' keypoints when ``shape`` is not the hand they were made with
    (``how``: the options that choose the hand, for the message)."""
    d = hand_mismatch(tracks, shape)
    if not d <= HAND_TOLERANCE:
        raise FormatError(tracks_path, "keypoints3d",
                          f"not made with {hand_name}: its forward kinematics of the stored poses is up to "
                          f"{d:.3g} units away; give the hand the tracks were made with ({how})")


def resolve_hand(tracks: Tracks, hand: str | None = None, seq: str | None = None) -> tuple[HandShape, str]:
    """The hand shape for ``tracks`` and a name for it: ``hand``; else the sequence's
    ``hand.toml`` (the default hand where it has none); else the hand file the
    tracks' settings name, where it exists; else the default hand."""
    if hand:
        return HandShape.load(hand), str(hand)
    candidates = []
    if seq:
        candidates.append(Path(seq) / "hand.toml")
    else:
        recorded = tracks.settings.get("hand")
        if isinstance(recorded, str) and recorded:
            candidates.append(Path(recorded))
    for p in candidates:
        if p.is_file():
            return HandShape.load(p), str(p)
    return HandShape.default(), "the default hand (Buchholz's proportions)"


# --------------------------------------------------------------------------- one call

@dataclass
class ExportSummary:
    format: str
    frames: int
    out: str
    note: str = ""

    def line(self) -> str:
        return f"wrote {self.frames} frames as {self.format} -> {self.out}" + (f" ({self.note})" if self.note else "")


def export_tracks(tracks_path: str | os.PathLike[str], fmt: str, out: str | os.PathLike[str],
                  hand: str | None = None, seq: str | None = None, fps: float | None = None) -> ExportSummary:
    """Read a tracks file and write it as ``fmt`` (one of ``FORMATS``) to ``out``, atomically.

    ``hand``, ``seq`` (``resolve_hand``) and ``fps`` (default: the sequence's,
    else 30) matter for BVH only."""
    if fmt not in FORMATS:
        raise ValueError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    out = Path(out)
    if out.exists() and out.resolve() == Path(tracks_path).resolve():
        raise FileExistsError(f"{out}: is the tracks file itself; choose another --out")
    tracks = load_tracks(tracks_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    note = ""
    if fmt == "csv":
        write_csv(out, tracks)
    elif fmt == "mediapipe":
        write_mediapipe(out, tracks)
    else:
        shape, name = resolve_hand(tracks, hand, seq)
        check_hand(tracks, shape, tracks_path, name, "--hand hand.toml, or --seq SEQ for the sequence's")
        if fps is None:
            if seq:
                from common.sequence import Sequence

                fps = Sequence.open(seq).info.fps
                note = f"{fps:g} fps of {seq}"
            else:
                fps = 30.0
                note = "30 fps: give --fps or --seq for the take's rate"
        write_bvh(out, tracks, shape, fps)
        note = f"hand: {name}; " + (note or f"{fps:g} fps")
    return ExportSummary(fmt, len(tracks.frames), str(out), note)
