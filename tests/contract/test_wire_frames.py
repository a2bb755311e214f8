"""Frames the DBC does not define exactly are refused and counted, never decoded."""

from __future__ import annotations

import can
import pytest

from dcmg.contract.wire import Wire


@pytest.fixture
def wire() -> Wire:
    return Wire()


def _measurement(wire: Wire) -> can.Message:
    return wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 2.0, "Tick": 7})


def test_a_frame_of_the_dbc_length_decodes(wire: Wire) -> None:
    frame = wire.decode(_measurement(wire))
    assert frame is not None and frame.signals["Tick"] == 7 and frame.signals["Mac"] == 0
    assert wire.rejects.total == 0


def test_freshness_signals_carry_the_low_bits_of_the_value_given(wire: Wire) -> None:
    msg = wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 2.0, "Tick": 30007})
    assert wire.decode(msg).signals["Tick"] == 30007 % 256


@pytest.mark.parametrize("length", [0, 5, 6, 7])
def test_a_frame_of_another_length_is_refused_and_counted(wire: Wire, length: int) -> None:
    good = bytes(_measurement(wire).data)
    data = (good + bytes(8))[:length]
    raw = can.Message(arbitration_id=wire.frame_id("DG1_Measurement"), data=data, is_extended_id=False)
    assert wire.decode(raw) is None
    assert wire.rejects.wrong_length["DG1_Measurement"] == 1
    assert wire.rejects.total == 1


def test_remote_and_error_frames_are_refused(wire: Wire) -> None:
    remote = can.Message(arbitration_id=0x101, is_remote_frame=True, dlc=6, is_extended_id=False)
    error = can.Message(arbitration_id=0x101, is_error_frame=True, data=bytes(6), is_extended_id=False)
    assert wire.decode(remote) is None
    assert wire.decode(error) is None
    assert wire.rejects.wrong_length["DG1_Measurement"] == 2
