"""Bus statistics count the frames of the simulated run, not the waiting around it."""

from __future__ import annotations

from collections import Counter

import can
import pytest

from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.runtime import can_log
from dcmg.runtime.can_log import HIL, MICROGRID, bus_statistics, bus_windows
from dcmg.runtime.log_columns import chunks

PERIOD_S = 1e-3
TICKS = 200
ROLES = {"vcan0": HIL, "vcan1": MICROGRID}


def _frame(wire: Wire, name: str, signals: dict, channel: str, t: float) -> can.Message:
    msg = wire.encode(name, signals)
    msg.channel, msg.timestamp = channel, t
    return msg


def test_heartbeats_before_the_first_and_after_the_last_sync_are_not_counted(tmp_path) -> None:
    wire, path = Wire(), tmp_path / "can.log"
    status = {"State": 2, "SatActive": 0, "GainVersion": 1, "GainChecksum": 0}
    status |= {s.name: 0 for s in wire.message("DG1_Status").signals if s.name.startswith("Fault")}
    with can.Logger(str(path)) as log:
        for k in range(50):  # nodes waiting for the plant: heartbeats only
            log.on_message_received(_frame(wire, "DG1_Status", status, "vcan1", 10.0 + 0.001 * k))
        for k in range(TICKS):
            t = 20.0 + k * PERIOD_S
            log.on_message_received(
                _frame(wire, "PlantSync", {"Tick": k, "Mode": 0, "Running": 1}, "vcan0", t)
            )
            log.on_message_received(
                _frame(wire, "DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": k % 256}, "vcan1", t)
            )
        for k in range(30):  # after the plant stopped
            log.on_message_received(_frame(wire, "DG1_Status", status, "vcan1", 30.0 + 0.001 * k))
    roles = {"vcan0": HIL, "vcan1": MICROGRID}
    buses = {b.label: b for b in bus_statistics(path, roles, TICKS * PERIOD_S, 500_000)}
    assert buses["vcan0"].frames == TICKS
    assert buses["vcan1"].frames == TICKS
    assert buses["vcan1"].frames_in_log == TICKS + 50 + 30
    assert buses["vcan1"].frames_per_s == pytest.approx(TICKS / (TICKS * PERIOD_S))


def test_bus_load_windows_are_windows_of_ticks_not_of_wall_time(tmp_path) -> None:
    # Lockstep: the first 100 ticks take 1 ms of wall time each, then the processes stall
    # for 5 s, then each tick takes 30 ms. The recording's windows are labelled by tick, so
    # each must hold 100 ticks' frames whatever the wall clock did; the heartbeats before
    # the plant's first tick belong to no window.
    wire, path = Wire(), tmp_path / "can.log"
    status = {"State": 2, "SatActive": 0, "GainVersion": 1, "GainChecksum": 0}
    status |= {s.name: 0 for s in wire.message("DG1_Status").signals if s.name.startswith("Fault")}
    with can.Logger(str(path)) as log:
        for k in range(40):
            log.on_message_received(_frame(wire, "DG1_Status", status, "vcan1", 1.0 + 0.1 * k))
        for k in range(TICKS):
            t = 10.0 + k * PERIOD_S if k < 100 else 15.0 + k * 0.03
            log.on_message_received(
                _frame(wire, "PlantSync", {"Tick": k, "Mode": 0, "Running": 1}, "vcan0", t)
            )
            log.on_message_received(
                _frame(wire, "DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": k % 256}, "vcan1", t + 1e-4)
            )
        halt = {"Tick": TICKS, "Mode": 0, "Running": 0}  # the plant's, after the last tick
        log.on_message_received(_frame(wire, "PlantSync", halt, "vcan0", 30.0))
        log.on_message_received(_frame(wire, "DG1_Status", status, "vcan1", 30.1))
    windows = {w.label: w for w in bus_windows(path, PERIOD_S, 500_000)}
    for label in ("vcan0", "vcan1"):
        assert windows[label].ticks.tolist() == [0, 100]
        # 100 frames in 100 ticks of 1 ms: 1000 frames per simulated second
        assert windows[label].frames_per_s.tolist() == pytest.approx([1000.0, 1000.0])
    assert set(windows["vcan1"].load_by_message) == {"Consensus"}


def _status(wire: Wire, state: NodeState) -> dict:
    signals = {"State": int(state), "SatActive": 0, "GainVersion": 1, "GainChecksum": 0}
    return signals | {s.name: 0 for s in wire.message("DG1_Status").signals if s.name.startswith("Fault")}


def _race_log(path, late_heartbeats: int) -> None:
    """A lockstep start where DG1's last ``late_heartbeats`` Ready heartbeats (each with its
    authenticator) reach the bus after the plant's first PlantSync, as a slow node's can;
    then its Running status, a Fault in window 1, and Ready again after the plant's halt."""
    wire = Wire()
    auth = {"Freshness": 7, "Mac": 0}

    def beat(log, t: float, state: NodeState) -> None:
        log.on_message_received(_frame(wire, "DG1_Status", _status(wire, state), "vcan1", t))
        log.on_message_received(_frame(wire, "DG1_StatusAuth", auth, "vcan1", t + 1e-5))

    with can.Logger(str(path)) as log:
        beat(log, 1.0, NodeState.WAITING_FOR_GAINS)
        for k in range(5):
            beat(log, 2.0 + 0.1 * k, NodeState.READY)
        for k in range(TICKS):
            t = 10.0 + k * PERIOD_S
            log.on_message_received(
                _frame(wire, "PlantSync", {"Tick": k, "Mode": 0, "Running": 1}, "vcan0", t)
            )
            if k < late_heartbeats:
                beat(log, t + 2e-4, NodeState.READY)
            if k == late_heartbeats:
                beat(log, t + 3e-4, NodeState.RUNNING)
            log.on_message_received(
                _frame(wire, "DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": k % 256}, "vcan1", t + 4e-4)
            )
        beat(log, 10.0 + 150 * PERIOD_S + 5e-4, NodeState.FAULT)
        log.on_message_received(
            _frame(wire, "PlantSync", {"Tick": TICKS, "Mode": 0, "Running": 0}, "vcan0", 20.0)
        )
        beat(log, 20.1, NodeState.READY)


@pytest.mark.parametrize("late", [0, 1, 3])
def test_heartbeats_of_the_wait_that_land_after_the_first_sync_are_not_counted(tmp_path, late) -> None:
    # Whether a waiting node's last heartbeats land before or after the plant's first
    # PlantSync is a race; the run's figures must not depend on it: every path counts the
    # same frames, the Running and Fault statuses and their authenticators but no Ready.
    path = tmp_path / "can.log"
    _race_log(path, late)
    want = Counter({"DG1_Consensus": TICKS, "DG1_Status": 2, "DG1_StatusAuth": 2})
    assert can_log._count_messages(path).counts["vcan1"] == want
    assert can_log._count_columns(path).counts["vcan1"] == want
    buses = {b.label: b for b in bus_statistics(path, ROLES, TICKS * PERIOD_S, 500_000)}
    assert buses["vcan1"].frames == TICKS + 4
    assert buses["vcan1"].frames_in_log == TICKS + 2 * (1 + 5 + late + 2 + 1)
    counter = can_log._WindowCounter(PERIOD_S, 0.1)
    for c in chunks(path, chunk_bytes=512):  # the node's state carried across chunks
        counter.add(c)
    by_window = counter.result()
    assert by_window == can_log._windows_of_messages(path, PERIOD_S, 0.1)
    assert sum(n for (kind, _), n in by_window["vcan1"][0].items() if kind.startswith("Status")) == 2
    assert sum(n for (kind, _), n in by_window["vcan1"][1].items() if kind.startswith("Status")) == 2


def test_a_status_frame_that_does_not_decode_is_counted_as_the_runs(tmp_path) -> None:
    # A hostile or damaged log: a 2-byte DG1_Status is no heartbeat of the wait (it cannot
    # say Ready), so it is counted like any other frame of the run, and nothing raises.
    wire, path = Wire(), tmp_path / "can.log"
    with can.Logger(str(path)) as log:
        log.on_message_received(_frame(wire, "PlantSync", {"Tick": 0, "Mode": 0, "Running": 1}, "vcan0", 1.0))
        bad = can.Message(arbitration_id=wire.frame_id("DG1_Status"), data=b"\x02\x00", is_extended_id=False)
        bad.channel, bad.timestamp = "vcan1", 1.0001
        log.on_message_received(bad)
        log.on_message_received(
            _frame(wire, "PlantSync", {"Tick": 1, "Mode": 0, "Running": 0}, "vcan0", 1.001)
        )
    assert can_log._count_columns(path).counts["vcan1"] == Counter({"DG1_Status": 1})
    assert can_log._count_messages(path).counts["vcan1"] == Counter({"DG1_Status": 1})
