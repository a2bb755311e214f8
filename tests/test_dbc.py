"""The DBC: loads strictly with two parsers, every message round-trips and is documented."""

from __future__ import annotations

import random
import subprocess
import sys

import canmatrix.formats
import cantools
import pytest

from dcmg.contract.faults import FAULT_SIGNALS
from dcmg.contract.wire import Wire, WireError
from dcmg.dbc import dbc_path
from dcmg.dbc.generate import dbc_text

DB = cantools.database.load_file(str(dbc_path()), strict=True)


def test_generator_and_file_agree():
    assert dbc_text() == dbc_path().read_bytes().decode("utf-8")


def test_second_parser_agrees():
    cm = canmatrix.formats.loadp_flat(str(dbc_path()))
    assert {f.name for f in cm.frames} == {m.name for m in DB.messages}
    for frame in cm.frames:
        msg = DB.get_message_by_name(frame.name)
        assert frame.arbitration_id.id == msg.frame_id
        assert {s.name for s in frame.signals} == {s.name for s in msg.signals}


@pytest.mark.parametrize("msg", DB.messages, ids=lambda m: m.name)
def test_every_message_is_documented(msg):
    assert msg.senders, f"{msg.name}: no sender"
    attr = msg.dbc.attributes["GenMsgSendType"]
    send_type = attr.definition.choices[attr.value]
    if send_type == "Event":
        assert "event-driven" in msg.comment, f"{msg.name}: event message without a word on when it is sent"
    else:
        assert send_type == "Cyclic" and msg.cycle_time, f"{msg.name}: cyclic message without GenMsgCycleTime"
    assert msg.comment, f"{msg.name}: no comment"
    for sig in msg.signals:
        assert sig.unit, f"{msg.name}.{sig.name}: no unit"
        assert sig.minimum is not None and sig.maximum is not None, f"{msg.name}.{sig.name}: no range"
        assert sig.comment, f"{msg.name}.{sig.name}: no comment"
        assert sig.receivers, f"{msg.name}.{sig.name}: no receiver"


@pytest.mark.parametrize("msg", DB.messages, ids=lambda m: m.name)
def test_every_message_round_trips(msg):
    rng = random.Random(msg.frame_id)
    values = {}
    for sig in msg.signals:
        raw_lo = (sig.minimum - sig.offset) / sig.scale
        raw_hi = (sig.maximum - sig.offset) / sig.scale
        raw = rng.randint(int(raw_lo) + (raw_lo > int(raw_lo)), int(raw_hi))
        values[sig.name] = raw * sig.scale + sig.offset
    decoded = msg.decode(msg.encode(values, strict=True), decode_choices=False)
    for name, value in values.items():
        assert decoded[name] == pytest.approx(value, abs=msg.get_signal_by_name(name).scale * 1e-6)


def test_ids_are_ordered_by_priority():
    wire = Wire()
    order = [
        "PlantSync",
        "DG1_Measurement",
        "DG16_Measurement",
        "DG1_Command",
        "DG16_Command",
        "DG1_Consensus",
        "DG1_Status",
        "PlantStatus",
        "DG1_DiagRequest",
        "DG1_DiagResponse",
    ]
    ids = [wire.frame_id(name) for name in order]
    assert ids == sorted(ids)


def test_status_fault_bits_follow_the_firmware_flags():
    status = DB.get_message_by_name("DG1_Status")
    names = [s.name for s in sorted(status.signals, key=lambda s: s.start) if s.name.startswith("Fault")]
    assert tuple(names) == FAULT_SIGNALS
    assert status.get_signal_by_name("State").choices[3] == "Running"


def test_encoding_out_of_range_is_refused():
    with pytest.raises(WireError, match="cannot encode DG1_Command"):
        Wire().encode("DG1_Command", {"Command": 70.0, "Tick": 0, "Saturated": 0, "Safe": 0})
    with pytest.raises(WireError, match="the DBC defines no message 'DG99_Command'"):
        Wire().encode("DG99_Command", {})


def test_cantools_dump_is_readable():
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(dbc_path())],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert "Name:           DG1_Measurement" in out and "Cycle time:     1 ms" in out
