"""A node's fast path for its measurement, PlantSync and neighbours' consensus frames (a
tuple decode and SecOC's checker, no Frame) behaves exactly as the general path every other
frame takes: fed the
same genuine, replayed, forged, malformed and random frames, two nodes — one with the fast
path, one without — end in the same state, count the same refusals and send the same frames."""

from __future__ import annotations

import pytest
from hypothesis import given, settings

from dcmg.contract.bus import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, record_of
from dcmg.contract.gainfile import encode
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import MemoryParameterStore, TickClock
from dcmg.firmware_sim.node import Node, NodeConfig
from tests.firmware_sim.conftest import SECRET, ManualClock, make_gains
from tests.harness import Sink, frame_cases

WIRE = Wire()
KINDS = ("genuine", "genuine", "genuine", "replay", "random", "flip", "length", "flags", "jump", "neighbour")


def _node(fast: bool, mode: str) -> tuple[Node, Sink]:
    bus = Sink()
    config = NodeConfig(node_id=1, mode=mode, secret=SECRET, consensus_wait_s=0.0, acceptance_filters=False)
    clock = TickClock() if mode == "lockstep" else ManualClock()
    node = Node(config, Wire(), bus, bus, clock, MemoryParameterStore(encode(make_gains())))
    node.secoc.clock_ms = lambda: 1_000  # the authenticators' freshness: the same in both nodes
    if not fast:
        node._fast.clear()  # every frame through the general path
    node.boot()
    return node, bus


def _state(node: Node, bus: Sink, whole: bool = False) -> dict:
    logic = node.logic
    return {
        "report": node.report() if whole else (logic.counters, logic.state),
        "faults": int(logic.faults),
        "meas": logic.meas,
        "law": (logic.law_state, logic.output),
        "ticks": (logic.plant_tick.value, logic.plant_tick.synced, logic.plant_running, logic.plant_synced),
        "sent": list(bus.sent),
    }


def _frames(steps) -> list:
    """Records from the plant (and neighbour 2) for these steps, genuine or spoiled."""
    plant, dg2 = SecOC(WIRE, SECRET), SecOC(WIRE, SECRET)
    out, seen = [], []
    for tick, (kind, number, junk, byte) in enumerate(steps, start=1):
        sync = record_of(plant.protect("PlantSync", {"Tick": tick, "Mode": 0, "Running": 1}, tick)[0])
        meas = record_of(
            plant.protect(
                "DG1_Measurement", {"Voltage": 48.0 + number % 7, "Current": 12.0, "Tick": tick}, tick
            )[0]
        )
        seq = tick // 10
        cons = record_of(dg2.protect("DG2_Consensus", {"PerUnitCurrent": 0.5, "Seq": seq}, seq)[0])
        fid, flags, dlc, data = (sync, meas, cons)[number % 3]  # the frame a spoiling kind spoils
        if kind == "replay" and seen:
            out.append(seen[number % len(seen)])
        elif kind == "random":
            out.append((fid, 0, len(junk), junk))
        elif kind == "flip":
            out.append((fid, flags, dlc, bytes([*data[:-1], data[-1] ^ (byte | 1)])))
        elif kind == "length":
            out.append((fid, flags, byte % 10, data[: byte % 9]))
        elif kind == "flags":
            out.append((fid, (FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR)[byte % 3], dlc, data))
        elif kind == "jump":
            far = tick + 500 + number
            out.append(
                record_of(plant.protect("PlantSync", {"Tick": far, "Mode": 0, "Running": byte % 2}, far)[0])
            )
        elif kind == "neighbour":
            value = {"PerUnitCurrent": (number % 200) / 200, "Seq": seq}
            out.append(record_of(dg2.protect("DG2_Consensus", value, seq)[0]))
        out += [sync, meas]
        seen += [sync, meas]
    return out


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@settings(max_examples=30, deadline=None)
@given(frame_cases(KINDS))
def test_the_fast_path_equals_the_general_path_on_every_frame(mode, steps):
    (fast, fast_bus), (general, general_bus) = _node(True, mode), _node(False, mode)
    assert fast._fast and not general._fast
    for record in _frames(steps):
        fast.on_record(record)
        general.on_record(record)
        if mode == "realtime":
            fast.driver.after_poll()
            general.driver.after_poll()
        assert _state(fast, fast_bus) == _state(general, general_bus)
    assert _state(fast, fast_bus, whole=True) == _state(general, general_bus, whole=True)


def test_a_spoiled_measurement_is_refused_and_counted_on_the_fast_path():
    node, _ = _node(True, "lockstep")
    plant = SecOC(WIRE, SECRET)
    fid, flags, dlc, data = record_of(
        plant.protect("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 1}, 1)[0]
    )
    node.on_record((fid, flags, dlc, bytes([*data[:-1], data[-1] ^ 1])))  # a MAC bit
    node.on_record((fid, FLAG_EXTENDED, dlc, data))
    node.on_record((fid, flags, 7, data[:7]))
    counters = node.counters
    assert (counters.meas_rejected, counters.mac_refused, counters.wire_refused, counters.ticks) == (
        3,
        1,
        2,
        0,
    )
    node.on_record((fid, flags, dlc, data))
    node.on_record((fid, flags, dlc, data))  # the same frame again: a replay
    assert (counters.ticks, counters.replay_refused, counters.meas_rejected) == (1, 1, 4)


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_on_genuine_frames_both_paths_run_the_law_and_send_the_same_commands(mode):
    (fast, fast_bus), (general, general_bus) = _node(True, mode), _node(False, mode)
    steps = [("neighbour" if k % 10 == 9 else "genuine", k, b"", 0) for k in range(60)]
    for record in _frames(steps):
        for node in (fast, general):
            node.on_record(record)
            node.driver.after_poll()
    assert fast.state.name == general.state.name == "RUNNING" and fast.output is not None
    assert fast.counters.commands_sent > 50 and fast.counters.consensus_sent > 0
    assert _state(fast, fast_bus, whole=True) == _state(general, general_bus, whole=True)
