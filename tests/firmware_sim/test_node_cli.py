"""``dcmg node`` in lockstep as its own process: its time base is the gain file's control
period, and ``--report`` gives its final account as structured data."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time

import can

from dcmg.contract.gainfile import encode
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Frame, Wire
from dcmg.firmware_sim.logic import NodeCounters
from tests.firmware_sim.conftest import GRID_HASH, AuthTester, make_gains

START_S = 120.0
"""How long the node process may take to start (imports under load) [s, wall clock]."""


def _wait_for(
    bus: can.BusABC, wire: Wire, name: str, seen: list[Frame], timeout_s: float, **signals
) -> Frame:
    """The next frame ``name`` with these signal values; every frame received is kept in ``seen``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        raw = bus.recv(0.5)
        frame = wire.decode(raw) if raw is not None else None
        if frame is None:
            continue
        seen.append(frame)
        if frame.name == name and all(frame.signals[k] == v for k, v in signals.items()):
            return frame
    raise AssertionError(
        f"no {name} {signals} within {timeout_s} s; last frames {[f.name for f in seen[-5:]]}"
    )


def test_lockstep_node_takes_its_period_from_the_gain_file_and_reports_at_exit(tmp_path, hub, secret_file):
    """T_s = 0.5 ms, T_c = 10 ms, stale after 30 ms: DG2, heard once at time 0, is still live
    at tick 60 and stale from tick 61 (with a 1 ms time base it would be stale from tick 31).
    A PlantSync stop before tick 60 and a restart before tick 61 make the node publish its
    status (state changes) exactly at those ticks."""
    gains = make_gains(control_period_s=0.5e-3, consensus_period_s=10e-3)
    stale_tick = round(gains.timeouts.stale_link_s / gains.timing.control_period_s) + 1
    assert stale_tick == 61
    path, report = tmp_path / "node1.json", tmp_path / "report.json"
    path.write_bytes(encode(gains))
    argv = ["node", "--id", "1", "--gains", str(path), "--mode", "lockstep", "--report", str(report)]
    bus_args = ["--interface", "dcmg-loopback", "--channel", hub.channel, "--secret-file", str(secret_file)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "dcmg", *argv, *bus_args], stderr=subprocess.PIPE, text=True
    )
    wire, seen = Wire(), []
    tester = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    auth = AuthTester(wire, tester)
    try:
        _wait_for(tester, wire, "DG1_Status", seen, START_S, State=NodeState.READY)
        auth.send("PlantStatus", {"SimTime": 0.0, "GridHash": int(GRID_HASH[:8], 16)})
        auth.send("DG2_Consensus", {"PerUnitCurrent": 0.9, "Seq": 0})
        status_at = {}
        for tick in range(1, stale_tick + 1):
            if tick in (stale_tick - 1, stale_tick):
                running = int(tick == stale_tick)
                auth.send("PlantSync", {"Running": running, "Mode": 0, "Tick": tick})
            auth.send("DG1_Measurement", {"Voltage": 48.0, "Current": 12.8, "Tick": tick})
            mark = len(seen)
            _wait_for(tester, wire, "DG1_Command", seen, 30.0, Tick=tick)
            statuses = [f for f in seen[mark:] if f.name == "DG1_Status"]
            if statuses:  # a tick's status follows its command: the previous tick's
                status_at[tick - 1] = statuses[-1].signals
        status_at[stale_tick] = _wait_for(
            tester, wire, "DG1_Status", seen, 30.0, State=NodeState.RUNNING
        ).signals
        before, after = status_at[stale_tick - 1], status_at[stale_tick]
        assert before["State"] == NodeState.READY and before["FaultNeighbourStale"] == 0
        assert after["State"] == NodeState.RUNNING and after["FaultNeighbourStale"] == 1
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        tester.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "node 1: stopped after 61 ticks" in err  # the log line stays
    data = json.loads(report.read_text())
    assert set(data) == {
        "node_id",
        "state",
        "faults",
        "counters",
        "gain_version",
        "gain_bank",
        "uds",
        "authenticated",
        "refused_frames",
        "cpu_s",
    }
    assert 0 < data["cpu_s"] < 60  # the process's CPU time while it served [s]
    assert data["authenticated"] is True and data["counters"]["mac_refused"] == 0
    assert data["node_id"] == 1 and data["state"] == "STOPPED" and data["gain_version"] == 7
    assert "NEIGHBOUR_STALE" in data["faults"]
    assert set(data["counters"]) == {f.name for f in dataclasses.fields(NodeCounters)}
    assert data["counters"]["ticks"] == data["counters"]["commands_sent"] == stale_tick
