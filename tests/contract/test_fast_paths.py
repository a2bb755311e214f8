"""The per-frame fast paths of the codec and of SecOC equal the general ones: on every
protected message of the DBC, on genuine frames and on random (hostile) payloads, lengths
and flags, they accept the same frames with the same values and refuse and count the same."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.contract.bus import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, message_of, record_of
from dcmg.contract.secoc import SecOC, layouts, rebuild_freshness
from dcmg.contract.wire import Wire

WIRE = Wire()
SECRET = bytes(range(32))
OWN_MAC = sorted(
    (
        lay
        for lay in layouts(WIRE).values()
        if lay.covers is None and lay.frame_id not in SecOC(WIRE, None).auth_of
    ),
    key=lambda lay: lay.frame_id,
)
"""Every layout whose frame carries its own MAC (what SecOC.checker checks)."""
COMPILED = sorted(WIRE.codecs)


def _reference_freshness(secoc: SecOC, lay, data: bytes, reference, window, last):
    """The SecOC rule as the module docstring states it, written out here: the freshness
    rebuilt near the reference, the frame signed again with it compared byte for byte,
    then the window and the last accepted value. (fv or None, the reason refused)."""
    payload = int.from_bytes(data, "little")
    low = (payload >> lay.fv_start) & ((1 << lay.fv_bits) - 1)
    ref = reference if reference is not None else (last if last is not None else low)
    fv = low if lay.fv_bits >= 32 else rebuild_freshness(low, lay.fv_bits, ref)
    if secoc.secret is not None:
        field = ((1 << lay.mac_bits) - 1) << lay.mac_start
        clean = (payload & ~field).to_bytes(lay.length, "little")
        signed = (payload & ~field | secoc.mac(lay, fv, clean) << lay.mac_start).to_bytes(
            lay.length, "little"
        )
        if signed != data:
            return None, "bad_mac"
    if window is not None and reference is not None and fv > reference + window:
        return None, "implausible"
    if last is not None and fv <= last:
        return None, "replayed"
    return fv, ""


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(OWN_MAC),
    st.binary(min_size=0, max_size=9),
    st.one_of(st.none(), st.integers(0, 2**33)),
    st.one_of(st.none(), st.integers(0, 2000)),
    st.one_of(st.none(), st.integers(0, 2**33)),
    st.booleans(),
)
def test_the_checker_refuses_and_counts_exactly_as_the_rule_on_random_payloads(
    lay, data, reference, window, last, keyed
):
    secoc = SecOC(WIRE, SECRET if keyed else None)
    if last is not None:
        secoc._last_rx[lay.frame_id] = last  # a frame accepted before (the receiver's memory)
    if len(data) > lay.length and int.from_bytes(data[lay.length :], "little") and keyed:
        return  # not a frame of this layout's length: the wire refuses it before SecOC sees it
    expected, reason = _reference_freshness(secoc, lay, data, reference, window, last)
    assert secoc.freshness(lay, data, reference, window) == expected
    counted = {k: sum(v.values()) for k, v in secoc.rejects.by_message().items()}
    assert counted == {r: int(r == reason) for r in ("bad_mac", "replayed", "implausible", "unpaired")}
    assert secoc.rejects.refused == int(bool(reason))
    assert secoc._last_rx.get(lay.frame_id) == (expected if expected is not None else last)


@pytest.mark.parametrize("lay", OWN_MAC, ids=lambda lay: lay.name)
def test_a_genuine_frame_passes_the_checker_once_and_any_flipped_bit_is_refused(lay):
    tx, rx = SecOC(WIRE, SECRET), SecOC(WIRE, SECRET)
    fv = 70_001
    sig = next(s.name for s in WIRE.message(lay.name).signals if s.name in ("Tick", "Seq", "Freshness"))
    signals = {s.name: 0 for s in WIRE.message(lay.name).signals if s.name != "Mac"} | {sig: fv}
    ((fid, data),) = tx.payloads(lay.name, signals, fv)
    (msg,) = tx.protect(lay.name, signals, fv)
    assert fid == msg.arbitration_id and data == bytes(msg.data)
    for bit in range(8 * len(data)):
        flipped = (int.from_bytes(data, "little") ^ (1 << bit)).to_bytes(len(data), "little")
        assert rx.freshness(lay, flipped, fv) is None
    assert rx.freshness(lay, data + b"\0", fv) is None  # the same integer, not the same frame
    assert rx.rejects.refused == sum(rx.rejects.bad_mac.values()) == 8 * len(data) + 1
    assert rx.freshness(lay, data, fv) == fv
    assert rx.freshness(lay, data, fv) is None and sum(rx.rejects.replayed.values()) == 1


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(COMPILED),
    st.sampled_from([0, 0, 0, FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR]),
    st.integers(0, 12),
    st.binary(min_size=0, max_size=9),
    st.booleans(),
)
def test_the_decoder_of_an_id_equals_the_general_decode_on_random_records(fid, flags, dlc, data, other_id):
    fast, general = Wire(), Wire()
    msg = WIRE._rx[fid][0]
    if not other_id:  # mostly a record of the decoder's own id, of the right length
        data = data.ljust(msg.length, b"\0")[: msg.length] if dlc % 3 else data
        dlc = len(data) if dlc % 2 else dlc
    record = (fid + 1 if other_id else fid, flags, dlc, data)
    frame = general.decode_record(record)
    values = fast.decoder(fid)(record)
    if frame is None:
        assert values is None
    else:
        assert values == tuple(frame.signals[n] for n in fast.codecs[record[0]].names)
    assert fast.rejects.by_reason() == general.rejects.by_reason()
    assert general.decode(message_of(record)) == frame  # the python-can path: the same frame


@given(
    st.integers(0, 0x1FFFFFFF),
    st.sampled_from([0, FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_EXTENDED | FLAG_REMOTE]),
    st.integers(0, 8),
    st.binary(max_size=8),
)
def test_a_record_and_its_message_carry_the_same_frame(fid, flags, dlc, data):
    data = b"" if flags & FLAG_REMOTE else data  # python-can's remote frames carry no data
    assert record_of(message_of((fid, flags, dlc, data))) == (fid, flags, dlc, data)
