"""The sequence directory (README.md, "File formats"): reading, validating and writing.

Layout, format version 1::

    <seq>/sequence.toml       name, fps, first_frame, num_frames, image_size = [W, H],
                              kind = "silhouette" | "rgb", cameras = [...], units (optional)
    <seq>/calibration.toml    parsed by the camera module; only its path lives here
    <seq>/cam_0/000120.png    one image per frame, named by the zero-padded frame number
    <seq>/cam_0.mp4|.mkv|.avi stands in for the folder when the folder is absent
    <seq>/labels.csv          frame,label   (rock | paper | scissors | transition)
    <seq>/keypoints2d.json    optional manual 2D keypoints with confidence weights
    <seq>/truth.npz           optional ground truth of synthetic sequences

Images are returned as OpenCV decodes them (BGR channel order for colour).
Every reader raises :class:`~common.errors.FormatError` naming the file and the
field at fault; every writer goes through a temporary file in the target's
directory and ``os.replace`` so that a crash never leaves a half-written file.

:meth:`Sequence.identity` is what tells one take from another (a tracks file
records it, ``common.tracks``): digests of ``sequence.toml``, of
``calibration.toml`` and of the first frame's image files, cheap to take and
the same wherever the folder is moved or copied to.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import shutil
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w

from .atomic import atomic_path, atomic_write_bytes, npz_bytes, read_toml
from .errors import FormatError
from .file_kinds import TRUTH, wrong_kind
from .pose import DOF_NAMES, KEYPOINT_NAMES, NUM_DOF, NUM_KEYPOINTS

SEQUENCE_FILE = "sequence.toml"
CALIBRATION_FILE = "calibration.toml"
LABELS_FILE = "labels.csv"
KEYPOINTS2D_FILE = "keypoints2d.json"
TRUTH_FILE = "truth.npz"

KINDS = ("silhouette", "rgb")
LABELS = ("rock", "paper", "scissors", "transition")
VIDEO_EXTENSIONS = (".mp4", ".mkv", ".avi")
FRAME_DIGITS = 6

# FFV1 is lossless and ships with opencv-python-headless's FFmpeg; MP4 cannot
# hold FFV1, so .mp4 falls back to MPEG-4 part 2 (lossy, hence the threshold).
_FOURCC_BY_EXTENSION = {".avi": "FFV1", ".mkv": "FFV1", ".mp4": "mp4v"}
# Lossy codecs smear a 0/255 edge into grey; mid-grey splits it back.
VIDEO_SILHOUETTE_THRESHOLD = 127
# a camera's video enters a sequence's identity by its first bytes (its header
# and first frames): the whole file would be slow to read for a long take
IDENTITY_VIDEO_BYTES = 1 << 20


# atomic writes live in common.atomic; re-exported here for older imports


# --------------------------------------------------------------------------- field checks


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return _is_int(value) or isinstance(value, (float, np.floating))


def _require(d: Mapping[str, Any], key: str, path: str) -> Any:
    if key not in d:
        raise FormatError(path, key, "missing")
    return d[key]


def _int_field(value: Any, path: str, name: str, minimum: int, what: str) -> int:
    if not _is_int(value) or value < minimum:
        raise FormatError(path, name, f"expected {what}, got {_describe(value)}")
    return int(value)


def _str_field(value: Any, path: str, name: str) -> str:
    if not isinstance(value, str) or not value:
        raise FormatError(path, name, f"expected a non-empty string, got {_describe(value)}")
    return value


def _camera_name_ok(name: str) -> bool:
    # camera names become folder and file names inside the sequence directory
    return name not in (".", "..") and not any(c in name for c in "/\\\0")


def _cameras_field(value: Any, path: str, name: str) -> tuple[str, ...]:
    if not isinstance(value, (list, tuple)) or not value:
        raise FormatError(path, name, f"expected a non-empty list of camera names, got {_describe(value)}")
    for i, cam in enumerate(value):
        if not isinstance(cam, str) or not cam or not _camera_name_ok(cam):
            raise FormatError(
                path, f"{name}[{i}]", f"expected a camera name usable as a file name, got {_describe(cam)}"
            )
    if len(set(value)) != len(value):
        dup = sorted({c for c in value if list(value).count(c) > 1})
        raise FormatError(path, name, f"camera names must be unique, repeated: {dup}")
    return tuple(value)


def check_names(value: np.ndarray, expected: tuple[str, ...], path: str, name: str) -> None:
    """Stored name lists must match the code's exactly: a reordered file would
    otherwise be read silently with every column meaning something else."""
    got = tuple(str(v) for v in np.asarray(value).reshape(-1))
    if np.asarray(value).ndim != 1 or got != expected:
        raise FormatError(
            path, name, f"expected the {len(expected)} names {list(expected)}, got {list(got)}"
        )


# --------------------------------------------------------------------------- sequence.toml


@dataclass(frozen=True)
class SequenceInfo:
    """The contents of ``sequence.toml``; validated on construction."""

    name: str
    fps: float
    first_frame: int
    num_frames: int
    image_size: tuple[int, int]  # (W, H)
    kind: str
    cameras: tuple[str, ...]
    units: str | None = None

    def __post_init__(self) -> None:
        checked = _checked_info_fields(self._raw_dict(), "<SequenceInfo>")
        for key, value in checked.items():
            object.__setattr__(self, key, value)

    def _raw_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "fps": self.fps,
            "first_frame": self.first_frame,
            "num_frames": self.num_frames,
            "image_size": self.image_size,
            "kind": self.kind,
            "cameras": self.cameras,
            "units": self.units,
        }

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def frames(self) -> np.ndarray:
        """Frame numbers first_frame .. first_frame + num_frames - 1 (int64)."""
        return np.arange(self.first_frame, self.first_frame + self.num_frames, dtype=np.int64)

    def has_frame(self, frame: int) -> bool:
        return _is_int(frame) and self.first_frame <= frame < self.first_frame + self.num_frames

    def to_dict(self) -> dict[str, Any]:
        d = self._raw_dict()
        d["image_size"] = list(self.image_size)
        d["cameras"] = list(self.cameras)
        if self.units is None:
            del d["units"]  # TOML has no null
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], path: str | os.PathLike[str] = "<dict>") -> "SequenceInfo":
        if not isinstance(d, Mapping):
            raise FormatError(path, None, f"expected a table, got {_describe(d)}")
        return cls(**_checked_info_fields(d, os.fspath(path)))

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> "SequenceInfo":
        """Read and validate a ``sequence.toml`` file."""
        p = Path(path)
        return cls.from_dict(read_toml(p, missing="missing (every sequence directory needs one)"), p)

    def write(self, path: str | os.PathLike[str]) -> None:
        atomic_write_bytes(path, tomli_w.dumps(self.to_dict()).encode("utf-8"))


def _checked_info_fields(d: Mapping[str, Any], path: str) -> dict[str, Any]:
    name = _str_field(_require(d, "name", path), path, "name")

    fps = _require(d, "fps", path)
    if not _is_number(fps) or not math.isfinite(fps) or fps <= 0:
        raise FormatError(path, "fps", f"expected a positive number, got {_describe(fps)}")

    first = _int_field(_require(d, "first_frame", path), path, "first_frame", 0, "a non-negative integer")
    num = _int_field(_require(d, "num_frames", path), path, "num_frames", 1, "a positive integer")

    size = _require(d, "image_size", path)
    if (
        not isinstance(size, (list, tuple))
        or len(size) != 2
        or not all(_is_int(v) and v > 0 for v in size)
    ):
        raise FormatError(path, "image_size", f"expected [W, H], two positive integers, got {_describe(size)}")

    kind = _require(d, "kind", path)
    if kind not in KINDS:
        raise FormatError(path, "kind", f"expected one of {list(KINDS)}, got {_describe(kind)}")

    cameras = _cameras_field(_require(d, "cameras", path), path, "cameras")

    units = d.get("units")
    if units is not None:
        units = _str_field(units, path, "units")

    return {
        "name": name,
        "fps": float(fps),
        "first_frame": first,
        "num_frames": num,
        "image_size": (int(size[0]), int(size[1])),
        "kind": kind,
        "cameras": cameras,
        "units": units,
    }


# --------------------------------------------------------------------------- labels.csv


def _parse_labels(text: str, path: str, info: SequenceInfo | None) -> dict[int, str]:
    rows = csv.reader(io.StringIO(text))
    header = next(rows, None)
    if header is None or [h.strip().lstrip("\ufeff") for h in header] != ["frame", "label"]:
        raise FormatError(path, "header", f"expected 'frame,label', got {_describe(header)}", line=1)
    labels: dict[int, str] = {}
    for row in rows:
        line = rows.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise FormatError(path, "row", f"expected 2 columns (frame,label), got {len(row)}", line=line)
        frame_text, label = row[0].strip(), row[1].strip()
        try:
            frame = int(frame_text)
        except ValueError:
            raise FormatError(path, "frame", f"expected an integer, got {frame_text!r}", line=line) from None
        if info is not None and not info.has_frame(frame):
            raise FormatError(
                path, "frame",
                f"frame {frame} outside the sequence ({info.first_frame}..{info.first_frame + info.num_frames - 1})",
                line=line,
            )
        if frame in labels:
            raise FormatError(path, "frame", f"frame {frame} labelled twice", line=line)
        if label not in LABELS:
            raise FormatError(path, "label", f"expected one of {list(LABELS)}, got {label!r}", line=line)
        labels[frame] = label
    return labels


def _labels_text(labels: Mapping[int, str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "label"])
    for frame in sorted(labels):
        w.writerow([int(frame), labels[frame]])
    return buf.getvalue()


# --------------------------------------------------------------------------- keypoints2d.json


def _reject_constant(name: str) -> float:
    raise ValueError(f"non-finite number {name} is not allowed")


@dataclass
class Keypoints2D:
    """Manual 2D keypoints: ``frames[frame][camera]`` is a (22, 3) array of (x, y, w).

    x, y are pixel coordinates; w >= 0 is the confidence weight (0 means "not
    labelled"; the seed weighs visible points 10x occluded ones).
    """

    frames: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = _checked_keypoints(self.to_dict(), "<Keypoints2D>", None)

    def stack(self, frame: int, cameras: Iterable[str]) -> np.ndarray:
        """(C, 22, 3) for ``cameras``; cameras without labels get weight 0."""
        cams = list(cameras)
        out = np.zeros((len(cams), NUM_KEYPOINTS, 3), dtype=np.float64)
        per_cam = self.frames.get(int(frame), {})
        for i, cam in enumerate(cams):
            if cam in per_cam:
                out[i] = per_cam[cam]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "keypoint_names": list(KEYPOINT_NAMES),
            "frames": {
                str(int(f)): {cam: np.asarray(kp, dtype=np.float64).tolist() for cam, kp in cams.items()}
                for f, cams in sorted(self.frames.items())
            },
        }

    @classmethod
    def from_dict(
        cls,
        d: Mapping[str, Any],
        path: str | os.PathLike[str] = "<dict>",
        info: SequenceInfo | None = None,
    ) -> "Keypoints2D":
        """Validate ``d``; with ``info``, frames and cameras must belong to that sequence."""
        kp = cls.__new__(cls)
        kp.frames = _checked_keypoints(d, os.fspath(path), info)
        return kp

    @classmethod
    def read(cls, path: str | os.PathLike[str], info: SequenceInfo | None = None) -> "Keypoints2D":
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise FormatError(p, None, f"unreadable: {e}") from None
        try:
            d = json.loads(text, parse_constant=_reject_constant)
        except json.JSONDecodeError as e:
            raise FormatError(p, None, f"invalid JSON: {e.msg}", line=e.lineno) from None
        except ValueError as e:  # NaN / Infinity tokens, which strict JSON lacks
            raise FormatError(p, None, f"invalid JSON: {e}") from None
        return cls.from_dict(d, p, info)

    def write(self, path: str | os.PathLike[str]) -> None:
        text = json.dumps(self.to_dict(), allow_nan=False)
        atomic_write_bytes(path, text.encode("utf-8"))


def _checked_keypoints(d: Any, path: str, info: SequenceInfo | None) -> dict[int, dict[str, np.ndarray]]:
    if not isinstance(d, Mapping):
        raise FormatError(path, None, f"expected a JSON object, got {_describe(d)}")
    names = _require(d, "keypoint_names", path)
    if not isinstance(names, (list, tuple)) or tuple(names) != KEYPOINT_NAMES:
        raise FormatError(
            path, "keypoint_names", f"expected the {NUM_KEYPOINTS} names {list(KEYPOINT_NAMES)}, got {_describe(names)}"
        )
    frames = _require(d, "frames", path)
    if not isinstance(frames, Mapping):
        raise FormatError(path, "frames", f"expected an object keyed by frame number, got {_describe(frames)}")
    out: dict[int, dict[str, np.ndarray]] = {}
    for key, cams in frames.items():
        fname = f"frames.{key}"
        if _is_int(key):
            frame = int(key)
        else:
            try:
                frame = int(str(key).strip())
            except ValueError:
                raise FormatError(path, fname, f"expected a frame number as key, got {key!r}") from None
        if info is not None and not info.has_frame(frame):
            raise FormatError(path, fname, f"frame {frame} outside the sequence")
        if frame in out:
            raise FormatError(path, fname, f"frame {frame} given twice")
        if not isinstance(cams, Mapping):
            raise FormatError(path, fname, f"expected an object keyed by camera name, got {_describe(cams)}")
        out[frame] = {}
        for cam, rows in cams.items():
            cname = f"{fname}.{cam}"
            if not isinstance(cam, str) or (info is not None and cam not in info.cameras):
                known = list(info.cameras) if info is not None else []
                raise FormatError(path, cname, f"unknown camera {cam!r} (known: {known})")
            out[frame][cam] = _checked_keypoint_rows(rows, path, cname)
    return out


def _checked_keypoint_rows(rows: Any, path: str, name: str) -> np.ndarray:
    if isinstance(rows, np.ndarray):
        arr = rows
        if arr.shape != (NUM_KEYPOINTS, 3):
            raise FormatError(path, name, f"expected shape ({NUM_KEYPOINTS}, 3), got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_:
            raise FormatError(path, name, f"expected numbers, got dtype {arr.dtype}")
    else:
        if not isinstance(rows, (list, tuple)) or len(rows) != NUM_KEYPOINTS:
            n = len(rows) if isinstance(rows, (list, tuple)) else _describe(rows)
            raise FormatError(path, name, f"expected {NUM_KEYPOINTS} rows of [x, y, w], got {n}")
        for i, row in enumerate(rows):
            if not isinstance(row, (list, tuple)) or len(row) != 3 or not all(_is_number(v) for v in row):
                raise FormatError(path, f"{name}[{i}]", f"expected [x, y, w], three numbers, got {_describe(row)}")
        arr = np.asarray(rows)
    arr = arr.astype(np.float64)
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if bad.size:
        raise FormatError(path, f"{name}[{bad[0]}]", f"non-finite value in {arr[bad[0]].tolist()}")
    neg = np.flatnonzero(arr[:, 2] < 0)
    if neg.size:
        raise FormatError(path, f"{name}[{neg[0]}]", f"weight w must be >= 0, got {arr[neg[0], 2]}")
    return arr


# --------------------------------------------------------------------------- truth.npz


@dataclass
class Truth:
    """Ground truth of a synthetic sequence: one pose and 22 keypoints per frame."""

    frames: np.ndarray  # (T,) int64
    poses: np.ndarray  # (T, 27) float64, DOF_NAMES order
    keypoints3d: np.ndarray  # (T, 22, 3) float64, world units, KEYPOINT_NAMES order
    dof_names: tuple[str, ...] = DOF_NAMES
    keypoint_names: tuple[str, ...] = KEYPOINT_NAMES

    def __post_init__(self) -> None:
        checked = _checked_truth(self._arrays(), "<Truth>")
        self.frames, self.poses, self.keypoints3d = checked

    def _arrays(self) -> dict[str, np.ndarray]:
        return {
            "frames": np.asarray(self.frames),
            "poses": np.asarray(self.poses),
            "keypoints3d": np.asarray(self.keypoints3d),
            "dof_names": np.asarray(self.dof_names, dtype=str),
            "keypoint_names": np.asarray(self.keypoint_names, dtype=str),
        }

    def to_npz(self, path: str | os.PathLike[str]) -> None:
        atomic_write_bytes(path, npz_bytes(self._arrays()))

    @classmethod
    def from_npz(cls, path: str | os.PathLike[str]) -> "Truth":
        arrays = load_npz(path, ("frames", "poses", "keypoints3d", "dof_names", "keypoint_names"),
                          kind=TRUTH)
        frames, poses, kp = _checked_truth(arrays, os.fspath(path))
        return cls(frames, poses, kp)


def load_npz(path: str | os.PathLike[str], keys: Iterable[str],
             optional: Iterable[str] = (), kind: str | None = None) -> dict[str, np.ndarray]:
    """Load ``keys`` from an ``.npz`` without unpickling, and those of ``optional``
    that it holds; FormatError names the bad key.  ``kind``: what the file should
    be (a ``common.file_kinds.describe_npz`` text): an archive of another kind
    phalanx writes is refused naming what it is (not a key it lacks)."""
    p = Path(path)
    try:
        npz = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise FormatError(p, None, "missing") from None
    except Exception as e:  # zipfile, pickle and OS errors all mean "not an npz"
        raise FormatError(p, None, f"not a readable .npz archive: {e}") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise FormatError(p, None, "expected an .npz archive, found a single .npy array")
    out: dict[str, np.ndarray] = {}
    with npz:
        other = None if kind is None else wrong_kind(npz, kind)
        if other is not None:
            raise FormatError(p, None, f"{other}, not {kind}")
        wanted = list(keys) + [k for k in optional if k in npz.files]
        for key in wanted:
            if key not in npz.files:
                raise FormatError(p, key, "missing")
            try:
                out[key] = npz[key]
            except ValueError as e:  # object arrays need pickle, which stays off
                raise FormatError(p, key, f"unreadable without pickle: {e}") from None
            except Exception as e:
                raise FormatError(p, key, f"corrupt: {e}") from None
    return out


def check_array(
    arrays: Mapping[str, np.ndarray],
    key: str,
    shape: tuple[int | None, ...],
    path: str,
    kind: str,
    finite: bool = False,
) -> np.ndarray:
    """Check ``arrays[key]``: ``shape`` (None = any length), dtype ``kind``
    ("int", "float", "bool" or "str"), optionally finiteness."""
    a = np.asarray(arrays[key])
    pretty = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        raise FormatError(path, key, f"expected shape {pretty}, got {a.shape}")
    ok = {
        "int": np.issubdtype(a.dtype, np.integer),
        # integers are exact in float64 and some tools write them for floats
        "float": (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)),
        "bool": a.dtype == np.bool_,
        "str": a.dtype.kind == "U",
    }[kind]
    if not ok:
        raise FormatError(path, key, f"expected {kind} values, got dtype {a.dtype}")
    if finite and not np.all(np.isfinite(a)):
        first = np.argwhere(~np.isfinite(a))[0]
        raise FormatError(path, key, f"non-finite value at index {tuple(int(i) for i in first)}")
    return a


def check_unique_frames(frames: np.ndarray, path: str, key: str = "frames") -> None:
    uniq, counts = np.unique(frames, return_counts=True)
    if np.any(counts > 1):
        raise FormatError(path, key, f"frame {int(uniq[counts > 1][0])} appears more than once")


def _checked_truth(arrays: Mapping[str, np.ndarray], path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    frames = check_array(arrays, "frames", (None,), path, "int")
    t = frames.shape[0]
    poses = check_array(arrays, "poses", (t, NUM_DOF), path, "float", finite=True)
    kp = check_array(arrays, "keypoints3d", (t, NUM_KEYPOINTS, 3), path, "float", finite=True)
    check_names(arrays["dof_names"], DOF_NAMES, path, "dof_names")
    check_names(arrays["keypoint_names"], KEYPOINT_NAMES, path, "keypoint_names")
    check_unique_frames(frames, path)
    return frames.astype(np.int64), poses.astype(np.float64), kp.astype(np.float64)


# --------------------------------------------------------------------------- video


def write_video(
    path: str | os.PathLike[str], frames_iter: Iterable[np.ndarray], fps: float
) -> int:
    """Write frames ((H, W) grey/bool or (H, W, 3) BGR) to a video; return the count.

    The codec follows the extension: FFV1 (lossless) for .avi and .mkv, MPEG-4
    for .mp4.  Bool frames become 0/255.  The file appears only when complete.
    """
    p = Path(path)
    fourcc = _FOURCC_BY_EXTENSION.get(p.suffix.lower())
    if fourcc is None:
        raise ValueError(f"{p}: video extension must be one of {sorted(_FOURCC_BY_EXTENSION)}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    count = 0
    with atomic_path(p) as tmp:
        writer: cv2.VideoWriter | None = None
        size: tuple[int, int] | None = None
        try:
            for image in frames_iter:
                bgr = _as_bgr_uint8(image)
                if writer is None:
                    size = (bgr.shape[1], bgr.shape[0])
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), size, True)
                    if not writer.isOpened():
                        raise RuntimeError(f"{p}: OpenCV cannot write {fourcc} video here")
                elif (bgr.shape[1], bgr.shape[0]) != size:
                    raise ValueError(
                        f"{p}: frame {count}: expected size {size[0]}x{size[1]} (WxH), got {bgr.shape[1]}x{bgr.shape[0]}"
                    )
                writer.write(bgr)
                count += 1
        finally:
            if writer is not None:
                writer.release()
        if count == 0:
            raise ValueError(f"{p}: no frames to write")
    return count


def _as_bgr_uint8(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    if a.dtype != np.uint8:
        raise ValueError(f"expected uint8 or bool image, got dtype {a.dtype}")
    if a.ndim == 2:
        return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    if a.ndim == 3 and a.shape[2] == 3:
        return np.ascontiguousarray(a)
    raise ValueError(f"expected image shape (H, W) or (H, W, 3), got {a.shape}")


class _VideoReader:
    """Sequential reader over one video; seeks only when asked out of order."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise FormatError(path, None, "unreadable video (OpenCV cannot open it)")
        self._next = 0

    def read(self, index: int) -> np.ndarray:
        if index != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, image = self._cap.read()
        if not ok or image is None:
            self._next = -1  # position unknown: the next read seeks
            raise FormatError(self.path, None, f"cannot decode frame index {index} (video too short or corrupt)")
        self._next = index + 1
        return image

    def close(self) -> None:
        self._cap.release()


# --------------------------------------------------------------------------- reading


def read_png(path: Path, flag: int, what: str = "image", missing: str | None = None) -> np.ndarray:
    """Decode a PNG with OpenCV; every failure is a FormatError naming the file."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise FormatError(path, None, missing or f"missing {what}") from None
    except OSError as e:
        raise FormatError(path, None, f"unreadable {what}: {e}") from None
    image = cv2.imdecode(data, flag) if data.size else None
    if image is None:
        raise FormatError(path, None, f"unreadable {what} (not a decodable PNG)")
    return image


class Sequence:
    """A sequence directory opened for reading.  Use as a context manager, or
    call :meth:`close`, to release cached video readers."""

    def __init__(self, root: str | os.PathLike[str], info: SequenceInfo) -> None:
        self.root = Path(root)
        self.info = info
        self._videos: dict[str, _VideoReader] = {}
        self._sources: dict[str, Path | None] = {}

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> "Sequence":
        root = Path(path)
        if not root.is_dir():
            raise FormatError(root, None, "not a sequence directory")
        return cls(root, SequenceInfo.read(root / SEQUENCE_FILE))

    def __enter__(self) -> "Sequence":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for reader in self._videos.values():
            reader.close()
        self._videos.clear()
        self._sources.clear()

    def __repr__(self) -> str:
        i = self.info
        return f"Sequence({str(self.root)!r}, {i.kind}, {len(i.cameras)} cameras, {i.num_frames} frames)"

    @property
    def frames(self) -> np.ndarray:
        return self.info.frames

    @property
    def calibration_path(self) -> Path:
        return self.root / CALIBRATION_FILE

    def image_path(self, camera: str, frame: int) -> Path:
        return self.root / camera / f"{int(frame):0{FRAME_DIGITS}d}.png"

    def video_path(self, camera: str) -> Path | None:
        """The video standing in for ``camera``'s folder, or None if the folder exists."""
        if camera in self._sources:
            return self._sources[camera]
        if (self.root / camera).is_dir():
            self._sources[camera] = None
            return None
        for ext in VIDEO_EXTENSIONS:
            p = self.root / f"{camera}{ext}"
            if p.is_file():
                self._sources[camera] = p
                return p
        raise FormatError(
            self.root / camera, None,
            f"camera {camera!r} has neither an image folder nor a video ({', '.join(VIDEO_EXTENSIONS)})",
        )

    def _check_request(self, camera: str, frame: int) -> None:
        if camera not in self.info.cameras:
            raise ValueError(f"unknown camera {camera!r}; the sequence has {list(self.info.cameras)}")
        if not _is_int(frame):
            raise ValueError(f"frame must be an integer, got {frame!r}")
        if not self.info.has_frame(frame):
            i = self.info
            raise ValueError(f"frame {frame} outside the sequence ({i.first_frame}..{i.first_frame + i.num_frames - 1})")

    def read_frame(self, camera: str, frame: int) -> np.ndarray:
        """One image: (H, W) uint8 for silhouette sequences, (H, W, 3) BGR for rgb."""
        self._check_request(camera, frame)
        video = self.video_path(camera)
        if video is None:
            path = self.image_path(camera, frame)
            image = self._read_png(path)
        else:
            path = video
            if camera not in self._videos:
                self._videos[camera] = _VideoReader(video)
            image = self._videos[camera].read(int(frame) - self.info.first_frame)
            if self.info.kind == "silhouette":
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        w, h = self.info.image_size
        if image.shape[:2] != (h, w):
            raise FormatError(
                path, None,
                f"expected image size {w}x{h} (WxH) from sequence.toml, got {image.shape[1]}x{image.shape[0]}",
            )
        return image

    def _read_png(self, path: Path) -> np.ndarray:
        flag = cv2.IMREAD_UNCHANGED if self.info.kind == "silhouette" else cv2.IMREAD_COLOR
        image = read_png(path, flag)
        if self.info.kind == "silhouette" and image.ndim == 3:
            # any colour channel marks the hand; alpha is ignored
            image = image[..., :3].max(axis=2)
        return image

    def read_silhouettes(self, frame: int, cameras: Iterable[str] | None = None) -> np.ndarray:
        """(C, H, W) bool masks for ``frame``, True = hand, cameras in sequence order."""
        if self.info.kind != "silhouette":
            raise ValueError(f"{self.root}: kind is {self.info.kind!r}; segment it before reading silhouettes")
        cams = self.info.cameras if cameras is None else tuple(cameras)
        w, h = self.info.image_size
        out = np.empty((len(cams), h, w), dtype=bool)
        for i, cam in enumerate(cams):
            image = self.read_frame(cam, frame)
            if self.video_path(cam) is None:
                out[i] = image != 0
            else:
                out[i] = image > VIDEO_SILHOUETTE_THRESHOLD
        return out

    def missing_images(self, frames: Iterable[int], cameras: Iterable[str]) -> tuple[Path | None, int]:
        """The first image file of ``frames`` (in frame order, then camera order)
        that is not in its camera's folder, and how many are not, from one
        directory listing a camera (no file is opened); (None, 0) when every one
        is there.  A camera whose video stands in for its folder is not checked
        (its frames are decoded, not listed); one with neither is a FormatError."""
        names = [f"{int(f):0{FRAME_DIGITS}d}.png" for f in frames]
        cams = list(cameras)
        first: tuple[int, int] | None = None  # (frame index, camera index)
        count = 0
        for c, cam in enumerate(cams):
            if self.video_path(cam) is not None:
                continue
            try:
                present = set(os.listdir(self.root / cam))
            except OSError as e:
                raise FormatError(self.root / cam, None, f"unreadable image folder: {e}") from None
            gaps = [i for i, name in enumerate(names) if name not in present]
            count += len(gaps)
            if gaps and (first is None or (gaps[0], c) < first):
                first = (gaps[0], c)
        if first is None:
            return None, 0
        return self.root / cams[first[1]] / names[first[0]], count

    def identity(self) -> dict[str, Any]:
        """What tells this take from another (a JSON object; ``identity_differences``):
        ``name`` (sequence.toml's) and ``root`` (the folder's absolute path), for
        messages only; the SHA-256 of ``sequence.toml`` and of ``calibration.toml``;
        ``first_images``, for every camera of the sequence the SHA-256 of its first
        frame's image file ("png:..."), or of the first IDENTITY_VIDEO_BYTES of its
        video ("video:..."); null where a file cannot be read."""

        def digest(path: Path, limit: int = -1) -> str | None:
            try:
                with open(path, "rb") as f:
                    return hashlib.sha256(f.read(limit)).hexdigest()
            except OSError:
                return None

        images: dict[str, str | None] = {}
        for cam in self.info.cameras:
            try:
                video = self.video_path(cam)
            except FormatError:
                images[cam] = None
                continue
            if video is None:
                h = digest(self.image_path(cam, self.info.first_frame))
                images[cam] = None if h is None else f"png:{h}"
            else:
                h = digest(video, IDENTITY_VIDEO_BYTES)
                images[cam] = None if h is None else f"video:{h}"
        return {
            "name": self.info.name,
            "root": os.fspath(self.root.resolve()),
            "sequence_toml": digest(self.root / SEQUENCE_FILE),
            "calibration_toml": digest(self.calibration_path),
            "first_images": images,
        }

    def labels(self) -> dict[int, str]:
        """``labels.csv`` as {frame: label}; empty when the sequence has no labels."""
        path = self.root / LABELS_FILE
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}
        except (OSError, UnicodeDecodeError) as e:
            raise FormatError(path, None, f"unreadable: {e}") from None
        return _parse_labels(text, os.fspath(path), self.info)

    def keypoints2d(self) -> Keypoints2D | None:
        path = self.root / KEYPOINTS2D_FILE
        if not path.exists():
            return None
        return Keypoints2D.read(path, self.info)

    def truth(self) -> Truth | None:
        path = self.root / TRUTH_FILE
        if not path.exists():
            return None
        truth = Truth.from_npz(path)
        outside = ~np.isin(truth.frames, self.info.frames)
        if np.any(outside):
            raise FormatError(path, "frames", f"frame {int(truth.frames[outside][0])} outside the sequence")
        return truth


def identity_differences(recorded: Mapping[str, Any], current: Mapping[str, Any],
                         calibration: bool = True) -> list[str]:
    """What differs between two ``Sequence.identity`` objects, in words
    ("sequence.toml", "calibration.toml", "the first frame's images of cam_0");
    empty for the same take.  A part either side could not read (null, absent)
    is not compared; ``calibration`` False leaves the calibration out (a take
    calibrated again is still the same take)."""

    def known(value: Any) -> bool:
        return isinstance(value, str) and bool(value)

    out = []
    parts = [("sequence_toml", SEQUENCE_FILE)] + ([("calibration_toml", CALIBRATION_FILE)] if calibration else [])
    for key, what in parts:
        a, b = recorded.get(key), current.get(key)
        if known(a) and known(b) and a != b:
            out.append(what)
    mine, theirs = recorded.get("first_images"), current.get("first_images")
    if isinstance(mine, Mapping) and isinstance(theirs, Mapping):
        # a camera's folder against its video (the take converted) is not compared
        cams = [c for c in mine if c in theirs and known(mine[c]) and known(theirs[c])
                and mine[c].split(":", 1)[0] == theirs[c].split(":", 1)[0] and mine[c] != theirs[c]]
        if cams:
            out.append(f"the first frame's images of {', '.join(map(str, cams))}")
    return out


# --------------------------------------------------------------------------- writing


def _write_plain(path: str | os.PathLike[str], data: bytes) -> None:
    Path(path).write_bytes(data)


class SequenceWriter:
    """Create (or add to) a sequence directory; ``sequence.toml`` is written at once.

    Every file goes through a temporary and ``os.replace``, flushed to disk,
    unless ``staged``: then the writer fills a folder that nobody reads yet
    (``staged_sequence``'s), files are written plainly and one ``os.sync``
    before the folder's rename makes them all durable at once.
    """

    def __init__(self, path: str | os.PathLike[str], info: SequenceInfo, *, staged: bool = False) -> None:
        self.root = Path(path)
        self.info = info
        self.staged = staged
        self.write_bytes = _write_plain if staged else atomic_write_bytes
        self.root.mkdir(parents=True, exist_ok=True)
        for cam in info.cameras:
            (self.root / cam).mkdir(exist_ok=True)
        info.write(self.root / SEQUENCE_FILE)

    def __enter__(self) -> "SequenceWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        pass  # every write is complete on return; nothing is buffered

    @property
    def calibration_path(self) -> Path:
        return self.root / CALIBRATION_FILE

    def write_frame(self, camera: str, frame: int, image: np.ndarray) -> Path:
        """Write one frame as PNG.  Silhouettes (bool or any integer mask,
        nonzero = hand) are stored as uint8 0/255; rgb frames are (H, W, 3) BGR uint8."""
        if camera not in self.info.cameras:
            raise ValueError(f"unknown camera {camera!r}; the sequence has {list(self.info.cameras)}")
        if not self.info.has_frame(frame):
            raise ValueError(f"frame {frame} outside the sequence")
        a = np.asarray(image)
        w, h = self.info.image_size
        if self.info.kind == "silhouette":
            if a.shape != (h, w):
                raise ValueError(f"silhouette: expected shape ({h}, {w}), got {a.shape}")
            a = np.where(a != 0, 255, 0).astype(np.uint8)
        else:
            if a.shape != (h, w, 3):
                raise ValueError(f"rgb frame: expected shape ({h}, {w}, 3), got {a.shape}")
            if a.dtype != np.uint8:
                raise ValueError(f"rgb frame: expected dtype uint8, got {a.dtype}")
        ok, buf = cv2.imencode(".png", a)
        if not ok:
            raise RuntimeError(f"OpenCV failed to encode frame {frame} of {camera!r} as PNG")
        path = self.root / camera / f"{int(frame):0{FRAME_DIGITS}d}.png"
        self.write_bytes(path, buf.tobytes())
        return path

    def write_labels(self, labels: Mapping[int, str]) -> Path:
        text = _labels_text(labels)
        path = self.root / LABELS_FILE
        _parse_labels(text, os.fspath(path), self.info)  # refuse to write what we cannot read
        atomic_write_bytes(path, text.encode("utf-8"))
        return path

    def write_keypoints2d(self, keypoints: Keypoints2D) -> Path:
        path = self.root / KEYPOINTS2D_FILE
        Keypoints2D.from_dict(keypoints.to_dict(), path, self.info)
        keypoints.write(path)
        return path

    def write_truth(self, truth: Truth) -> Path:
        path = self.root / TRUTH_FILE
        outside = ~np.isin(truth.frames, self.info.frames)
        if np.any(outside):
            raise ValueError(f"truth frame {int(truth.frames[outside][0])} outside the sequence")
        truth.to_npz(path)
        return path


@contextlib.contextmanager
def staged_sequence(out: str | os.PathLike[str], info: SequenceInfo) -> Iterator[SequenceWriter]:
    """A ``SequenceWriter`` over ``.OUT.partial`` beside ``out``, renamed to
    ``out`` when the block completes: an interrupted writer leaves no
    half-written sequence behind (the partial folder is removed), and the
    frames need no flush each.  ``out`` must not exist or be an empty folder."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: exists and is not an empty folder; choose another")
    tmp = out.parent / f".{out.name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        yield SequenceWriter(tmp, info, staged=True)
        os.sync()  # every file at once, before the rename publishes them
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()
    os.replace(tmp, out)
