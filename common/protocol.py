"""The coordinator <-> render worker wire protocol (docs/distributed.md, "Protocol"), version 1.

A message is one ZeroMQ multipart message: a msgpack header frame, then one raw
frame per array payload (sent zero-copy, decoded with ``np.frombuffer``).  The
header is a map with exactly these keys::

    op        str    wire name of the message type (REGISTER, CONFIGURE, ...)
    v         int    protocol version of the sender
    session   str    session id from CONFIGURE ("" before it)
    frame     int    sequence frame number (-1 where none)
    req       int    request id (EVAL/RESULT; 0 where none)
    attempt   int    0 for the first send of a request, +1 for every re-send
    payloads  list   [dtype name, shape] for each array frame that follows
    body      map    the message's other fields

Nothing is pickled and no msgpack extension is accepted: decoding bounds the
header's size and every msgpack length, allow-lists the dtypes of each message
type, checks every shape against the bytes received and against the message's
own fields, rejects non-finite floats and negative distances.  Any failure raises ``ProtocolError``
with a ``code`` a peer can act on; a peer speaking another version gets
``VersionMismatch``, whose text names both versions.

Two payloads are optional, each announced by a body field, so that messages
without them are byte for byte what they always were: CONFIGURE's
``segmenter`` brings the skin decision tables of the worker's cameras, and
FRAME's ``images = "colour"`` swaps the silhouettes for colour frames that the
worker segments with them.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from .camera import Camera
from .errors import FormatError
from .hand import HandShape
from .pose import NUM_DOF
from .render import ChamferSettings
from .segmentation import BINS as SKIN_BINS, SkinTables

PROTOCOL_VERSION = 1

MAX_HEADER_BYTES = 256 * 1024
MAX_CAMERAS = 64
MAX_POSES = 1 << 16
MAX_IMAGE_SIDE = 8192
MAX_STR = 4096
# msgpack limits of the header: nothing in it is binary, no string is long,
# and the largest array is a camera list or a 3x3 matrix row
MSGPACK_LIMITS = dict(max_bin_len=0, max_ext_len=0, max_str_len=MAX_STR,
                      max_array_len=1024, max_map_len=64)
# REGISTER capability "segmentation": the worker understands CONFIGURE.segmenter
# (64-bin skin tables) and colour FRAMEs; a coordinator sends silhouettes to
# a worker without it
SEGMENTATION_CAPABILITY = "skin64"
# REGISTER capability "beats": asked to by its CONFIGURE (``beats``), a worker
# busy with one message (an EVAL, a FRAME, a CONFIGURE and the kernel compiles
# it brings) for longer than half a heartbeat period sends a PONG with seq
# BEAT_SEQ every period from a thread of its own, so a busy worker is told
# from a hung one
BEATS_CAPABILITY = "busy"
BEAT_SEQ = 0  # a PING's seq starts at 1: a PONG of seq 0 answers none, it beats
HEADER_KEYS = ("op", "v", "session", "frame", "req", "attempt", "payloads", "body")
DTYPES: dict[str, np.dtype] = {"float32": np.dtype(np.float32), "uint8": np.dtype(np.uint8),
                               "bool": np.dtype(np.bool_)}
# the allow-list the other way round: ``dtype.name`` is a Python property that
# costs more than encoding a header, a lookup by dtype does not
_DTYPE_NAMES: dict[np.dtype, str] = {d: name for name, d in DTYPES.items()}
_HEADER_KEY_SET = frozenset(HEADER_KEYS)
_FLOAT32 = DTYPES["float32"]
_UINT32 = np.dtype(np.uint32)
_FLOAT32_MAX_BITS = int(np.array(np.finfo(np.float32).max, np.float32).view(np.uint32))  # 0x7f7fffff


def max_message_bytes(image_size: tuple[int, int], cameras: int, colour: bool = False) -> int:
    """A bound on one frame of any message of a session (ZMQ_MAXMSGSIZE is per frame).

    ``colour``: the session sends colour frames (3 bytes a pixel) and skin
    decision tables (64^3 bytes a camera) to workers that segment them.
    """
    w, h = image_size
    images = cameras * w * h * (3 if colour else 1)
    tables = cameras * SKIN_BINS ** 3 if colour else 0
    return max(MAX_HEADER_BYTES, images, tables, 4 * MAX_POSES * max(NUM_DOF, cameras)) + 1024


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` says why in one word."""

    def __init__(self, code: str, reason: str, op: str | None = None, req: int = 0):
        super().__init__(reason)
        self.code = code
        self.reason = reason
        self.op = op
        self.req = req


class VersionMismatch(ProtocolError):
    def __init__(self, theirs: Any, op: str | None, body: Any):
        super().__init__("version", f"peer speaks protocol version {theirs!r}, this side speaks "
                                    f"version {PROTOCOL_VERSION}; upgrade the older side", op)
        self.theirs = theirs
        self.body = body if isinstance(body, dict) else {}


# --- field checks -----------------------------------------------------------------

_INT_HI = 1 << 62


def _int(d: dict, key: str, lo: int = -(1 << 62), hi: int = 1 << 62) -> int:
    v = d.get(key)
    # msgpack gives exact ints (the common case, one test); bool is an int but not one here
    if (type(v) is not int and (isinstance(v, bool) or not isinstance(v, int))) or not lo <= v <= hi:
        raise ProtocolError("field", f"{key}: expected an integer in [{lo}, {hi}], got {v!r}")
    return v


def printable_problem(value: str) -> str | None:
    """Why ``value`` cannot be shown in a log line as it is (a control or other
    non-printable character: a newline would forge log lines), or None."""
    for i, ch in enumerate(value):
        if not ch.isprintable():
            return f"character {i} is {ch!r}, not printable"
    return None


def shown(value: object, max_len: int = 512) -> str:
    """A peer's text made safe for one log line: non-printable characters escaped, long text cut."""
    text = str(value)
    if len(text) > max_len:
        text = text[:max_len] + "..."
    if printable_problem(text) is None:
        return text
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)


def _float(d: dict, key: str, lo: float = 0.0, hi: float = 1e12) -> float:
    v = d.get(key)
    if (type(v) is not float and (isinstance(v, bool) or not isinstance(v, (int, float)))) \
            or not math.isfinite(v) or not lo <= v <= hi:
        raise ProtocolError("field", f"{key}: expected a finite number in [{lo}, {hi}], got {v!r}")
    return float(v)


def _str(d: dict, key: str, max_len: int = 256) -> str:
    v = d.get(key)
    if not isinstance(v, str) or len(v) > max_len:
        raise ProtocolError("field", f"{key}: expected a string of at most {max_len} characters, got {v!r}")
    return v


_is_str = str.__instancecheck__  # isinstance(k, str), mapped without a generator


def _dict(d: dict, key: str) -> dict:
    v = d.get(key)
    if not isinstance(v, dict) or not all(map(_is_str, v)):
        raise ProtocolError("field", f"{key}: expected a map with string keys, got {type(v).__name__}")
    return v


def _indices(d: dict, key: str) -> tuple[int, ...]:
    v = d.get(key)
    if not isinstance(v, list) or not 1 <= len(v) <= MAX_CAMERAS:
        raise ProtocolError("field", f"{key}: expected a list of 1 to {MAX_CAMERAS} camera indices, got {v!r}")
    # distinct and increasing, each an int in [0, MAX_CAMERAS): one pass
    prev = -1
    for i in v:
        if type(i) is not int or not prev < i < MAX_CAMERAS:
            break
        prev = i
    else:
        return tuple(v)
    for i in v:  # an entry that is not an index in range is named by _int
        _int({key: i}, key, 0, MAX_CAMERAS - 1)
    raise ProtocolError("field", f"{key}: expected distinct camera indices in increasing order, got {v!r}")


_MIN, _MAX, _VDOT = np.minimum.reduce, np.maximum.reduce, np.vdot


def _finite(name: str, a: np.ndarray) -> None:
    if a.dtype.kind != "f" or not a.size:
        return
    # the sum of the squares, one BLAS pass, is finite only where every entry
    # is (a NaN stays NaN, an infinity stays infinite, no square is negative to
    # cancel one): finite, the array is.  Where it is not (or large finite
    # entries overflow it to inf: BLAS sets no floating-point error state, so
    # numpy neither warns nor raises whatever np.errstate says), the least and
    # the greatest entry decide: every entry is finite exactly when both are
    # (both are NaN where any entry is)
    if math.isfinite(_VDOT(a, a)):
        return
    if not (math.isfinite(_MIN(a, axis=None)) and math.isfinite(_MAX(a, axis=None))):
        raise ProtocolError("nonfinite", f"{name}: contains NaN or infinite values")


def _check_array(name: str, a: np.ndarray, dtypes: tuple[str, ...], shape: tuple[int, ...]) -> None:
    if _DTYPE_NAMES.get(a.dtype) not in dtypes:
        raise ProtocolError("dtype", f"{name}: expected dtype {' or '.join(dtypes)}, got {a.dtype.name}")
    if a.shape != shape:
        raise ProtocolError("shape", f"{name}: expected shape {shape}, got {a.shape}")
    _finite(name, a)


def _skin_tables(d: dict, arrays: list[np.ndarray], cameras: list[str]) -> SkinTables:
    """CONFIGURE's ``segmenter`` map and its ``skin_tables`` payload, for the worker's ``cameras``."""
    seg = _dict(d, "segmenter")
    names = seg.get("cameras")
    if names != cameras:
        raise ProtocolError("field", f"segmenter.cameras: expected this worker's cameras {cameras} in order, "
                                     f"got {names!r}")
    _int({"segmenter.bins": seg.get("bins")}, "segmenter.bins", SKIN_BINS, SKIN_BINS)
    median = _int({"segmenter.median": seg.get("median")}, "segmenter.median", 0, 255)
    if median > 1 and median % 2 == 0:
        raise ProtocolError("field", f"segmenter.median: expected 0, 1 or an odd filter size, got {median}")
    (tables,) = arrays
    _check_array("segmenter.skin_tables", tables, ("uint8", "bool"),
                 (len(cameras), SKIN_BINS, SKIN_BINS, SKIN_BINS))
    # a bool frame can carry any byte; nonzero is skin either way
    return SkinTables(tuple(cameras), tables.view(np.uint8) != 0, median)


# --- messages ---------------------------------------------------------------------
# Each message class knows its wire name, the header fields it fills (frame,
# req, attempt), its array payloads (in frame order) and how its body maps to
# fields.  ``from_dict(body, arrays, header)`` validates everything.

@dataclass(slots=True)
class Register:
    """worker -> coordinator: who I am and what I can do."""

    wire_name: ClassVar[str] = "REGISTER"
    arrays: ClassVar[tuple[str, ...]] = ()
    name: str
    device: str
    capabilities: dict[str, Any] = field(default_factory=dict)
    protocol: int = PROTOCOL_VERSION

    def to_dict(self) -> dict:
        return {"name": self.name, "device": self.device, "capabilities": dict(self.capabilities),
                "protocol": self.protocol}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Register":
        caps = _dict(d, "capabilities")
        for k, v in caps.items():
            if not isinstance(v, (str, int, float, bool)) or (isinstance(v, str) and len(v) > 256):
                raise ProtocolError("field", f"capabilities.{k}: expected a short scalar, got {v!r}")
        proto = _int(d, "protocol")
        if proto != header["v"]:
            raise ProtocolError("field", f"protocol: body says {proto}, header says {header['v']}")
        return cls(_str(d, "name"), _str(d, "device"), caps, proto)


@dataclass(slots=True)
class Configure:
    """coordinator -> worker: the session, the model and this worker's share of the rig.

    ``camera_names`` is the whole rig (for logs); ``cameras`` are the calibrations
    of ``camera_indices`` only.  ``particle_slice`` = (k, K): this worker is the
    k-th of K workers splitting the particles of its cameras.  ``segmenter``
    (optional): the skin decision tables of the worker's cameras, which lets
    it take colour FRAMEs; body ``segmenter = {cameras, bins, median}`` and one
    payload ``skin_tables`` (C_w, 64, 64, 64) bool or uint8, nonzero = skin.
    ``beats`` (optional, body ``beats = true``, sent only to a worker whose
    REGISTER has the ``beats`` capability): beat while busy (BEAT_SEQ), from
    this CONFIGURE on.
    """

    wire_name: ClassVar[str] = "CONFIGURE"
    arrays: ClassVar[tuple[str, ...]] = ("skin_tables",)  # only with a segmenter
    session: str
    worker_id: str
    shape: HandShape
    camera_names: list[str]
    camera_indices: tuple[int, ...]
    cameras: list[Camera]
    image_size: tuple[int, int]
    chamfer: ChamferSettings
    particle_slice: tuple[int, int] = (0, 1)
    heartbeat_s: float = 1.0
    segmenter: SkinTables | None = None
    beats: bool = False

    @property
    def skin_tables(self) -> np.ndarray:
        return self.segmenter.tables

    @classmethod
    def payload_names(cls, body: dict) -> tuple[str, ...]:
        return cls.arrays if "segmenter" in body else ()

    def to_dict(self) -> dict:
        d = {"session": self.session, "worker_id": self.worker_id, "shape": self.shape.to_dict(),
             "camera_names": list(self.camera_names), "camera_indices": list(self.camera_indices),
             "cameras": [c.to_dict() for c in self.cameras],
             "image_size": [int(self.image_size[0]), int(self.image_size[1])],
             "chamfer": self.chamfer.to_dict(), "particle_slice": list(self.particle_slice),
             "heartbeat_s": float(self.heartbeat_s)}
        if self.segmenter is not None:
            d["segmenter"] = {"cameras": list(self.segmenter.cameras), "bins": SKIN_BINS,
                              "median": int(self.segmenter.median)}
        if self.beats:
            d["beats"] = True
        return d

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Configure":
        session = _str(d, "session", 64)
        if not session or session != header["session"]:
            raise ProtocolError("field", f"session: body {session!r} and header {header['session']!r} differ")
        names = d.get("camera_names")
        if not isinstance(names, list) or not 1 <= len(names) <= MAX_CAMERAS or \
                not all(isinstance(n, str) and len(n) <= 256 for n in names):
            raise ProtocolError("field", f"camera_names: expected 1 to {MAX_CAMERAS} names, got {names!r}")
        idx = _indices(d, "camera_indices")
        if idx[-1] >= len(names):
            raise ProtocolError("field", f"camera_indices: {list(idx)} beyond the {len(names)} cameras")
        size = d.get("image_size")
        if not isinstance(size, list) or len(size) != 2:
            raise ProtocolError("field", f"image_size: expected [W, H], got {size!r}")
        w, h = (_int({"image_size": v}, "image_size", 1, MAX_IMAGE_SIDE) for v in size)
        raw_cams = d.get("cameras")
        if not isinstance(raw_cams, list) or len(raw_cams) != len(idx):
            raise ProtocolError("field", f"cameras: expected {len(idx)} calibrations, one per camera index")
        ps = d.get("particle_slice")
        if not isinstance(ps, list) or len(ps) != 2:
            raise ProtocolError("field", f"particle_slice: expected [k, K], got {ps!r}")
        k, n = _int({"k": ps[0]}, "k", 0, 1 << 20), _int({"K": ps[1]}, "K", 1, 1 << 20)
        if k >= n:
            raise ProtocolError("field", f"particle_slice: expected k < K, got {ps!r}")
        try:
            shape = HandShape.from_dict(_dict(d, "shape"), "CONFIGURE.shape")
            cams = [Camera.from_dict(c, "CONFIGURE.cameras", names[i]) if isinstance(c, dict) else None
                    for i, c in zip(idx, raw_cams)]
            if any(c is None for c in cams):
                raise ProtocolError("field", "cameras: expected one map per calibration")
            chamfer = ChamferSettings.from_dict(_dict(d, "chamfer"))
        except (FormatError, ValueError, TypeError) as e:
            if isinstance(e, ProtocolError):
                raise
            raise ProtocolError("field", f"CONFIGURE: {e}") from None
        for c in cams:
            if tuple(c.size) != (w, h):
                raise ProtocolError("field", f"cameras: {c.name} has size {c.size}, image_size is {(w, h)}")
        seg = _skin_tables(d, arrays, [names[i] for i in idx]) if "segmenter" in d else None
        beats = d.get("beats", False)
        if type(beats) is not bool:
            raise ProtocolError("field", f"beats: expected true or false, got {beats!r}")
        return cls(session, _str(d, "worker_id", 64), shape, list(names), idx, cams, (w, h), chamfer,
                   (k, n), _float(d, "heartbeat_s", 1e-3, 3600.0), seg, beats)


@dataclass(slots=True)
class Frame:
    """coordinator -> worker: one frame of the worker's cameras.

    Either ``silhouettes`` (C_w, H, W) bool, or ``colour`` (C_w, H, W, 3) BGR
    uint8 frames (body ``images = "colour"``) for a worker whose CONFIGURE
    carried a segmenter: it segments them itself.
    """

    wire_name: ClassVar[str] = "FRAME"
    arrays: ClassVar[tuple[str, ...]] = ("silhouettes", "colour")  # exactly one, as body.images says
    frame: int
    camera_indices: tuple[int, ...]
    silhouettes: np.ndarray | None = None
    colour: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.silhouettes is None) == (self.colour is None):
            raise ValueError("FRAME: give either silhouettes or colour images")

    @classmethod
    def payload_names(cls, body: dict) -> tuple[str, ...]:
        return ("colour",) if body.get("images") == "colour" else ("silhouettes",)

    def to_dict(self) -> dict:
        d: dict = {"camera_indices": list(self.camera_indices)}
        if self.colour is not None:
            d["images"] = "colour"
        return d

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Frame":
        idx = _indices(d, "camera_indices")
        images = d.get("images", "silhouettes")
        if images not in ("silhouettes", "colour"):
            raise ProtocolError("field", f"images: expected 'silhouettes' or 'colour', got {images!r}")
        (a,) = arrays
        if images == "colour":
            if a.ndim != 4 or a.shape[3] != 3:
                raise ProtocolError("shape", f"colour: expected shape ({len(idx)}, H, W, 3), got {a.shape}")
            _check_array("colour", a, ("uint8",), (len(idx),) + a.shape[1:])
            return cls(header["frame"], idx, colour=a)
        if a.ndim != 3:
            raise ProtocolError("shape", f"silhouettes: expected shape ({len(idx)}, H, W), got {a.shape}")
        _check_array("silhouettes", a, ("uint8", "bool"), (len(idx),) + a.shape[1:])
        # a bool frame can carry any byte; nonzero is the hand either way
        return cls(header["frame"], idx, a.view(np.uint8) != 0)


@dataclass(slots=True)
class Eval:
    """coordinator -> worker: render poses (N, 27) in ``camera_indices``.

    ``offset`` is where these poses start in the filter's batch, echoed in the
    RESULT so that a reply can be placed without trusting any other state.
    """

    wire_name: ClassVar[str] = "EVAL"
    arrays: ClassVar[tuple[str, ...]] = ("poses",)
    req: int
    frame: int
    camera_indices: tuple[int, ...]
    offset: int
    poses: np.ndarray
    attempt: int = 0

    def to_dict(self) -> dict:
        return {"camera_indices": list(self.camera_indices), "offset": int(self.offset)}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Eval":
        (poses,) = arrays
        n = poses.shape[0] if poses.ndim == 2 else -1
        if not 1 <= n <= MAX_POSES:
            raise ProtocolError("shape", f"poses: expected shape (N, {NUM_DOF}) with 1 <= N <= {MAX_POSES}, "
                                         f"got {poses.shape}")
        if poses.dtype is not _FLOAT32 or poses.shape[1] != NUM_DOF:  # else _check_array's tests pass
            _check_array("poses", poses, ("float32",), (n, NUM_DOF))
        _finite("poses", poses)
        return cls(header["req"], header["frame"], _indices(d, "camera_indices"),
                   _int(d, "offset", 0, MAX_POSES), poses, header["attempt"])


@dataclass(slots=True)
class Result:
    """worker -> coordinator: distances (len(camera_indices), N) for one EVAL."""

    wire_name: ClassVar[str] = "RESULT"
    arrays: ClassVar[tuple[str, ...]] = ("distances",)
    req: int
    frame: int
    camera_indices: tuple[int, ...]
    offset: int
    distances: np.ndarray
    attempt: int = 0
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"camera_indices": list(self.camera_indices), "offset": int(self.offset),
                "seconds": float(self.seconds)}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Result":
        idx = _indices(d, "camera_indices")
        (dist,) = arrays
        n = dist.shape[1] if dist.ndim == 2 else -1
        if not 1 <= n <= MAX_POSES:
            raise ProtocolError("shape", f"distances: expected shape ({len(idx)}, N), got {dist.shape}")
        if _DTYPE_NAMES.get(dist.dtype) != "float32" or dist.shape[0] != len(idx):
            _check_array("distances", dist, ("float32",), (len(idx), n))
        # finite, and chamfer distances and pixel counts: a negative one is no
        # distance at all.  Both in one integer reduction where they hold with
        # the sign bit clear: read as uint32, a float32 is at most that of the
        # largest finite float exactly when its sign bit is clear and its
        # exponent is not all ones (inf, NaN).  Else (-0.0 is a zero distance
        # too) in two: the least is NaN where any entry is (and -inf, or
        # negative), the greatest +inf where one is
        if _MAX(dist.view(_UINT32), axis=None) > _FLOAT32_MAX_BITS and \
                not (_MIN(dist, axis=None) >= 0.0 and _MAX(dist, axis=None) < math.inf):
            _finite("distances", dist)  # says which of the two is wrong, in this order
            raise ProtocolError("range", f"distances: expected values >= 0, got {float(dist.min()):g}")
        return cls(header["req"], header["frame"], idx, _int(d, "offset", 0, MAX_POSES), dist,
                   header["attempt"], _float(d, "seconds", 0.0, 1e6))


@dataclass(slots=True)
class Ping:
    wire_name: ClassVar[str] = "PING"
    arrays: ClassVar[tuple[str, ...]] = ()
    seq: int

    def to_dict(self) -> dict:
        return {"seq": int(self.seq)}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Ping":
        return cls(_int(d, "seq", 0))


@dataclass(slots=True)
class Pong:
    wire_name: ClassVar[str] = "PONG"
    arrays: ClassVar[tuple[str, ...]] = ()
    seq: int

    def to_dict(self) -> dict:
        return {"seq": int(self.seq)}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Pong":
        return cls(_int(d, "seq", 0))


@dataclass(slots=True)
class Error:
    """Either side: a message was refused.  ``req`` names the request it concerns (0: none)."""

    wire_name: ClassVar[str] = "ERROR"
    arrays: ClassVar[tuple[str, ...]] = ()
    code: str
    reason: str
    req: int = 0

    def to_dict(self) -> dict:
        return {"code": self.code, "reason": self.reason[:MAX_STR]}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Error":
        return cls(_str(d, "code", 64), _str(d, "reason", MAX_STR), header["req"])


@dataclass(slots=True)
class Bye:
    """Either side: leaving now (the coordinator: the session is over)."""

    wire_name: ClassVar[str] = "BYE"
    arrays: ClassVar[tuple[str, ...]] = ()
    reason: str = ""

    def to_dict(self) -> dict:
        return {"reason": self.reason[:MAX_STR]}

    @classmethod
    def from_dict(cls, d: dict, arrays: list[np.ndarray], header: dict) -> "Bye":
        return cls(_str(d, "reason", MAX_STR))


Message = Register | Configure | Frame | Eval | Result | Ping | Pong | Error | Bye
MESSAGES: dict[str, type] = {m.wire_name: m for m in (Register, Configure, Frame, Eval, Result, Ping, Pong,
                                                       Error, Bye)}


# --- encoding ---------------------------------------------------------------------

# each message class's payload_names (None: always its ``arrays``), looked up once:
# a getattr that misses costs an AttributeError raised and caught
_PICKS = {cls: getattr(cls, "payload_names", None) for cls in MESSAGES.values()}


def _payload_names(cls: type, body: dict) -> tuple[str, ...]:
    """The payloads a message of ``cls`` with ``body`` carries, in frame order."""
    pick = _PICKS[cls] if cls in _PICKS else getattr(cls, "payload_names", None)
    return cls.arrays if pick is None else pick(body)


def encode(msg: Message, session: str = "", version: int = PROTOCOL_VERSION) -> list:
    """Frames of ``msg``: the header bytes, then each payload as a contiguous array (zero-copy).

    ``version`` exists so tests can speak another protocol version on purpose.
    """
    body = msg.to_dict()
    names = _payload_names(type(msg), body)
    arrays = [_contiguous(getattr(msg, name)) for name in names]
    payloads = []
    for name, a in zip(names, arrays):
        dtype = _DTYPE_NAMES.get(a.dtype)
        if dtype is None:
            raise ProtocolError("dtype", f"{msg.wire_name}.{name}: dtype {a.dtype.name} is not sendable")
        payloads.append([dtype, list(a.shape)])
    header = {
        "op": msg.wire_name, "v": int(version), "session": session,
        "frame": int(getattr(msg, "frame", -1)), "req": int(getattr(msg, "req", 0)),
        "attempt": int(getattr(msg, "attempt", 0)),
        "payloads": payloads,
        "body": body,
    }
    packed = _packer().pack(header)
    if len(packed) > MAX_HEADER_BYTES:
        raise ProtocolError("oversize", f"{msg.wire_name}: header of {len(packed)} bytes exceeds "
                                        f"{MAX_HEADER_BYTES}")
    return [packed, *arrays]


def _contiguous(a: Any) -> np.ndarray:
    """``np.ascontiguousarray(a)``: ``a`` itself where it is a C-contiguous array already."""
    if type(a) is np.ndarray and a.ndim and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(a)


_PACKERS = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's packer (packb makes one a call; a Packer is not thread-safe)."""
    p = getattr(_PACKERS, "packer", None)
    if p is None:
        p = _PACKERS.packer = msgpack.Packer(use_bin_type=True)
    return p


def _unpack(buf: memoryview) -> Any:
    """unpackb(buf) within MSGPACK_LIMITS, through this thread's Unpacker (unpackb
    builds one a call, its keyword arguments parsed anew): exactly one object
    that uses all of ``buf``, or ProtocolError."""
    up = getattr(_PACKERS, "unpacker", None)
    if up is None:
        up = _PACKERS.unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, use_list=True,
                                                  max_buffer_size=MAX_HEADER_BYTES, **MSGPACK_LIMITS)
    start = up.tell()
    try:
        up.feed(buf)
        obj = up.unpack()
        if up.tell() - start != len(buf):
            raise msgpack.ExtraData(obj, bytes(buf[up.tell() - start:]))
        return obj
    except (msgpack.UnpackException, ValueError, TypeError) as e:
        _PACKERS.unpacker = None  # what is left in its buffer belongs to no message
        if isinstance(e, msgpack.OutOfData):
            e = ValueError("incomplete input")
        raise ProtocolError("garbage", f"header is not a valid msgpack message within the limits: "
                                       f"{type(e).__name__}: {e}") from None


def _buffer(frame: Any) -> memoryview:
    # zmq.Frame (recv copy=False) exposes .buffer; bytes and arrays are buffers themselves
    if type(frame) is not bytes and type(frame) is not memoryview:
        frame = getattr(frame, "buffer", frame)
    m = memoryview(frame)
    return m if m.ndim == 1 and m.format == "B" else m.cast("B")


def decode_header(frame: Any) -> dict:
    """The validated header map of a message's first frame."""
    buf = _buffer(frame)
    if len(buf) > MAX_HEADER_BYTES:
        raise ProtocolError("oversize", f"header of {len(buf)} bytes exceeds the limit of {MAX_HEADER_BYTES}")
    header = _unpack(buf)
    if not isinstance(header, dict):
        raise ProtocolError("garbage", f"header: expected a map, got {type(header).__name__}")
    op = header.get("op") if isinstance(header.get("op"), str) else None
    if "v" in header and header["v"] != PROTOCOL_VERSION:
        raise VersionMismatch(header["v"], op, header.get("body"))
    if header.keys() != _HEADER_KEY_SET:
        raise ProtocolError("header", f"header: expected keys {list(HEADER_KEYS)}, got {sorted(header)}", op)
    if op not in MESSAGES:
        raise ProtocolError("op", f"unknown op {header['op']!r}; expected one of {sorted(MESSAGES)}")
    # each field as the checks below want it, tested inline (msgpack gives exact
    # ints, strs and dicts); the checks themselves run only to name what is wrong
    req, session, frame, attempt, body = (header["req"], header["session"], header["frame"],
                                          header["attempt"], header["body"])
    if not (type(req) is int and 0 <= req <= _INT_HI and type(session) is str and len(session) <= 64
            and type(frame) is int and -1 <= frame <= _INT_HI and type(attempt) is int and 0 <= attempt <= 1 << 20
            and type(body) is dict and all(map(_is_str, body))):
        _int(header, "req", 0)
        _str(header, "session", 64)
        _int(header, "frame", -1)
        _int(header, "attempt", 0, 1 << 20)
        _dict(header, "body")
    return header


def _sizes(shape: list) -> bool:
    """Every entry an int (not a bool) in [0, 2^30]: msgpack gives lists and exact ints."""
    for v in shape:
        if type(v) is not int or not 0 <= v <= 1 << 30:
            return False
    return True


def decode(frames: list) -> tuple[str, Message]:
    """(session, message) from the frames of one multipart message, fully validated."""
    if not frames:
        raise ProtocolError("truncated", "empty message")
    header = decode_header(frames[0])
    op, req = header["op"], header["req"]
    cls = MESSAGES[op]
    names = _payload_names(cls, header["body"])
    specs = header["payloads"]
    if not isinstance(specs, list) or len(specs) != len(names):
        raise ProtocolError("payloads", f"{op}: expected {len(names)} payload descriptions, got {specs!r}",
                            op, req)
    if len(frames) - 1 != len(specs):
        raise ProtocolError("truncated", f"{op}: header announces {len(specs)} payload frame(s), "
                                         f"{len(frames) - 1} arrived", op, req)
    arrays = []
    for name, spec, frame in zip(names, specs, frames[1:]):
        if not (type(spec) is list and len(spec) == 2 and type(spec[0]) is str
                and type(spec[1]) is list and len(spec[1]) <= 4 and _sizes(spec[1])):
            raise ProtocolError("payloads", f"{op}.{name}: expected [dtype, shape], got {spec!r}", op, req)
        dtype = DTYPES.get(spec[0])
        if dtype is None:
            raise ProtocolError("dtype", f"{op}.{name}: dtype {spec[0]!r} is not allowed; "
                                         f"allowed: {sorted(DTYPES)}", op, req)
        buf = _buffer(frame)
        expected = math.prod(spec[1]) * dtype.itemsize
        if len(buf) != expected:
            raise ProtocolError("length", f"{op}.{name}: shape {tuple(spec[1])} of {spec[0]} needs {expected} "
                                          f"bytes, the frame has {len(buf)}", op, req)
        arrays.append(np.frombuffer(buf, dtype=dtype).reshape(spec[1]))
    try:
        msg = cls.from_dict(header["body"], arrays, header)
    except ProtocolError as e:
        e.op, e.req = op, req
        e.args = (f"{op}: {e.reason}",)
        e.reason = f"{op}: {e.reason}"
        raise
    except Exception as e:  # a body that trips a model class's own parser is still just a bad message
        raise ProtocolError("field", f"{op}: {type(e).__name__}: {e}", op, req) from None
    return header["session"], msg
