"""Supervision and fault injection over a lockstep microgrid: every case ends with every
process gone, every frame in the CAN log and its survival figures in the result."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from dcmg.runtime.launcher import RunFailed, run_microgrid
from dcmg.runtime.loopback import read_capture
from dcmg.runtime.run_result import RunResult, tolerance_violations
from tests.harness import wait_for


@pytest.fixture(scope="module")
def gains_dir(default_gains_dir):
    """The session's `dcmg design` of the default grid (tests/conftest.py), read only."""
    return default_gains_dir


def _scenario(tmp_path: Path, duration_s: float, events: str) -> str:
    path = tmp_path / "faults.toml"
    path.write_text(f'name = "faults"\nduration_s = {duration_s}\n{events}', encoding="utf-8")
    return str(path)


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmd and int(entry.name) != os.getpid():
                pids.append(int(entry.name))
    return pids


def _log_holds_every_frame(run: RunResult) -> None:
    """Every frame the hub forwarded (after the faults in flight) is in the CAN log."""
    assert run.hub is not None and all(h.dropped == 0 for h in run.hub)
    assert {h.label: h.frames for h in run.hub} == {b.label: b.frames_in_log for b in run.buses}


def test_a_killed_node_is_restarted_and_rejoins(gains_dir, tmp_path):
    events = '[[event]]\nt_s = 0.3\nfault = "kill"\ndgs = [2]\n'
    run = run_microgrid(
        grid_spec=None,
        gains_dir=gains_dir,
        scenario=_scenario(tmp_path, 1.0, events),
        run_dir=tmp_path / "run",
        restart_nodes=1,
    )
    sup = run.supervision
    assert [(d.process, d.code) for d in sup.deaths] == [("node2", -signal.SIGKILL)]
    assert [r.process for r in sup.restarts] == ["node2"] and sup.gone == ()
    assert run.plant.ticks == 1000
    [(node, start, end)] = run.plant.absences
    # the lockstep plant held itself before tick 300 for the kill: it is exactly that tick's
    assert node == 2 and start == 300 and end is not None  # it came back before the end
    # every tick of the absence went without node 2's on-time command: the plant's account
    # splits them into missed ones and the one applied a tick late when it came back
    assert run.plant.missed_by_node[2] == end - start
    assert run.plant.missed_commands + run.plant.late_commands == end - start
    assert {n.node_id for n in run.nodes} == {1, 2, 3, 4}  # the restarted node reported
    _log_holds_every_frame(run)
    assert _processes_mentioning(str(tmp_path)) == []


def test_a_dead_node_beyond_the_restart_policy_leaves_a_degraded_run_out_of_tolerance(gains_dir, tmp_path):
    events = '[[event]]\nt_s = 0.5\nfault = "kill"\ndgs = [3]\n'
    run = run_microgrid(
        grid_spec=None, gains_dir=gains_dir, scenario=_scenario(tmp_path, 0.6, events), run_dir=tmp_path / "r"
    )
    assert run.supervision.gone == ("node3",) and run.plant.ticks == 600
    [(node, start, end)] = run.plant.absences
    # executed at exactly its tick (a kill 100 ticks before the end used to miss the run
    # now and then: the launcher polls every 50 ms, the lockstep plant ran on)
    assert node == 3 and start == 500 and end is None and run.plant.missed_by_node[3] == 100
    assert (tmp_path / "r" / "plant_trace.npz").exists()
    assert any("node3 died and was not restarted" in v for v in tolerance_violations(run))
    _log_holds_every_frame(run)
    assert _processes_mentioning(str(tmp_path)) == []


def test_a_killed_plant_fails_the_run_and_leaves_what_could_be_written(gains_dir, tmp_path):
    events = '[[event]]\nt_s = 0.2\nfault = "kill"\nprocess = "plant"\n'
    run_dir = tmp_path / "r"
    with pytest.raises(RunFailed, match=r"(?s)plant exited with code -9.*the plant wrote no plant\.json"):
        run_microgrid(
            grid_spec=None, gains_dir=gains_dir, scenario=_scenario(tmp_path, 0.5, events), run_dir=run_dir
        )
    sup = json.loads((run_dir / "supervision.json").read_text())
    assert sup["deaths"][0]["process"] == "plant" and sup["plant_code"] == -signal.SIGKILL
    assert all((run_dir / f"node{i}.report.json").exists() for i in (1, 2, 3, 4))
    assert (run_dir / "can.log").stat().st_size > 0 and (run_dir / "hub.json").exists()
    assert _processes_mentioning(str(tmp_path)) == []


def test_the_plant_stopped_for_two_seconds_costs_no_command(gains_dir, tmp_path):
    events = '[[event]]\nt_s = 0.2\nfault = "stop"\nprocess = "plant"\nstop_wall_s = 2.0\n'
    run = run_microgrid(
        grid_spec=None, gains_dir=gains_dir, scenario=_scenario(tmp_path, 0.5, events), run_dir=tmp_path / "r"
    )
    [act] = run.supervision.actions
    assert (act.kind, act.process, act.stop_wall_s) == ("stop", "plant", 2.0)
    assert run.plant.ticks == 500 and run.plant.missed_commands == 0
    assert all(n.state != "FAULT" for n in run.nodes) and tolerance_violations(run) == ()
    _log_holds_every_frame(run)
    assert _processes_mentioning(str(tmp_path)) == []


def test_five_percent_loss_of_consensus_frames_is_survived_and_counted(gains_dir, tmp_path):
    events = (
        '[[event]]\nt_s = 0.2\nfault = "drop"\nmessage = "DG*_Consensus"\nprobability = 0.05\n'
        "fault_s = 0.6\nseed = 7\n"
    )
    run = run_microgrid(
        grid_spec=None, gains_dir=gains_dir, scenario=_scenario(tmp_path, 1.0, events), run_dir=tmp_path / "r"
    )
    [rule] = [f for h in run.hub for f in h.faults if f["matched"]]
    assert rule["kind"] == "drop" and rule["matched"] == 4 * 60  # 4 nodes × 60 rounds in 0.6 s
    assert 0 < rule["acted"] < rule["matched"] / 4
    assert run.plant.missed_commands == 0 and tolerance_violations(run) == ()
    _log_holds_every_frame(run)
    assert _processes_mentioning(str(tmp_path)) == []


def test_sigterm_to_dcmg_up_stops_every_process_and_writes_the_summary(gains_dir, tmp_path):
    out = tmp_path / "run"
    argv = [
        sys.executable,
        "-m",
        "dcmg",
        "up",
        "--gains",
        str(gains_dir),
        "--duration",
        "60",
        "--out",
        str(out),
    ]
    err = tmp_path / "up.err"
    with err.open("wb") as stderr:
        up = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr)
        # the second PlantSync opens tick 1: tick 0 is whole, so the plant has a tick to report (a
        # SIGTERM between the first PlantSync and the end of tick 0 is "stopped before its first tick");
        # the hub's capture of the HIL link shows it (can.log is written from it at the end)
        wait_for(
            lambda: _plant_syncs(out / "capture" / "hil.cap") >= 2,
            "the plant's first whole tick",
            timeout_s=180,
        )
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=180) == 128 + signal.SIGTERM
    summary = json.loads((out / "summary.json").read_text())
    assert summary["supervision"]["interrupted"] == "SIGTERM" and summary["plant_interrupted"]
    assert 0 < summary["ticks"] < 60_000
    assert sum(h["frames"] for h in summary["hub"]) == sum(
        b["frames_in_log"] for b in summary["bus"].values()
    )
    sock_dir = re.search(r"channel (\S+)/can\.sock", err.read_text()).group(1)
    assert not Path(sock_dir).exists()
    assert _processes_mentioning(str(out)) == []


def _plant_syncs(capture: Path) -> int:
    """PlantSync frames (id 0x80) in a hub's capture so far (0 before it exists)."""
    try:
        return sum(m.arbitration_id == 0x80 for m in read_capture(capture, "hil"))
    except FileNotFoundError:
        return 0


def _text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""
