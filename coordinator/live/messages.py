"""The live wire formats (docs/live.md), version 1: camera frames in, poses out.

A camera-frame message is two ZeroMQ frames: a msgpack map (the header), then
the image as raw bytes in C order, whose ``shape`` and ``dtype`` the header
gives.  A pose message and the end-of-stream messages are one msgpack map.
Every map carries ``v`` (the schema version) and ``type``.  Decoding bounds
every length, checks every field's type and the image's size against its
shape, and raises ``MessageError`` (one line naming the field) on anything
else, so that a receiver can count a bad message and go on.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import msgpack
import numpy as np

SCHEMA_VERSION = 1
FRAME, END, POSE = "frame", "end", "pose"
MAX_HEADER_BYTES = 64 * 1024
MAX_SIDE = 8192
MAX_NAME = 256
LIMITS = dict(max_bin_len=0, max_ext_len=0, max_str_len=MAX_NAME, max_array_len=1024, max_map_len=64)
# what an image may be: a silhouette (bool, or uint8 with non-zero for the hand)
# of shape (H, W), or a colour frame (uint8 BGR) of shape (H, W, 3)
DTYPES = {"bool": np.bool_, "uint8": np.uint8}


class MessageError(ValueError):
    """A message that does not follow docs/live.md; the text names the field."""


@dataclass
class CameraFrame:
    """One camera's image of one frame."""

    camera: str
    frame: int
    t_capture: float  # seconds since the epoch, the sender's clock
    image: np.ndarray  # (H, W) silhouette (bool or uint8) or (H, W, 3) uint8 BGR colour
    t_received: float = math.nan  # time.perf_counter() when it arrived here

    @property
    def colour(self) -> bool:
        return self.image.ndim == 3

    def silhouette(self) -> np.ndarray:
        """The (H, W) bool silhouette of a silhouette image."""
        return self.image if self.image.dtype == np.bool_ else self.image > 127


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _unpack(data: bytes, what: str) -> dict:
    if len(data) > MAX_HEADER_BYTES:
        raise MessageError(f"{what}: {len(data)} bytes, more than {MAX_HEADER_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, **LIMITS)
    except Exception as e:  # msgpack raises several types, ValueError among them
        raise MessageError(f"{what}: not msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"{what}: expected a map, got {type(obj).__name__}")
    v = obj.get("v")
    if v != SCHEMA_VERSION:
        raise MessageError(f"{what}: v: expected schema version {SCHEMA_VERSION}, got {v!r}")
    return obj


def _field(obj: dict, name: str, kind, what: str):
    if name not in obj:
        raise MessageError(f"{what}: missing field {name!r}")
    value = obj[name]
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "float": isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value),
        "str": isinstance(value, str) and 0 < len(value),
        "list": isinstance(value, list),
    }[kind]
    if not ok:
        raise MessageError(f"{what}: field {name!r}: expected {kind}, got {value!r:.60}")
    return value


# --- camera frames ------------------------------------------------------------------

def encode_frame(cf: CameraFrame) -> list[bytes]:
    """The two ZeroMQ frames of a camera-frame message."""
    image = np.ascontiguousarray(cf.image)
    name = image.dtype.name
    if name not in DTYPES:
        raise ValueError(f"camera {cf.camera}: image dtype {name}; expected one of {sorted(DTYPES)}")
    header = {"v": SCHEMA_VERSION, "type": FRAME, "camera": cf.camera, "frame": int(cf.frame),
              "t_capture": float(cf.t_capture), "shape": list(image.shape), "dtype": name}
    return [_pack(header), image.tobytes()]


def decode_message(parts: list[bytes]) -> dict:
    """A received message as its header map (a camera frame's image under
    ``"image"``); MessageError on anything that is not one of docs/live.md's."""
    if not parts:
        raise MessageError("message: empty")
    obj = _unpack(parts[0], "message")
    kind = obj.get("type")
    if kind == FRAME:
        return _decode_frame(obj, parts)
    if len(parts) != 1:
        raise MessageError(f"{kind} message: expected 1 ZeroMQ frame, got {len(parts)}")
    if kind == END:
        what = "end message"
        _field(obj, "camera", "str", what)
        _field(obj, "sent", "int", what)
        _field(obj, "dropped", "int", what)
        return obj
    if kind == POSE:
        return obj
    raise MessageError(f"message: type: expected {FRAME!r}, {END!r} or {POSE!r}, got {kind!r:.40}")


def _decode_frame(obj: dict, parts: list[bytes]) -> dict:
    what = "frame message"
    camera = _field(obj, "camera", "str", what)
    what = f"frame message of camera {camera!r}"
    _field(obj, "frame", "int", what)
    _field(obj, "t_capture", "float", what)
    shape = _field(obj, "shape", "list", what)
    dtype = _field(obj, "dtype", "str", what)
    if dtype not in DTYPES:
        raise MessageError(f"{what}: dtype: expected one of {sorted(DTYPES)}, got {dtype!r}")
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)) or \
            not all(isinstance(n, int) and not isinstance(n, bool) and 0 < n <= MAX_SIDE for n in shape[:2]):
        raise MessageError(f"{what}: shape: expected [H, W] or [H, W, 3] with sides 1..{MAX_SIDE}, got {shape}")
    if len(shape) == 3 and dtype != "uint8":
        raise MessageError(f"{what}: a colour frame is uint8, got {dtype}")
    if len(parts) != 2:
        raise MessageError(f"{what}: expected 2 ZeroMQ frames (header, image), got {len(parts)}")
    expected = int(np.prod(shape))
    if len(parts[1]) != expected:
        raise MessageError(f"{what}: image: {len(parts[1])} bytes, shape {shape} {dtype} needs {expected}")
    image = np.frombuffer(parts[1], dtype=DTYPES[dtype]).reshape(shape)
    if dtype == "bool" and image.view(np.uint8).max(initial=0) > 1:
        raise MessageError(f"{what}: image: bool bytes other than 0 and 1")
    obj["image"] = image
    return obj


def frame_of(obj: dict) -> CameraFrame:
    """The CameraFrame of a decoded camera-frame message."""
    return CameraFrame(obj["camera"], int(obj["frame"]), float(obj["t_capture"]), obj["image"],
                       time.perf_counter())


def encode_end(camera: str, sent: int, dropped: int) -> list[bytes]:
    """A publisher's end of stream: the camera-frames of ``camera`` it sent and dropped."""
    return [_pack({"v": SCHEMA_VERSION, "type": END, "camera": camera, "sent": int(sent),
                   "dropped": int(dropped)})]


# --- poses --------------------------------------------------------------------------

def encode_pose(msg: dict) -> bytes:
    """A pose (or the live session's end) message: ``msg`` with ``v`` added."""
    return _pack({"v": SCHEMA_VERSION, **msg})


def decode_pose(data: bytes) -> dict:
    """A pose or end message from ``phalanx live``'s PUB socket (MessageError otherwise)."""
    obj = _unpack(data, "pose message")
    if obj.get("type") not in (POSE, END):
        raise MessageError(f"pose message: type: expected {POSE!r} or {END!r}, got {obj.get('type')!r:.40}")
    return obj
