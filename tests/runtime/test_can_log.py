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
    authenticator) reach the bus after the plant's first PlantSync, inside tick 0, as a slow
    node's can; then its Running status, a Fault in window 1, and Ready again after the
    plant's halt. DG2 waits for gains throughout: its tick-paced status every 200 ticks."""
    wire = Wire()
    auth = {"Freshness": 7, "Mac": 0}

    def beat(log, t: float, state: NodeState, node: int = 1) -> None:
        log.on_message_received(_frame(wire, f"DG{node}_Status", _status(wire, state), "vcan1", t))
        log.on_message_received(_frame(wire, f"DG{node}_StatusAuth", auth, "vcan1", t + 1e-5))

    with can.Logger(str(path)) as log:
        beat(log, 1.0, NodeState.WAITING_FOR_GAINS)
        for k in range(5):
            beat(log, 2.0 + 0.1 * k, NodeState.READY)
            beat(log, 2.0 + 0.1 * k + 1e-3, NodeState.WAITING_FOR_GAINS, node=2)
        for k in range(TICKS):
            t = 10.0 + k * PERIOD_S
            log.on_message_received(
                _frame(wire, "PlantSync", {"Tick": k, "Mode": 0, "Running": 1}, "vcan0", t)
            )
            if k == 0:
                for j in range(late_heartbeats):
                    beat(log, t + 1e-4 + 1e-5 * j, NodeState.READY)
                beat(log, t + 3e-4, NodeState.RUNNING)
            if k in (0, 100):  # DG2: its heartbeat raced into tick 0, then the tick-paced one
                beat(log, t + 3.5e-4, NodeState.WAITING_FOR_GAINS, node=2)
            log.on_message_received(
                _frame(wire, "DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": k % 256}, "vcan1", t + 4e-4)
            )
        beat(log, 10.0 + 150 * PERIOD_S + 5e-4, NodeState.FAULT)
        beat(log, 10.0 + 160 * PERIOD_S + 5e-4, NodeState.READY)  # in the run, after its start: counted
        log.on_message_received(
            _frame(wire, "PlantSync", {"Tick": TICKS, "Mode": 0, "Running": 0}, "vcan0", 20.0)
        )
        beat(log, 20.1, NodeState.READY)


@pytest.mark.parametrize("late", [0, 1, 2])
def test_heartbeats_of_the_wait_that_land_after_the_first_sync_are_not_counted(tmp_path, late) -> None:
    # Whether a waiting node's last heartbeats land before or after the plant's first
    # PlantSync is a race; the run's figures must not depend on it: every path counts the
    # same frames: DG1's Running, Fault and Ready statuses of the run and DG2's tick-paced
    # one, each with its authenticator, but no heartbeat of the wait.
    path = tmp_path / "can.log"
    _race_log(path, late)
    want = Counter({"DG1_Consensus": TICKS, "DG1_Status": 3, "DG1_StatusAuth": 3})
    want += Counter({"DG2_Status": 1, "DG2_StatusAuth": 1})
    assert can_log._count_messages(path).counts["vcan1"] == want
    assert can_log._count_columns(path).counts["vcan1"] == want
    buses = {b.label: b for b in bus_statistics(path, ROLES, TICKS * PERIOD_S, 500_000)}
    assert buses["vcan1"].frames == TICKS + 8
    assert buses["vcan1"].frames_in_log == TICKS + 2 * (1 + 10 + late + 1 + 2 + 2 + 1)
    reference = can_log._windows_of_messages(path, PERIOD_S, 0.1)
    status = [
        sum(n for (kind, _), n in reference["vcan1"][w].items() if kind.startswith("Status")) for w in (0, 1)
    ]
    assert status == [2, 6]  # DG1's Running; DG2's at tick 100, DG1's Fault and Ready
    for chunk_bytes in (97, 211, 512, 4096):  # every place a chunk can split a status from its auth
        counter = can_log._WindowCounter(PERIOD_S, 0.1)
        for c in chunks(path, chunk_bytes=chunk_bytes):
            counter.add(c)
        assert counter.result() == reference, chunk_bytes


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
