"""The tracks file ``tracks.npz`` (README.md, "File formats"), format version 1.

Arrays (T frames, C cameras):

    frames          (T,)        int64    frame numbers, in the order tracked
    poses           (T, 27)     float64  estimates, DOF_NAMES order
    keypoints3d     (T, 22, 3)  float64  world units, KEYPOINT_NAMES order
    dof_names       (27,)       str
    keypoint_names  (22,)       str
    chamfer         (T,)        float64  summed chamfer of the estimate over cameras (NaN: not available)
    ess             (T,)        float64  effective sample size of the final weights (NaN: not available)
    cameras_used    (T, C)      bool     cameras whose distances entered the weights
    camera_names    (C,)        str
    settings_json   ()          str      JSON object of the run's settings, with "seed"
    format_version  ()          int64    1
    complete        ()          bool     True only once the run closed without error
    sequence_json   ()          str      optional: JSON object identifying the sequence tracked
                                         (``common.sequence.Sequence.identity``)

``sequence_json`` holds the take's ``name`` and ``root`` (its folder's absolute
path when tracked, for messages only) and the SHA-256 digests that tell it from
another take, wherever its folder has moved: ``sequence_toml``,
``calibration_toml`` and ``first_images`` (camera name to "png:" and the digest
of its first frame's image file, or "video:" and that of its video's first
MiB; null where unreadable).  ``phalanx track --resume`` refuses a file whose
digests are not those of SEQ, ``phalanx evaluate``/``video``/``view`` refuse
tracks of another take (``sequence_mismatch``).  Files written before the
field, and those of ``phalanx live`` from cameras or a network source (no
sequence folder), have none; they load as before and are not checked.

The writer rewrites the whole archive through a temporary file and
``os.replace``, so the file on disk is always a complete tracks file holding
every frame flushed so far; a crash loses at most the last throttle interval.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError
from .file_kinds import TRACKS
from .pose import DOF_NAMES, KEYPOINT_NAMES, NUM_DOF, NUM_KEYPOINTS
from .sequence import (
    atomic_write_bytes,
    check_array,
    check_names,
    check_unique_frames,
    identity_differences,
    load_npz,
    npz_bytes,
)

FORMAT_VERSION = 1
TRACKS_FILE = "tracks.npz"
_KEYS = (
    "frames", "poses", "keypoints3d", "dof_names", "keypoint_names", "chamfer", "ess",
    "cameras_used", "camera_names", "settings_json", "format_version", "complete",
)
SEQUENCE_KEY = "sequence_json"  # optional


def _json_default(value: Any) -> Any:
    # settings often carry numpy scalars/arrays and paths straight from argparse/click
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    raise TypeError(f"settings value {value!r} of type {type(value).__name__} is not JSON-serialisable")


def settings_to_json(settings: Mapping[str, Any], seed: int | None) -> str:
    """The settings with the seed folded in, as the JSON stored in the file."""
    if "seed" in settings and settings["seed"] != seed:
        raise ValueError(f"settings['seed'] = {settings['seed']!r} disagrees with seed = {seed!r}")
    if seed is not None and (not isinstance(seed, (int, np.integer)) or isinstance(seed, bool)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    merged = {str(k): v for k, v in settings.items()}
    merged["seed"] = None if seed is None else int(seed)
    return json.dumps(merged, sort_keys=True, default=_json_default)


def sequence_mismatch(recorded: Mapping[str, Any] | None, current: Mapping[str, Any],
                      calibration: bool = True) -> str | None:
    """None where the identity ``recorded`` in a tracks file (None: none recorded)
    is that of the take ``current`` (``Sequence.identity``), else what differs,
    in words, to follow "the file was ..."; ``calibration`` as for
    ``identity_differences``."""
    if recorded is None:
        return None
    differ = identity_differences(recorded, current, calibration)
    if not differ:
        return None
    then, now = recorded.get("root"), current.get("root")
    what = ", ".join(differ)
    if then == now:
        return f"made from {now} before it changed (they differ in {what})"
    name = recorded.get("name")
    made = f"sequence {name!r} at {then}" if name else f"the sequence at {then}"
    return f"made from {made}, not {now} (they differ in {what})"


@dataclass
class Tracks:
    """A loaded tracks file; see the module docstring for the arrays."""

    frames: np.ndarray
    poses: np.ndarray
    keypoints3d: np.ndarray
    chamfer: np.ndarray
    ess: np.ndarray
    cameras_used: np.ndarray
    camera_names: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)
    complete: bool = False
    format_version: int = FORMAT_VERSION
    dof_names: tuple[str, ...] = DOF_NAMES
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES
    # the take tracked (``sequence_json``); None: not recorded
    sequence: dict[str, Any] | None = None

    @property
    def seed(self) -> int | None:
        return self.settings.get("seed")

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def index_of(self, frame: int) -> int:
        """Row of ``frame``; KeyError if it was not tracked."""
        hits = np.flatnonzero(self.frames == frame)
        if hits.size == 0:
            raise KeyError(f"frame {frame} is not in the tracks")
        return int(hits[0])


def _tracks_arrays(
    frames: np.ndarray,
    poses: np.ndarray,
    keypoints3d: np.ndarray,
    chamfer: np.ndarray,
    ess: np.ndarray,
    cameras_used: np.ndarray,
    camera_names: SequenceABC[str],
    settings_json: str,
    complete: bool,
    sequence_json: str | None = None,
) -> dict[str, np.ndarray]:
    arrays = {
        "frames": np.asarray(frames, dtype=np.int64),
        "poses": np.asarray(poses, dtype=np.float64),
        "keypoints3d": np.asarray(keypoints3d, dtype=np.float64),
        "dof_names": np.asarray(DOF_NAMES, dtype=str),
        "keypoint_names": np.asarray(KEYPOINT_NAMES, dtype=str),
        "chamfer": np.asarray(chamfer, dtype=np.float64),
        "ess": np.asarray(ess, dtype=np.float64),
        "cameras_used": np.asarray(cameras_used, dtype=bool),
        "camera_names": np.asarray(list(camera_names), dtype=str),
        "settings_json": np.asarray(settings_json, dtype=str),
        "format_version": np.asarray(FORMAT_VERSION, dtype=np.int64),
        "complete": np.asarray(bool(complete)),
    }
    if sequence_json is not None:
        arrays[SEQUENCE_KEY] = np.asarray(sequence_json, dtype=str)
    return arrays


def load_tracks(path: str | os.PathLike[str]) -> Tracks:
    """Read and validate a tracks file; FormatError names the file and field."""
    p = os.fspath(path)
    a = load_npz(p, _KEYS, optional=(SEQUENCE_KEY,), kind=TRACKS)

    version = check_array(a, "format_version", (), p, "int")
    if int(version) != FORMAT_VERSION:
        raise FormatError(p, "format_version", f"expected {FORMAT_VERSION}, got {int(version)}")

    check_names(a["dof_names"], DOF_NAMES, p, "dof_names")
    check_names(a["keypoint_names"], KEYPOINT_NAMES, p, "keypoint_names")

    names = check_array(a, "camera_names", (None,), p, "str")
    camera_names = tuple(str(n) for n in names)
    if not camera_names or any(not n for n in camera_names) or len(set(camera_names)) != len(camera_names):
        raise FormatError(p, "camera_names", f"expected non-empty, unique camera names, got {list(camera_names)}")
    c = len(camera_names)

    frames = check_array(a, "frames", (None,), p, "int")
    t = frames.shape[0]
    check_unique_frames(frames, p)
    poses = check_array(a, "poses", (t, NUM_DOF), p, "float", finite=True)
    kp = check_array(a, "keypoints3d", (t, NUM_KEYPOINTS, 3), p, "float", finite=True)
    chamfer = check_array(a, "chamfer", (t,), p, "float")
    ess = check_array(a, "ess", (t,), p, "float")
    if np.any(np.isinf(chamfer)) or np.any(chamfer < 0):
        raise FormatError(p, "chamfer", "expected non-negative finite values (NaN for not available)")
    if np.any(np.isinf(ess)) or np.any(ess < 0):
        raise FormatError(p, "ess", "expected non-negative finite values (NaN for not available)")
    used = check_array(a, "cameras_used", (t, c), p, "bool")

    text = str(check_array(a, "settings_json", (), p, "str"))
    try:
        settings = json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(p, "settings_json", f"invalid JSON: {e.msg}") from None
    if not isinstance(settings, dict):
        raise FormatError(p, "settings_json", f"expected a JSON object, got {type(settings).__name__}")
    seed = settings.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise FormatError(p, "settings_json", f"'seed' must be an integer or null, got {seed!r}")

    complete = check_array(a, "complete", (), p, "bool")

    sequence = None
    if SEQUENCE_KEY in a:
        text = str(check_array(a, SEQUENCE_KEY, (), p, "str"))
        try:
            sequence = json.loads(text)
        except json.JSONDecodeError as e:
            raise FormatError(p, SEQUENCE_KEY, f"invalid JSON: {e.msg}") from None
        if not isinstance(sequence, dict):
            raise FormatError(p, SEQUENCE_KEY, f"expected a JSON object, got {type(sequence).__name__}")
        images = sequence.get("first_images")
        if images is not None and not isinstance(images, dict):
            raise FormatError(p, SEQUENCE_KEY, f"'first_images' must be an object, got {type(images).__name__}")

    return Tracks(
        frames=frames.astype(np.int64),
        poses=poses.astype(np.float64),
        keypoints3d=kp.astype(np.float64),
        chamfer=chamfer.astype(np.float64),
        ess=ess.astype(np.float64),
        cameras_used=used,
        camera_names=camera_names,
        settings=settings,
        complete=bool(complete),
        format_version=int(version),
        sequence=sequence,
    )


class TracksWriter:
    """Append per-frame results to ``tracks.npz``, keeping the file valid throughout.

    The (empty) file is written on construction.  After an append the archive
    is rewritten if ``min_interval_s`` has passed since the last rewrite;
    :meth:`flush` and :meth:`close` always rewrite.  Leaving a ``with`` block by
    an exception writes every appended frame with ``complete = False``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        settings: Mapping[str, Any],
        seed: int | None,
        camera_names: SequenceABC[str],
        min_interval_s: float = 0.5,
        previous: "Tracks | None" = None,
        sequence: Mapping[str, Any] | None = None,
    ) -> None:
        """``previous``: the frames of an interrupted file to go on from (its
        camera names must be these); they are written first, as they were.
        ``sequence``: the identity of the take tracked (``Sequence.identity``),
        recorded as ``sequence_json``; None: none (a live run's cameras)."""
        self.path = Path(path)
        names = [str(n) for n in camera_names]
        if not names or any(not n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"camera_names must be non-empty and unique, got {names}")
        if previous is not None and tuple(previous.camera_names) != tuple(names):
            raise ValueError(f"{path}: cameras {list(previous.camera_names)}, not {names}")
        self.camera_names = tuple(names)
        self.settings_json = settings_to_json(settings, seed)
        self.sequence_json = None if sequence is None else json.dumps(dict(sequence), sort_keys=True)
        self.min_interval_s = float(min_interval_s)
        self._frames: list[int] = []
        self._seen: set[int] = set()
        self._poses: list[np.ndarray] = []
        self._keypoints: list[np.ndarray] = []
        self._chamfer: list[float] = []
        self._ess: list[float] = []
        self._used: list[np.ndarray] = []
        self._dirty = False
        self._closed = False
        if previous is not None:
            for i, f in enumerate(previous.frames):
                self._frames.append(int(f))
                self._seen.add(int(f))
                self._poses.append(previous.poses[i])
                self._keypoints.append(previous.keypoints3d[i])
                self._chamfer.append(float(previous.chamfer[i]))
                self._ess.append(float(previous.ess[i]))
                self._used.append(previous.cameras_used[i])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._write(complete=False)

    def __enter__(self) -> "TracksWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self.close(complete=exc_type is None)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def closed(self) -> bool:
        return self._closed

    def append(
        self,
        frame: int,
        pose: np.ndarray,
        keypoints3d: np.ndarray,
        chamfer: float,
        ess: float,
        cameras_used: SequenceABC[bool] | np.ndarray,
    ) -> None:
        """Record one frame's result (checked before anything is stored)."""
        if self._closed:
            raise ValueError(f"{self.path}: append after close")
        if not isinstance(frame, (int, np.integer)) or isinstance(frame, (bool, np.bool_)):
            raise ValueError(f"frame must be an integer, got {frame!r}")
        if int(frame) in self._seen:
            raise ValueError(f"frame {int(frame)} appended twice")
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (NUM_DOF,):
            raise ValueError(f"pose: expected shape ({NUM_DOF},), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"pose of frame {frame}: contains non-finite values")
        k = np.asarray(keypoints3d, dtype=np.float64)
        if k.shape != (NUM_KEYPOINTS, 3):
            raise ValueError(f"keypoints3d: expected shape ({NUM_KEYPOINTS}, 3), got {k.shape}")
        if not np.all(np.isfinite(k)):
            raise ValueError(f"keypoints3d of frame {frame}: contains non-finite values")
        ch, es = float(chamfer), float(ess)
        if math.isinf(ch) or ch < 0:
            raise ValueError(f"chamfer must be non-negative and finite (NaN: not available), got {ch}")
        if math.isinf(es) or es < 0:
            raise ValueError(f"ess must be non-negative and finite (NaN: not available), got {es}")
        u = np.asarray(cameras_used)
        if u.shape != (len(self.camera_names),):
            raise ValueError(f"cameras_used: expected shape ({len(self.camera_names)},), got {u.shape}")
        if u.dtype != np.bool_:
            if not np.issubdtype(u.dtype, np.integer) or not np.all((u == 0) | (u == 1)):
                raise ValueError(f"cameras_used: expected booleans, got {u.tolist()}")
            u = u.astype(bool)

        self._frames.append(int(frame))
        self._seen.add(int(frame))
        self._poses.append(p)
        self._keypoints.append(k)
        self._chamfer.append(ch)
        self._ess.append(es)
        self._used.append(u.copy())
        self._dirty = True
        if time.monotonic() - self._last_write >= self.min_interval_s:
            self._write(complete=False)

    def flush(self) -> None:
        """Rewrite the file now with every frame appended so far."""
        if self._closed:
            return
        if self._dirty:
            self._write(complete=False)

    def close(self, complete: bool = True) -> None:
        """Write the final file; ``complete`` marks a run that ended without error."""
        if self._closed:
            return
        self._write(complete=complete)
        self._closed = True

    def _write(self, complete: bool) -> None:
        t, c = len(self._frames), len(self.camera_names)
        arrays = _tracks_arrays(
            frames=np.asarray(self._frames, dtype=np.int64).reshape(t),
            poses=np.asarray(self._poses, dtype=np.float64).reshape(t, NUM_DOF),
            keypoints3d=np.asarray(self._keypoints, dtype=np.float64).reshape(t, NUM_KEYPOINTS, 3),
            chamfer=np.asarray(self._chamfer, dtype=np.float64).reshape(t),
            ess=np.asarray(self._ess, dtype=np.float64).reshape(t),
            cameras_used=np.asarray(self._used, dtype=bool).reshape(t, c),
            camera_names=self.camera_names,
            settings_json=self.settings_json,
            complete=complete,
            sequence_json=self.sequence_json,
        )
        atomic_write_bytes(self.path, npz_bytes(arrays))
        self._last_write = time.monotonic()
        self._dirty = False
