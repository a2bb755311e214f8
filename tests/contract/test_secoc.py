"""SecOC-style authentication: MACs verify only with the sender's key, freshness is rebuilt
from its low bits near a reference, and replays, duplicates and spoofs are refused and
counted."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dcmg.contract.secoc import SecOC, frame_secret, layouts, rebuild_freshness
from dcmg.contract.wire import Wire
from dcmg.errors import SecretError

WIRE = Wire()
SECRET = bytes(range(32))
OTHER = bytes(32)

SIGNALS = {
    "PlantSync": {"Tick": 0, "Mode": 0, "Running": 1},
    "DG3_Measurement": {"Voltage": 48.0, "Current": 2.0, "Tick": 0},
    "DG3_Command": {"Command": 48.5, "Tick": 0, "Saturated": 0, "Safe": 0},
    "DG3_Consensus": {"PerUnitCurrent": 0.5, "Seq": 0},
}
FRESHNESS = {"PlantSync": "Tick", "DG3_Measurement": "Tick", "DG3_Command": "Tick", "DG3_Consensus": "Seq"}


def _frame(tx: SecOC, name: str, fv: int):
    signals = {**SIGNALS[name], FRESHNESS[name]: fv}
    (msg,) = tx.protect(name, signals, fv)
    return msg, WIRE.decode(msg)


@given(st.integers(0, 2**40), st.sampled_from([4, 8, 16]), st.integers(-(2**15), 2**15))
def test_freshness_is_rebuilt_from_its_low_bits_near_the_reference(value, bits, offset):
    half = 1 << (bits - 1)
    reference = value + offset
    if reference < 0 or not -half < offset <= half:
        return
    assert rebuild_freshness(value % (1 << bits), bits, reference) == value


def test_every_safety_frame_is_protected_with_its_sender_s_key():
    lay = {x.name: x for x in layouts(WIRE).values()}
    assert lay["PlantSync"].sender == 0 and lay["PlantStatusAuth"].sender == 0
    assert lay["DG3_Measurement"].sender == 0 and lay["DG3_Command"].sender == 3
    assert lay["DG3_Consensus"].mac_bits == 20 and lay["DG3_StatusAuth"].covers == WIRE.frame_id("DG3_Status")
    assert not any(name.startswith("DG3_Diag") for name in lay)


@pytest.mark.parametrize("name", sorted(SIGNALS))
def test_a_frame_verifies_once_and_only_with_the_right_key(name):
    tx, rx, spoof = SecOC(WIRE, SECRET), SecOC(WIRE, SECRET), SecOC(WIRE, OTHER)
    fv = 70_000
    msg, frame = _frame(tx, name, fv)
    forged, forged_frame = _frame(spoof, name, fv)
    assert rx.verify(forged, forged_frame, fv) is None and sum(rx.rejects.bad_mac.values()) == 1
    assert rx.verify(msg, frame, fv).freshness == fv
    assert rx.verify(msg, frame, fv) is None and sum(rx.rejects.replayed.values()) == 1


def test_a_replay_from_another_window_fails_its_mac():
    tx, rx = SecOC(WIRE, SECRET), SecOC(WIRE, SECRET)
    old, old_frame = _frame(tx, "DG3_Consensus", 5)
    assert rx.verify(old, old_frame, 5) is not None
    assert rx.verify(old, old_frame, 5 + 16) is None  # rebuilt as round 21: not what was signed
    assert rx.rejects.bad_mac["DG3_Consensus"] == 1


def test_a_link_silent_for_long_rejoins_with_its_first_frame():
    tx, rx = SecOC(WIRE, SECRET), SecOC(WIRE, SECRET)
    assert rx.verify(*_frame(tx, "DG3_Measurement", 10), 10) is not None
    later = 10 + 123_456  # far more than 8 bits of ticks later
    assert rx.verify(*_frame(tx, "DG3_Measurement", later), later - 1).freshness == later


def test_a_status_frame_is_used_once_its_authenticator_vouches_for_it():
    clock = iter(range(1_000, 10_000, 7))
    tx = SecOC(WIRE, SECRET, clock_ms=lambda: next(clock))
    rx = SecOC(WIRE, SECRET, clock_ms=lambda: 1_000)
    data, auth = tx.protect("PlantStatus", {"SimTime": 1.0, "GridHash": 42})
    spoofed = WIRE.encode("PlantStatus", {"SimTime": 1.0, "GridHash": 0})
    assert rx.verify(data, WIRE.decode(data)) is None  # held, not refused
    assert rx.verify(spoofed, WIRE.decode(spoofed)) is None
    got = rx.verify(auth, WIRE.decode(auth))
    assert got is not None and got.signals["GridHash"] == 42
    assert rx.rejects.unpaired["PlantStatus"] == 1  # the spoof nobody vouched for
    assert rx.verify(auth, WIRE.decode(auth)) is None and rx.rejects.unpaired["PlantStatusAuth"] == 1


def test_without_a_secret_frames_carry_mac_0_and_freshness_still_holds():
    tx, rx = SecOC(WIRE, None), SecOC(WIRE, None)
    msg, frame = _frame(tx, "DG3_Command", 9)
    assert frame.signals["Mac"] == 0
    assert rx.verify(msg, frame, 9) is not None and rx.verify(msg, frame, 9) is None
    (status,) = tx.protect(
        "DG3_Status",
        {
            "State": 2,
            "SatActive": 0,
            "GainVersion": 1,
            "GainChecksum": 0,
            **{s.name: 0 for s in WIRE.message("DG3_Status").signals if s.name.startswith("Fault")},
        },
    )
    assert rx.verify(status, WIRE.decode(status)) is not None  # no authenticator without a key


def test_a_process_without_a_secret_needs_to_be_told():
    with pytest.raises(
        SecretError, match=r"plant: expected an installation secret .* found none; pass --insecure"
    ):
        frame_secret(None, False, "plant")
    assert frame_secret(None, True, "plant") is None and frame_secret(SECRET, False, "plant") == SECRET
