"""Bus statistics count the frames of the simulated run, not the waiting around it."""

from __future__ import annotations

import can
import pytest

from dcmg.contract.wire import Wire
from dcmg.runtime.can_log import HIL, MICROGRID, bus_statistics, bus_windows

PERIOD_S = 1e-3
TICKS = 200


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
