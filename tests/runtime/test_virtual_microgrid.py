"""The virtual microgrid over CAN: deterministic in lockstep, equal to the reference
simulation, supervised (a dead node is reported, nothing is left behind), decodable logs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dcmg.cli import main
from dcmg.cli.simulate import load_gain_dir
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.launcher import RunFailed, run_microgrid
from dcmg.simulation.reference import simulate

DURATION = 1.2  # covers the paper scenario's first event (1 s)


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains")
    assert main(["design", "--out", str(out), "--samples", "2000", "--quiet"]) == 0
    return out


def _run(gains_dir: Path, run_dir: Path) -> dict:
    run_microgrid(
        grid_spec=None,
        gains_dir=gains_dir,
        scenario="builtin:paper_10s",
        run_dir=run_dir,
        node_ids=[1, 2, 3, 4],
        duration_s=DURATION,
    )
    return dict(np.load(run_dir / "plant_trace.npz"))


@pytest.fixture(scope="module")
def two_runs(gains_dir, tmp_path_factory):
    return _run(gains_dir, tmp_path_factory.mktemp("run1")), _run(gains_dir, tmp_path_factory.mktemp("run2"))


def test_lockstep_runs_are_identical(two_runs):
    a, b = two_runs
    for key in ("V_V", "I_t_A", "command_V", "applied_V", "I_line_A"):
        assert np.array_equal(a[key], b[key]), key
    assert a["V_V"].shape == (round(DURATION / 1e-3), 4)


def test_lockstep_run_equals_the_reference_simulation(two_runs, gains_dir):
    run, _ = two_runs
    grid = builtin_grid()
    scenario = load_scenario("builtin:paper_10s").truncated(DURATION)
    ref = simulate(grid, load_gain_dir(grid, gains_dir), scenario).traces
    for key, ref_key in (
        ("V_V", "V_V"),
        ("I_t_A", "I_t_A"),
        ("command_V", "command_V"),
        ("applied_V", "applied_V"),
    ):
        np.testing.assert_allclose(run[key], getattr(ref, ref_key), rtol=1e-9, atol=0, err_msg=key)
    assert [tuple(e) for e in run["events"]] == [tuple(e) for e in ref.event_ticks]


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


def test_a_killed_node_is_reported_and_nothing_is_left_behind(gains_dir, tmp_path):
    run_dir = tmp_path / "killed"
    with pytest.raises(RunFailed, match=r"node2 exited with code -9 during the run"):
        run_microgrid(
            grid_spec=None,
            gains_dir=gains_dir,
            scenario="builtin:paper_10s",
            run_dir=run_dir,
            node_ids=[1, 2, 3, 4],
            duration_s=30.0,
            kill_node_after_s=(2, 1.5),
        )
    assert _processes_mentioning(str(gains_dir)) == []


def test_the_can_log_decodes_with_cantools(two_runs, gains_dir, tmp_path):
    run_dir = tmp_path / "log"
    _run(gains_dir, run_dir)
    log = run_dir / "can.log"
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


def test_up_leaves_a_rerun_recording_with_every_entity(gains_dir, tmp_path, capsys):
    from dcmg.runtime.recording import BLUEPRINT_ORIGINS, entity_rows

    run = tmp_path / "up"
    assert main(["up", "--gains", str(gains_dir), "--duration", str(DURATION), "--out", str(run)]) == 0
    rows = entity_rows(run / "run.rrd")
    ticks = round(DURATION / 1e-3)
    for i in range(1, 5):
        for base in ("/voltage", "/per_unit", "/current", "/command", "/applied"):
            assert rows[f"{base}/dg{i}"] == ticks, (base, i)
        for inner in ("integrator", "u_L", "u_G", "u_unlimited", "saturated", "state", "rejected"):
            assert rows[f"/node/dg{i}/{inner}"] == ticks, (inner, i)
    for k in range(1, 5):
        assert rows[f"/line_current/line{k}"] == ticks
    assert rows["/events"] == 1  # the 1 s event of the paper scenario
    assert rows["/bus/can/load"] > 5 and rows["/bus/hil/frames_per_s"] > 5
    assert rows["/topology/physical"] >= 1 and rows["/topology/communication"] >= 1
    # The blueprint only references entity paths that exist.
    for origin, _title in BLUEPRINT_ORIGINS:
        assert any(path == origin or path.startswith(origin + "/") for path in rows), origin
    assert (run / "run.rbl").stat().st_size > 0
    import can

    n_log = sum(1 for _ in can.LogReader(str(run / "can.log")))
    assert sum(1 for _ in can.LogReader(str(run / "can.asc"))) == n_log
    assert sum(1 for _ in can.LogReader(str(run / "can.blf"))) == n_log
    assert "rerun recording" in capsys.readouterr().out


def test_realtime_mode_paces_by_the_wall_clock(gains_dir, tmp_path, capsys):
    import json
    import time as _time

    run = tmp_path / "rt"
    t0 = _time.monotonic()
    assert (
        main(
            [
                "up",
                "--gains",
                str(gains_dir),
                "--mode",
                "realtime",
                "--time-scale",
                "0.2",
                "--duration",
                "0.2",
                "--out",
                str(run),
            ]
        )
        == 0
    )
    plant = json.loads((run / "plant.json").read_text())
    assert plant["ticks"] == 200
    assert plant["wall_s"] >= 0.2 / 0.2 * 0.95  # 0.2 s simulated at 1/5 speed takes ~1 s
    assert plant["missed_commands"] < 200  # nodes keep up with most ticks
    assert _time.monotonic() - t0 < 60
    assert "realtime" in capsys.readouterr().out
