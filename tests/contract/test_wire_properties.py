"""Properties of the wire codec over every message of the DBC, with random signal values.

In range, a value survives encode → decode to within half its signal's scale (the codec
rounds to the nearest raw step); out of range, encoding refuses it; and any payload at
all either decodes to in-range values or is counted as rejected, never raising.
"""

from __future__ import annotations

import math

import can
import pytest
from cantools.database.can import Message, Signal
from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.contract.wire import FRESHNESS_SIGNALS, MAC_SIGNAL, Wire, WireError

WIRE = Wire()
MESSAGES = sorted(WIRE.db.messages, key=lambda m: m.frame_id)
#: Enough random frames to cover every message kind many times over in a few seconds.
FAST = settings(max_examples=200, deadline=None)
#: The opt-in soak (``pytest -m slow``): the same properties, a hundred times the examples.
SOAK = settings(max_examples=30_000, deadline=None)


def resolution(sig: Signal, value: float) -> float:
    """How far a decoded value may lie from the encoded one: half a raw step, or the
    spacing of float64 there (Wire returns floats, so 64-bit raw values are rounded)."""
    return sig.scale / 2 * (1 + 1e-9) + math.ulp(abs(value)) + 1e-12


def in_range(sig: Signal) -> st.SearchStrategy[float | int]:
    """Any physical value the DBC allows for ``sig``: integers where a raw step is 1."""
    if sig.scale == 1 and float(sig.offset).is_integer() and not sig.is_float:
        return st.integers(math.ceil(sig.minimum), math.floor(sig.maximum))
    return st.floats(sig.minimum, sig.maximum, allow_nan=False)


def signals_of(msg: Message) -> st.SearchStrategy[dict[str, float | int]]:
    return st.fixed_dictionaries({s.name: in_range(s) for s in msg.signals})


@st.composite
def message_and_values(draw) -> tuple[Message, dict[str, float | int]]:
    msg = draw(st.sampled_from(MESSAGES))
    return msg, draw(signals_of(msg))


def check_round_trip(msg: Message, values: dict[str, float | int]) -> None:
    frame = WIRE.decode(WIRE.encode(msg.name, values))
    assert frame is not None, (msg.name, values, WIRE.rejects)
    assert frame.name == msg.name
    for sig in msg.signals:
        sent, got = values[sig.name], frame.signals[sig.name]
        assert abs(got - sent) <= resolution(sig, sent), (msg.name, sig.name, sent, got)


@FAST
@given(message_and_values())
def test_in_range_values_survive_the_round_trip(case):
    check_round_trip(*case)


@pytest.mark.slow
@SOAK
@given(message_and_values())
def test_in_range_values_survive_the_round_trip_soak(case):
    check_round_trip(*case)


WRAPS = (*FRESHNESS_SIGNALS, MAC_SIGNAL)
"""Signals that take any whole number: freshness values wrap to their low bits, and a MAC
(when it is given) is as wide as its field."""


@st.composite
def one_value_out_of_range(draw) -> tuple[Message, str, dict[str, float | int]]:
    """A message, the name of one of its signals, and values with that one out of range."""
    msg, values = draw(message_and_values().filter(lambda c: any(s.name not in WRAPS for s in c[0].signals)))
    sig = draw(st.sampled_from([s for s in msg.signals if s.name not in WRAPS]))
    step = max(sig.scale, 1e-9 * max(abs(sig.minimum), abs(sig.maximum)))
    beyond = draw(st.floats(step, 1e6 * step + 1e3, allow_nan=False))
    values[sig.name] = sig.maximum + beyond if draw(st.booleans()) else sig.minimum - beyond
    return msg, sig.name, values


@FAST
@given(one_value_out_of_range())
def test_out_of_range_values_are_refused(case):
    msg, name, values = case
    with pytest.raises(WireError, match=f'signal "{name}"'):
        WIRE.encode(msg.name, values)


@FAST
@given(message_and_values(), st.data())
def test_a_missing_signal_is_refused(case, data):
    msg, values = case
    dropped = data.draw(st.sampled_from(sorted(values)))
    del values[dropped]
    if dropped == MAC_SIGNAL:  # a frame without a MAC is sent with MAC 0
        assert WIRE.decode(WIRE.encode(msg.name, values)).signals[MAC_SIGNAL] == 0
        return
    with pytest.raises(WireError, match=f'"{dropped}" is required'):
        WIRE.encode(msg.name, values)


@FAST
@given(message_and_values())
def test_freshness_values_wrap_to_their_low_bits(case):
    msg, values = case
    fresh = [s for s in msg.signals if s.name in FRESHNESS_SIGNALS]
    for sig in fresh:
        values[sig.name] = int(values[sig.name]) + (1 << sig.length) * 3
    frame = WIRE.decode(WIRE.encode(msg.name, values))
    for sig in fresh:
        assert frame.signals[sig.name] == values[sig.name] % (1 << sig.length)


#: Any classic CAN frame: the DBC's IDs, their neighbours and extended IDs, 0 … 8 bytes.
KNOWN_IDS = sorted({m.frame_id for m in MESSAGES})
ANY_FRAME = st.builds(
    lambda arb, ext, data: can.Message(arbitration_id=arb, is_extended_id=ext, data=data, check=False),
    st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF)),
    st.booleans(),
    st.binary(max_size=8),
)


def check_decode_or_reject(raw: can.Message) -> None:
    wire = WIRE
    before = wire.rejects.total
    frame = wire.decode(raw)
    if frame is None:
        assert wire.rejects.total == before + 1, wire.rejects
        return
    assert wire.rejects.total == before
    msg = wire.message(frame.name)
    assert msg.frame_id == raw.arbitration_id and not raw.is_extended_id
    for sig in msg.signals:
        value = frame.signals[sig.name]
        assert sig.minimum - 1e-9 <= value <= sig.maximum + 1e-9, (frame.name, sig.name, value)
    if all(sig.length <= 53 for sig in msg.signals):  # exact in a float: re-encoding is lossless
        again = wire.decode(wire.encode(frame.name, frame.signals))
        assert again is not None and again.signals == frame.signals


@FAST
@given(ANY_FRAME)
def test_any_payload_decodes_in_range_or_is_counted_as_rejected(raw):
    check_decode_or_reject(raw)


@pytest.mark.slow
@SOAK
@given(ANY_FRAME)
def test_any_payload_decodes_in_range_or_is_counted_as_rejected_soak(raw):
    check_decode_or_reject(raw)
