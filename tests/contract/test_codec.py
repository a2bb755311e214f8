"""The compiled codecs equal cantools on every message of the DBC and on random payloads."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.contract.codec import DECODE_SLACK, CodecError, compile_message
from dcmg.contract.wire import Wire

WIRE = Wire()
MESSAGES = list(WIRE.db.messages)


def reference_decode(msg, data: bytes) -> dict[str, float] | None:
    """cantools' decode with the wire's range rule: None if a value is out of range."""
    values = msg.decode(data, decode_choices=False, scaling=True, allow_truncated=False)
    for sig in msg.signals:
        v = values[sig.name]
        if (sig.minimum is not None and v < sig.minimum - DECODE_SLACK) or (
            sig.maximum is not None and v > sig.maximum + DECODE_SLACK
        ):
            return None
    return {k: float(v) for k, v in values.items()}


def reference_encode(msg, values) -> bytes | None:
    try:
        return msg.encode(values, scaling=True, strict=True)
    except Exception:  # any refusal (cantools' or bitstruct's) counts as one
        return None


def codec_encode(codec, values) -> bytes | None:
    try:
        return codec.encode(values)
    except CodecError:
        return None


def test_every_message_of_the_dbc_compiles():
    assert [m.name for m in MESSAGES if compile_message(m) is None] == []
    assert set(WIRE.codecs) == {m.frame_id for m in MESSAGES}


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_every_message_decodes_and_encodes_as_cantools_does(msg):
    codec = compile_message(msg)
    rng = random.Random(msg.frame_id)
    payloads = [bytes(msg.length), b"\xff" * msg.length]
    payloads += [rng.randbytes(msg.length) for _ in range(20)]
    for data in payloads:
        expected = reference_decode(msg, data)
        assert codec.decode_dict(data) == expected
        if expected is not None:
            encoded = codec_encode(codec, expected)  # a 64-bit raw value may not survive float
            assert encoded == reference_encode(msg, expected)  # unused bits: 0 in both
            if encoded is not None:
                assert codec.decode_dict(encoded) == expected


@settings(max_examples=600, deadline=None)
@given(st.data())
def test_random_payloads_decode_as_cantools_does(data):
    msg = data.draw(st.sampled_from(MESSAGES))
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    assert compile_message(msg).decode_dict(payload) == reference_decode(msg, payload)


def _physical(sig, draw):
    lo = sig.minimum if sig.minimum is not None else -1e6
    hi = sig.maximum if sig.maximum is not None else 1e6
    return draw(
        st.one_of(
            st.floats(float(lo - 2 * abs(sig.scale)), float(hi + 2 * abs(sig.scale)), allow_nan=False),
            st.integers(int(lo) - 2, int(hi) + 2),
        )
    )


@settings(max_examples=600, deadline=None)
@given(st.data())
def test_random_values_encode_as_cantools_does(data):
    """In range the bytes are equal; out of range (by a little) both refuse."""
    msg = data.draw(st.sampled_from(MESSAGES))
    values = {sig.name: _physical(sig, data.draw) for sig in msg.signals}
    assert codec_encode(compile_message(msg), values) == reference_encode(msg, values)


def test_wrong_signals_and_values_are_refused_with_the_signal_named():
    codec = WIRE.codecs[WIRE.frame_id("DG1_Command")]
    with pytest.raises(CodecError, match='signal "Tick" is required'):
        codec.encode({"Command": 48.0})
    with pytest.raises(CodecError, match=r'signal "Command" of DG1_Command: expected 0 … 65\.0, found 70\.0'):
        codec.encode({"Command": 70.0, "Tick": 1, "Saturated": 0, "Safe": 0, "Mac": 0})
    with pytest.raises(CodecError, match="expected a number"):
        codec.encode({"Command": "48", "Tick": 1, "Saturated": 0, "Safe": 0, "Mac": 0})


def test_the_wire_counts_an_out_of_range_frame_through_the_compiled_codec():
    wire = Wire()
    msg = wire.message("DG1_Measurement")
    raw = wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 3})
    raw.data = bytearray(b"\xff\xff") + raw.data[2:]  # 65.535 V: above the signal's 65 V
    assert wire.decode(raw) is None and wire.rejects.out_of_range[msg.name] == 1
