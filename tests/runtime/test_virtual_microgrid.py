"""The virtual microgrid over CAN: deterministic in lockstep, equal to the reference
simulation, supervised (a dead node is reported, nothing is left behind), decodable logs."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from dcmg.cli import main
from dcmg.contract.gainfile import decode, encode
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.can_log import HIL, MICROGRID
from dcmg.runtime.gain_files import load_gain_dir
from dcmg.runtime.launcher import run_microgrid
from dcmg.runtime.run_result import RunResult
from dcmg.simulation.reference import simulate
from tests.runtime.conftest import UP_DURATION_S

DURATION = 1.2  # covers the paper scenario's first event (1 s)


@pytest.fixture(scope="module")
def gains_dir(default_gains_dir):
    """The session's `dcmg design` of the default grid (tests/conftest.py), read only."""
    return default_gains_dir


def _run(gains_dir: Path, run_dir: Path) -> RunResult:
    return run_microgrid(
        grid_spec=None,
        gains_dir=gains_dir,
        scenario="builtin:paper_10s",
        run_dir=run_dir,
        duration_s=DURATION,
        recording_id="test-run",  # the nodes record their internals, the integrator among them
    )


@pytest.fixture(scope="module")
def two_runs(gains_dir, tmp_path_factory):
    return _run(gains_dir, tmp_path_factory.mktemp("run1")), _run(gains_dir, tmp_path_factory.mktemp("run2"))


def test_lockstep_runs_are_identical(two_runs):
    a, b = (r.traces for r in two_runs)
    for key in ("V_V", "I_t_A", "command_V", "applied_V", "I_line_A", "integrator_Vs"):
        assert np.array_equal(getattr(a, key), getattr(b, key)), key
    assert a.V_V.shape == (round(DURATION / 1e-3), 4)
    for r in two_runs:  # the processes' recordings are in run.rrd; their parts are not kept twice
        assert (r.run_dir / "run.rrd").exists() and not (r.run_dir / "rrd_parts").exists()


def test_lockstep_run_equals_the_reference_simulation(two_runs, gains_dir):
    run = two_runs[0].traces
    grid = builtin_grid()
    scenario = load_scenario("builtin:paper_10s").truncated(DURATION)
    ref = simulate(grid, load_gain_dir(grid, gains_dir), scenario).traces
    for key in ("V_V", "I_t_A", "command_V", "applied_V", "integrator_Vs"):
        np.testing.assert_allclose(getattr(run, key), getattr(ref, key), rtol=1e-9, atol=0, err_msg=key)
    assert np.abs(run.integrator_Vs).max() > 0.1  # the nodes' integrators, not a column of zeros
    assert run.event_ticks == ref.event_ticks


def test_every_process_reports_and_the_hub_saw_what_the_log_holds(two_runs):
    run = two_runs[0]
    assert run.missing == ()
    assert [n.node_id for n in run.nodes] == [1, 2, 3, 4]
    assert all(n.counters["ticks"] == run.plant.ticks for n in run.nodes)
    assert run.plant.ticks == round(DURATION / 1e-3) and run.plant.missed_commands == 0
    assert run.hub is not None and all(h.dropped == 0 for h in run.hub)
    assert {h.label: h.frames for h in run.hub} == {b.label: b.frames_in_log for b in run.buses}
    assert all(0 < b.frames <= b.frames_in_log for b in run.buses)
    assert {b.label: b.role for b in run.buses} == {"hil": HIL, "can": MICROGRID}


def test_the_can_log_decodes_with_cantools(two_runs):
    log = two_runs[0].run_dir / "can.log"
    from dcmg.dbc import dbc_path

    with open(log, "rb") as fh:
        out = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", str(dbc_path())],
            stdin=fh,
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        ).stdout
    frames = sum(1 for line in log.read_text().splitlines() if line.strip())
    decoded = out.count(" ::")
    assert frames > 5000 and decoded == frames
    assert "DG1_Measurement(" in out and "DG1_Command(" in out and "PlantStatus(" in out
    assert "Unknown frame id" not in out


def test_demo_runs_design_and_the_grid_over_can(tmp_path, capsys):
    assert main(["demo", "--duration", "0.3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "design dissipative for grid 'paper_4dg': certified" in out
    assert "virtual microgrid 'paper_4dg', scenario 'paper_10s', lockstep:" in out
    assert "node-steps/s" in out and "worst steady-state voltage error" in out
    for name in (
        "design/node1.json",
        "design/report.md",
        "run/can.log",
        "run/summary.json",
        "run/run.png",
        "run/metrics.md",
    ):
        assert (tmp_path / name).exists(), name


def test_up_leaves_a_rerun_recording_with_every_entity(gains_dir, default_up_run):
    """On the session's ``dcmg up`` run (tests/runtime/conftest.py, at 250 kbit/s)."""
    from dcmg.runtime.recording import BLUEPRINT_ORIGINS, entity_rows, graph_edges, scalar_series

    run = default_up_run.folder
    rows = entity_rows(run / "run.rrd")
    ticks = round(UP_DURATION_S / 1e-3)
    for i in range(1, 5):
        for base in ("/voltage", "/per_unit", "/current", "/command", "/applied"):
            assert rows[f"{base}/dg{i}"] == ticks, (base, i)
        for inner in ("integrator", "u_L", "u_G", "u_unlimited", "saturated", "state", "rejected"):
            assert rows[f"/node/dg{i}/{inner}"] == ticks, (inner, i)
    for k in range(1, 5):
        assert rows[f"/line_current/line{k}"] == ticks
    assert rows["/events"] == 1  # the 1 s event of the paper scenario
    assert rows["/bus/can/load"] > 5 and rows["/bus/hil/frames_per_s"] > 5
    # Every link a node listens on, as its gain file says (the sharing layer: both ways).
    grid = builtin_grid()
    expected = {
        (f"DG{other.node_id}", f"DG{g.node_id}")
        for g in load_gain_dir(grid, gains_dir)
        for other in (*g.in_neighbours, *g.secondary_neighbours)
    }
    assert len(expected) >= 2 and graph_edges(run / "run.rrd", "/topology/communication") == expected
    assert graph_edges(run / "run.rrd", "/topology/physical") == {
        (f"DG{ln.from_dg}", f"DG{ln.to_dg}") for ln in grid.line
    }
    # The blueprint only references entity paths that exist.
    for origin, _title in BLUEPRINT_ORIGINS:
        assert any(path == origin or path.startswith(origin + "/") for path in rows), origin
    assert (run / "run.rbl").stat().st_size > 0
    import can

    per_bus = Counter(m.channel for m in can.LogReader(str(run / "can.log")))
    for ext in (".asc", ".blf"):  # each bus its own channel: the HIL link 1, the microgrid bus 2
        vector = Counter(m.channel for m in can.LogReader(str(run / f"can{ext}")))
        assert vector == {0: per_bus["hil"], 1: per_bus["can"]}, ext
    out = default_up_run.out
    assert "watch with: python -m can.logger -i dcmg-loopback -c /" in default_up_run.err
    assert "rerun recording" in out
    assert "HIL I/O link hil" in out and "microgrid bus can" in out
    assert "% of 250 kbit/s" in out and "500 kbit/s" not in out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["not_reported"] == [] and len(summary["nodes"]) == 4
    # The integrator column is the nodes' own record, as the merged recording holds it.
    first = summary["metrics"]["windows"][0]
    for i, d in enumerate(first["dgs"], start=1):
        ticks, values = scalar_series(run / "run.rrd", f"/node/dg{i}/integrator")
        in_window = ticks < round(first["end_s"] / 1e-3)
        assert d["peak_integrator_Vs"] == pytest.approx(np.abs(values[in_window]).max(), rel=1e-12)
        assert d["peak_integrator_Vs"] > 0.0


def _af_can_available() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return True


@pytest.mark.skipif(_af_can_available(), reason="this host has SocketCAN: the error path is not reachable")
def test_up_on_socketcan_without_af_can_is_an_error_line_and_leaves_nothing(gains_dir, tmp_path, capsys):
    out = tmp_path / "sc"
    argv = ["up", "--gains", str(gains_dir), "--interface", "socketcan", "--out", str(out)]
    assert main([*argv, "--channel", "vcan1", "--hil-channel", "vcan0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot open CAN bus 'vcan0' with python-can interface 'socketcan'"), err
    assert "Traceback" not in err
    assert not out.exists()  # no empty run folder, no rrd_parts/
    assert main(argv) == 2
    assert "expected a microgrid bus channel (--channel, e.g. vcan1), found none" in capsys.readouterr().err
    assert not out.exists()


def test_up_and_plant_refuse_gain_files_with_another_control_period(gains_dir, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    shutil.copytree(gains_dir, mixed)
    node2 = decode((mixed / "node2.json").read_bytes())
    timing = node2.timing.model_copy(update={"control_period_s": 5e-4})
    (mixed / "node2.json").write_bytes(encode(node2.model_copy(update={"timing": timing})))
    message = (
        "error: gains: node 2's control period: expected 0.001 s (as node 1's gain file), found 0.0005 s"
    )
    assert main(["up", "--gains", str(mixed), "--out", str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err.startswith(message)
    assert not (tmp_path / "run").exists()
    assert main(["plant", "--gains", str(mixed), "--interface", "virtual", "--out", str(tmp_path / "p")]) == 2
    assert capsys.readouterr().err.startswith(message)


def test_realtime_mode_paces_by_the_wall_clock(gains_dir, tmp_path, capsys):
    run = tmp_path / "rt"
    argv = [
        "up",
        "--gains",
        str(gains_dir),
        "--mode",
        "realtime",
        "--time-scale",
        "0.2",
        "--max-missed-pct",
        "100",
    ]
    assert main([*argv, "--duration", "0.2", "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["mode"] == "realtime" and summary["ticks"] == 200
    # The plant waits for each tick's deadline: 200 ticks of 1 ms at a fifth of real time
    # cannot end before 1 s (a lower bound by construction; no upper bound on a loaded host).
    assert summary["run_wall_s"] >= 0.2 / 0.2
    # the CPU latency request of real time's default: held where the OS takes it, else the reason
    from tests.runtime.test_cpu_latency import held_by_default

    assert summary["cpu_latency_request"].startswith(held_by_default())
    assert summary["supervision"]["cpu_latency"] == summary["cpu_latency_request"]
    assert "realtime" in capsys.readouterr().out


def test_realtime_loops_run_at_the_fifo_priority_asked_for_or_the_run_is_refused_first(
    gains_dir, tmp_path, capsys
):
    """``--rt-priority``: where the OS allows SCHED_FIFO the plant's loop reports it ran so
    (plant.json) and the run is whole; where it does not, nothing starts and the error says
    what the OS needs. Lockstep refuses it by name either way."""
    from dcmg.runtime.priority import PriorityRefused, check_priority

    argv = ["up", "--gains", str(gains_dir), "--duration", "0.1", "--no-recording", "--no-plot"]
    assert main([*argv, "--rt-priority", "10", "--out", str(tmp_path / "lock")]) == 2
    assert "--rt-priority: expected --mode realtime, found 'lockstep'" in capsys.readouterr().err
    assert not (tmp_path / "lock").exists()
    try:
        check_priority(10)
    except PriorityRefused:
        allowed = False
    else:
        allowed = True
    run = tmp_path / "rt"
    code = main([*argv, "--mode", "realtime", "--time-scale", "0.5", "--max-missed-pct", "100",
                 "--rt-priority", "10", "--out", str(run)])  # fmt: skip
    if not allowed:
        assert code == 2 and "the OS refused SCHED_FIFO" in capsys.readouterr().err
        assert not run.exists()
        return
    assert code == 0
    plant = json.loads((run / "plant.json").read_text())
    # the nodes at N, the hub at N + 1, the plant at N + 2: it keeps its schedule over them
    assert plant["scheduling"] == "SCHED_FIFO 12" and plant["ticks"] == 100
    assert json.loads((run / "summary.json").read_text())["scheduling"] == "SCHED_FIFO 12"
    assert "plant loop at SCHED_FIFO 12" in capsys.readouterr().out
