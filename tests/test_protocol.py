"""The wire protocol: every message round-trips, every malformed message is refused clearly."""
from __future__ import annotations

import warnings

import msgpack
import numpy as np
import pytest
import zmq

from common.camera import Camera
from common.hand import HandShape
from common.protocol import (
    MAX_HEADER_BYTES,
    PROTOCOL_VERSION,
    Bye,
    Configure,
    Error,
    Eval,
    Frame,
    Ping,
    Pong,
    ProtocolError,
    Register,
    Result,
    VersionMismatch,
    decode,
    encode,
)
from common.render import ChamferSettings
from common.segmentation import BINS, SkinTables

pytestmark = pytest.mark.timeout(60)
SESSION = "0123456789abcdef"


def _configure(segmenter: bool = False) -> Configure:
    cams = [Camera.look_at(f"cam_{i}", (48, 40), 50.0, [60.0 * i, 0, -80], [0, 0, 0]) for i in range(3)]
    tables = SkinTables(("cam_0", "cam_2"), np.random.default_rng(5).random((2, BINS, BINS, BINS)) > 0.9, 3) \
        if segmenter else None
    return Configure(SESSION, "w1", HandShape.default(), [c.name for c in cams], (0, 2), [cams[0], cams[2]],
                     (48, 40), ChamferSettings(metric="half_camera", w1=2.0), (1, 2), 0.5, tables)


def _colour_frame() -> Frame:
    return Frame(12, (0, 2), colour=np.random.default_rng(6).integers(0, 256, (2, 40, 48, 3), dtype=np.uint8))


def _messages() -> list:
    rng = np.random.default_rng(0)
    return [
        Register("w1", "cuda:1", {"warp": "1.19.0", "pid": 7, "gpu": True}),
        _configure(),
        _configure(segmenter=True),
        Frame(12, (0, 2), rng.random((2, 40, 48)) > 0.5),
        _colour_frame(),
        Eval(41, 12, (0, 2), 16, rng.normal(size=(8, 27)).astype(np.float32), attempt=1),
        Result(41, 12, (0, 2), 16, rng.random((2, 8)).astype(np.float32), attempt=1, seconds=0.25),
        Ping(3), Pong(3), Error("state", "EVAL before CONFIGURE", 41), Bye("done"),
    ]


def _wire(frames: list) -> list[bytes]:
    """What a peer receives: plain bytes per frame."""
    return [bytes(memoryview(f).cast("B")) if not isinstance(f, bytes) else f for f in frames]


def _same(a, b) -> None:
    assert type(a) is type(b)
    for name in a.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype or (x.dtype == bool and y.dtype == bool)
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, HandShape):
            assert x.to_dict() == y.to_dict()
        elif isinstance(x, list) and x and isinstance(x[0], Camera):
            assert [c.to_dict() for c in x] == [c.to_dict() for c in y]
        elif isinstance(x, SkinTables):
            assert (x.cameras, x.median) == (y.cameras, y.median) and y.tables.dtype == bool
            np.testing.assert_array_equal(x.tables, y.tables)
        else:
            assert x == y, name


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: m.wire_name)
def test_round_trip(msg):
    session, back = decode(_wire(encode(msg, SESSION)))
    assert session == SESSION
    _same(msg, back)
    assert type(msg).from_dict is not None and msg.to_dict() == back.to_dict()


@pytest.mark.parametrize("msg", [
    Eval(9, 3, (1,), 0, np.arange(100 * 27, dtype=np.float32).reshape(100, 27)),
    _configure(segmenter=True),
    _colour_frame(),
], ids=["EVAL", "CONFIGURE+segmenter", "FRAME+colour"])
def test_round_trip_over_a_real_socket_pair_zero_copy(msg):
    ctx = zmq.Context()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    try:
        port = a.bind_to_random_port("tcp://127.0.0.1")
        b.connect(f"tcp://127.0.0.1:{port}")
        a.send_multipart(encode(msg, SESSION), copy=False)
        assert b.poll(5000)
        _, back = decode(b.recv_multipart(copy=False))
        _same(msg, back)
    finally:
        a.close(0)
        b.close(0)
        ctx.term()


def _header(frames) -> dict:
    return msgpack.unpackb(frames[0], raw=False)


def _with_header(frames, **changes) -> list:
    h = _header(frames)
    h.update(changes)
    return [msgpack.packb(h), *frames[1:]]


def _eval_frames() -> list[bytes]:
    return _wire(encode(Eval(5, 2, (0,), 0, np.zeros((4, 27), np.float32)), SESSION))


def test_other_protocol_version_is_refused_naming_both():
    frames = _wire(encode(Register("w", "cpu", {}, protocol=PROTOCOL_VERSION + 1), version=PROTOCOL_VERSION + 1))
    with pytest.raises(VersionMismatch) as e:
        decode(frames)
    text = str(e.value)
    assert f"version {PROTOCOL_VERSION + 1}" in text and f"version {PROTOCOL_VERSION}" in text
    assert e.value.code == "version" and e.value.op == "REGISTER"


def test_register_body_version_must_match_header():
    h = _header(_wire(encode(Register("w", "cpu", {}))))
    h["body"]["protocol"] = 99
    with pytest.raises(ProtocolError, match="protocol"):
        decode([msgpack.packb(h)])


@pytest.mark.parametrize("frames, match", [
    ([b"\xc1\xff\x00garbage"], "not a valid msgpack"),
    ([msgpack.packb([1, 2, 3])], "expected a map"),
    ([], "empty message"),
    ([b"\x81\xa2op"], "not a valid msgpack"),  # a truncated map
])
def test_garbage_is_refused(frames, match):
    with pytest.raises(ProtocolError, match=match):
        decode(frames)


def test_a_refused_header_leaves_the_next_message_whole():
    """Headers are read by one reused unpacker a thread: what a bad header left
    behind (a truncated map, bytes after the map) must not reach the next one."""
    good = encode(Eval(7, 2, (0, 1), 3, np.ones((4, 27), np.float32)), "s")
    for bad, match in ((good[0][:-3], "not a valid msgpack"), (good[0] + b"\x01", "not a valid msgpack"),
                       (b"\xc1", "not a valid msgpack"), (msgpack.packb("x" * 5000), "not a valid msgpack")):
        with pytest.raises(ProtocolError, match=match):
            decode([bad, *good[1:]])
        session, msg = decode(good)
        assert session == "s" and msg.req == 7 and msg.offset == 3 and msg.poses.shape == (4, 27)


def test_oversize_header_is_refused():
    big = msgpack.packb({"op": "PING", "pad": "x" * 10}) + b"\x00" * MAX_HEADER_BYTES
    with pytest.raises(ProtocolError, match="exceeds the limit") as e:
        decode([big])
    assert e.value.code == "oversize"


def test_msgpack_limits_bound_lengths():
    # a long string inside an otherwise small header
    frames = _eval_frames()
    h = _header(frames)
    h["session"] = "s" * 5000
    with pytest.raises(ProtocolError, match="msgpack"):
        decode([msgpack.packb(h), frames[1]])
    # binary data has no place in a header
    h = _header(frames)
    h["body"]["offset"] = b"\x00" * 4
    with pytest.raises(ProtocolError, match="msgpack"):
        decode([msgpack.packb(h, use_bin_type=True), frames[1]])


def test_bad_dtype_is_refused():
    frames = _eval_frames()
    with pytest.raises(ProtocolError, match="not allowed") as e:
        decode(_with_header(frames, payloads=[["object", [4, 27]]]))
    assert e.value.code == "dtype"
    # an allowed dtype, but not the one EVAL takes
    u8 = np.zeros((4, 27), np.uint8).tobytes()
    with pytest.raises(ProtocolError, match="expected dtype float32"):
        decode([_with_header(frames, payloads=[["uint8", [4, 27]]])[0], u8])


def test_shape_and_length_mismatch_is_refused():
    frames = _eval_frames()
    with pytest.raises(ProtocolError, match="needs 432 bytes, the frame has 400") as e:
        decode([frames[0], frames[1][:400]])
    assert e.value.code == "length"
    with pytest.raises(ProtocolError, match=r"expected shape \(4, 27\), got \(4, 26\)"):
        decode([_with_header(frames, payloads=[["float32", [4, 26]]])[0], frames[1][: 4 * 26 * 4]])
    res = _wire(encode(Result(5, 2, (0, 1), 0, np.zeros((2, 3), np.float32)), SESSION))
    with pytest.raises(ProtocolError, match=r"expected shape \(2, 6\), got \(1, 6\)"):
        decode([_with_header(res, payloads=[["float32", [1, 6]]])[0], res[1]])


def test_nonfinite_payload_is_refused():
    poses = np.zeros((2, 27), np.float32)
    poses[1, 3] = np.nan
    with pytest.raises(ProtocolError, match="NaN") as e:
        decode(_wire(encode(Eval(1, 0, (0,), 0, poses), SESSION)))
    assert e.value.code == "nonfinite" and e.value.req == 1


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [(0, 0), (511, 13), (1023, 26)])
def test_each_nonfinite_value_anywhere_is_refused(bad, where):
    poses = np.random.default_rng(3).uniform(-30, 30, (1024, 27)).astype(np.float32)
    poses[where] = bad
    with pytest.raises(ProtocolError, match="EVAL: poses: contains NaN or infinite values") as e:
        decode(_wire(encode(Eval(1, 0, (0,), 0, poses), SESSION)))
    assert e.value.code == "nonfinite"
    d = np.zeros((5, 1024), np.float32)
    d[where[0] % 5, where[0]] = bad
    with pytest.raises(ProtocolError, match="RESULT: distances: contains NaN or infinite values") as e:
        decode(_wire(encode(Result(4, 2, tuple(range(5)), 0, d), SESSION)))
    assert e.value.code == "nonfinite"


@pytest.mark.parametrize("raising", [False, True])
def test_large_finite_payloads_are_accepted(raising):
    # finite, but their squares overflow float32: whatever numpy's error state
    # and the warning filters say, such entries are still accepted
    poses = np.full((4, 27), -3e38, np.float32)
    poses[::2] = 3.4e38
    d = np.full((2, 3), np.finfo(np.float32).max, np.float32)
    with warnings.catch_warnings(), np.errstate(all="raise" if raising else "ignore"):
        warnings.simplefilter("error" if raising else "ignore")
        assert np.array_equal(decode(_wire(encode(Eval(1, 0, (0,), 0, poses), SESSION)))[1].poses, poses)
        assert np.array_equal(decode(_wire(encode(Result(4, 2, (0, 1), 0, d), SESSION)))[1].distances, d)


def test_negative_distances_are_refused():
    d = np.zeros((2, 3), np.float32)
    d[1, 2] = -0.5
    with pytest.raises(ProtocolError, match=r"RESULT: distances: expected values >= 0, got -0.5") as e:
        decode(_wire(encode(Result(4, 2, (0, 1), 0, d), SESSION)))
    assert e.value.code == "range" and e.value.req == 4 and e.value.op == "RESULT"
    d[1, 2] = -0.0  # a zero distance, whatever its sign bit
    assert decode(_wire(encode(Result(4, 2, (0, 1), 0, d), SESSION)))[1].distances.min() == 0


@pytest.mark.parametrize("value, code", [
    (0.0, None), (-0.0, None), (1e-45, None), (float(np.finfo(np.float32).max), None),
    (-1e-45, "range"), (-float(np.finfo(np.float32).max), "range"), (-np.inf, "nonfinite"),
    (np.inf, "nonfinite"), (np.nan, "nonfinite"), (-np.nan, "nonfinite"),
])
def test_distances_at_the_edges_of_the_range(value, code):
    # each value beside ordinary distances, first, in the middle and last
    for where in (0, 2500, 5119):
        d = np.random.default_rng(where).uniform(0, 40, (5, 1024)).astype(np.float32)
        d.reshape(-1)[where] = value
        frames = _wire(encode(Result(4, 2, tuple(range(5)), 0, d), SESSION))
        if code is None:
            assert np.array_equal(decode(frames)[1].distances, d)
        else:
            with pytest.raises(ProtocolError) as e:
                decode(frames)
            assert e.value.code == code


def test_truncated_multipart_is_refused():
    frames = _wire(encode(Frame(3, (0,), np.ones((1, 8, 8), bool)), SESSION))
    with pytest.raises(ProtocolError, match="announces 1 payload frame") as e:
        decode(frames[:1])
    assert e.value.code == "truncated"
    with pytest.raises(ProtocolError, match="announces 1 payload frame"):
        decode(frames + [b"extra"])


@pytest.mark.parametrize("change, match", [
    ({"op": "LAUNCH_MISSILES"}, "unknown op"),
    ({"req": -4}, "req"),
    ({"attempt": "two"}, "attempt"),
    ({"extra": 1}, "expected keys"),
])
def test_bad_header_fields_are_refused(change, match):
    with pytest.raises(ProtocolError, match=match):
        decode(_with_header(_eval_frames(), **change))


def test_bad_bodies_are_refused():
    frames = _eval_frames()
    h = _header(frames)
    h["body"]["camera_indices"] = [2, 1]
    with pytest.raises(ProtocolError, match="increasing order"):
        decode([msgpack.packb(h), frames[1]])
    cfg = _header(_wire(encode(_configure(), SESSION)))
    cfg["body"]["cameras"][0]["matrix"] = [[1, 0], [0, 1]]
    with pytest.raises(ProtocolError, match="matrix"):
        decode([msgpack.packb(cfg)])
    cfg = _header(_wire(encode(_configure(), SESSION)))
    cfg["body"]["cameras"][0]["rotation"][0] = -3.2e154  # finite, but no rotation: the worker could not use it
    with pytest.raises(ProtocolError, match="rotation"):
        decode([msgpack.packb(cfg)])
    cfg = _header(_wire(encode(_configure(), SESSION)))
    cfg["body"]["chamfer"]["metric"] = "psnr"
    with pytest.raises(ProtocolError, match="metric"):
        decode([msgpack.packb(cfg)])
    cfg = _header(_wire(encode(_configure(), SESSION)))
    cfg["session"] = "another"
    with pytest.raises(ProtocolError, match="session"):
        decode([msgpack.packb(cfg)])


def test_bool_silhouettes_are_normalised():
    frames = _wire(encode(Frame(3, (0,), np.zeros((1, 2, 2), bool)), SESSION))
    _, msg = decode([frames[0], bytes([0, 7, 255, 1])])
    assert msg.silhouettes.dtype == bool
    np.testing.assert_array_equal(msg.silhouettes.view(np.uint8).ravel(), [0, 1, 1, 1])


def test_optional_payloads_leave_the_old_messages_as_they_were():
    """A CONFIGURE without segmenter and a silhouette FRAME encode as before the optional payloads."""
    cfg = _header(_wire(encode(_configure(), SESSION)))
    assert "segmenter" not in cfg["body"] and cfg["payloads"] == []
    frame = _header(_wire(encode(Frame(3, (0,), np.ones((1, 8, 8), bool)), SESSION)))
    assert frame["body"] == {"camera_indices": [0]} and frame["payloads"] == [["bool", [1, 8, 8]]]
    seg = _wire(encode(_configure(segmenter=True), SESSION))
    h = _header(seg)
    assert h["body"]["segmenter"] == {"cameras": ["cam_0", "cam_2"], "bins": BINS, "median": 3}
    assert h["payloads"] == [["bool", [2, BINS, BINS, BINS]]]
    with pytest.raises(ValueError, match="either silhouettes or colour"):
        Frame(3, (0,))


def test_configure_asks_for_beats_only_when_it_says_so():
    """CONFIGURE's optional ``beats``: absent unless asked for (so the message is
    what it was), true when asked for, and anything but a bool refused."""
    import dataclasses

    assert "beats" not in _header(_wire(encode(_configure(), SESSION)))["body"]
    asked = _wire(encode(dataclasses.replace(_configure(), beats=True), SESSION))
    assert _header(asked)["body"]["beats"] is True
    assert decode(asked)[1].beats is True and decode(_wire(encode(_configure(), SESSION)))[1].beats is False
    h = _header(asked)
    h["body"]["beats"] = 1
    with pytest.raises(ProtocolError, match="beats: expected true or false"):
        decode([msgpack.packb(h)])


def _tables_frames(dtype: str, shape: list[int]) -> list[bytes]:
    """A CONFIGURE with a segmenter whose tables are announced (and sent) as ``dtype``/``shape``."""
    frames = _wire(encode(_configure(segmenter=True), SESSION))
    data = np.zeros(shape, np.dtype(dtype)).tobytes()
    return [_with_header(frames, payloads=[[dtype, shape]])[0], data]


@pytest.mark.parametrize("frames, code, match", [
    (lambda: _tables_frames("float32", [2, BINS, BINS, BINS]), "dtype",
     r"CONFIGURE: segmenter.skin_tables: expected dtype uint8 or bool, got float32"),
    (lambda: _tables_frames("uint8", [2, BINS // 2, BINS, BINS]), "shape",
     r"segmenter.skin_tables: expected shape \(2, 64, 64, 64\), got \(2, 32, 64, 64\)"),
    (lambda: _tables_frames("uint8", [3, BINS, BINS, BINS]), "shape", r"segmenter.skin_tables: expected shape"),
    (lambda: _tables_frames("object", [2, BINS, BINS, BINS]), "dtype", r"skin_tables: dtype 'object' is not allowed"),
    (lambda: _with_header(_wire(encode(_configure(segmenter=True), SESSION)), payloads=[])[:1], "payloads",
     r"CONFIGURE: expected 1 payload descriptions"),
    (lambda: _wire(encode(_configure(segmenter=True), SESSION))[:1], "truncated",
     r"CONFIGURE: header announces 1 payload frame\(s\), 0 arrived"),
    (lambda: [_wire(encode(_configure(), SESSION))[0], b"\x01" * BINS ** 3], "truncated",
     r"CONFIGURE: header announces 0 payload frame\(s\), 1 arrived"),
])
def test_bad_skin_tables_are_refused_naming_the_field(frames, code, match):
    with pytest.raises(ProtocolError, match=match) as e:
        decode(frames())
    assert e.value.code == code and e.value.op == "CONFIGURE"


@pytest.mark.parametrize("change, match", [
    ({"cameras": ["cam_0", "cam_1"]}, r"segmenter.cameras: expected this worker's cameras \['cam_0', 'cam_2'\]"),
    ({"cameras": ["cam_2", "cam_0"]}, r"segmenter.cameras"),
    ({"bins": 32}, r"segmenter.bins: expected an integer in \[64, 64\]"),
    ({"median": 4}, r"segmenter.median: expected 0, 1 or an odd filter size"),
    ({"median": -1}, r"segmenter.median"),
])
def test_bad_segmenter_bodies_are_refused_naming_the_field(change, match):
    frames = _wire(encode(_configure(segmenter=True), SESSION))
    h = _header(frames)
    h["body"]["segmenter"].update(change)
    with pytest.raises(ProtocolError, match=match) as e:
        decode([msgpack.packb(h), frames[1]])
    assert e.value.code == "field"
    h["body"]["segmenter"] = "skin"
    with pytest.raises(ProtocolError, match="segmenter: expected a map"):
        decode([msgpack.packb(h), frames[1]])


@pytest.mark.parametrize("dtype, shape, code, match", [
    ("uint8", [2, 40, 48, 4], "shape", r"colour: expected shape \(2, H, W, 3\), got \(2, 40, 48, 4\)"),
    ("uint8", [2, 40, 48], "shape", r"colour: expected shape \(2, H, W, 3\)"),
    ("uint8", [1, 40, 48, 3], "shape", r"colour: expected shape \(2, 40, 48, 3\), got \(1, 40, 48, 3\)"),
    ("bool", [2, 40, 48, 3], "dtype", r"colour: expected dtype uint8, got bool"),
    ("float32", [2, 40, 48, 3], "dtype", r"colour: expected dtype uint8, got float32"),
])
def test_bad_colour_frames_are_refused_naming_the_field(dtype, shape, code, match):
    frames = _wire(encode(_colour_frame(), SESSION))
    with pytest.raises(ProtocolError, match=match) as e:
        decode([_with_header(frames, payloads=[[dtype, shape]])[0], np.zeros(shape, np.dtype(dtype)).tobytes()])
    assert e.value.code == code and e.value.op == "FRAME"


def test_frame_images_must_be_known():
    frames = _wire(encode(_colour_frame(), SESSION))
    h = _header(frames)
    h["body"]["images"] = "depth"
    with pytest.raises(ProtocolError, match="images: expected 'silhouettes' or 'colour', got 'depth'"):
        decode([msgpack.packb(h), frames[1]])
