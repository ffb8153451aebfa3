"""Property tests of every decoder that reads the network: whatever arrives,
the worker protocol's ``decode`` and live's ``decode_message`` / ``decode_pose``
return a valid message or raise their own error type, nothing else."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.protocol import ProtocolError, decode, encode
from coordinator.live.messages import MessageError, decode_message, decode_pose
from test_protocol import SESSION, _messages, _wire

FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VALID = [_wire(encode(m, SESSION)) for m in _messages()]

# values msgpack can carry, nested a little: what a hostile peer can put in a field
values = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats(allow_nan=True)
                      | st.text(max_size=20) | st.binary(max_size=20),
                      lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                 max_size=4),
                      max_leaves=12)


def _decodes_or_refuses(frames) -> None:
    try:
        decode(frames)
    except ProtocolError:
        pass


@FUZZ
@given(st.lists(st.binary(max_size=300), min_size=0, max_size=4))
def test_random_frames_are_refused_cleanly(frames):
    _decodes_or_refuses(frames)


@FUZZ
@given(st.sampled_from(range(len(VALID))), st.data())
def test_any_field_of_a_valid_header_changed_is_refused_cleanly(which, data):
    frames = list(VALID[which])
    header = msgpack.unpackb(frames[0], raw=False)
    target = header["body"] if header["body"] and data.draw(st.booleans()) else header
    key = data.draw(st.sampled_from(sorted(target)))
    if data.draw(st.booleans()):
        target[key] = data.draw(values)
    else:
        del target[key]
    frames[0] = msgpack.packb(header, use_bin_type=True)
    _decodes_or_refuses(frames)


@FUZZ
@given(st.sampled_from(range(len(VALID))), st.data())
def test_payload_frames_cut_or_grown_are_refused_cleanly(which, data):
    frames = list(VALID[which])
    if len(frames) < 2:
        frames.append(data.draw(st.binary(max_size=64)))
    else:
        i = data.draw(st.integers(1, len(frames) - 1))
        cut = data.draw(st.integers(0, len(frames[i])))
        frames[i] = frames[i][:cut] + data.draw(st.binary(max_size=16))
    _decodes_or_refuses(frames)


@FUZZ
@given(st.lists(st.binary(max_size=200), min_size=0, max_size=3), st.dictionaries(st.text(max_size=10), values,
                                                                                  max_size=8))
def test_live_decoders_refuse_cleanly(frames, header):
    for parts in (frames, [msgpack.packb(header, use_bin_type=True), *frames[:1]]):
        try:
            decode_message(parts)
        except MessageError:
            pass
        for part in parts[:1]:
            try:
                decode_pose(part)
            except MessageError:
                pass


def test_the_valid_messages_still_decode():
    # the fuzz starts from these: they must be whole, or every case above is garbage only
    for frames in VALID:
        decode(frames)
    assert np.all([len(f) > 0 for f in VALID])


if __name__ == "__main__":
    pytest.main([__file__])
