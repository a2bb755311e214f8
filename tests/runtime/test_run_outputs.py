"""What ``dcmg up`` leaves, checked against the recorded data itself: every metrics column
recomputed from the plant's trace and the nodes' recordings, the Vector logs back to
candump with one channel per bus, and ``dcmg report`` (the compose stack's post-processing)
giving the same figures from the same folder with the logs split per bus."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dcmg.cli import main
from dcmg.physics.grid import builtin_grid
from dcmg.runtime.gain_files import load_gain_dir
from dcmg.runtime.log_formats import read_log, write_log
from dcmg.runtime.recording import scalar_series
from tests.runtime.conftest import UP_BITRATE_BPS, UP_DURATION_S

DURATION = UP_DURATION_S  # the paper scenario's first event (1 s) and 0.2 s after it
T_S = 1e-3


@pytest.fixture(scope="module")
def gains_dir(default_gains_dir):
    """The session's `dcmg design` of the default grid (tests/conftest.py), read only."""
    return default_gains_dir


@pytest.fixture(scope="module")
def run(default_up_run) -> Path:
    """The session's ``dcmg up`` folder (tests/runtime/conftest.py), read only."""
    return default_up_run.folder


def _expected_window(trace, integrator, V_ref, rated_A, a: int, b: int) -> tuple[list[dict], float, float]:
    """The metrics of ticks [a, b) as their definitions state them (simulation/metrics.py)."""
    dgs = []
    for i in range(V_ref.size):
        err = trace["V_V"][a:b, i] - V_ref[i]
        tail = max(1, (b - a) // 10)
        final = err[-tail:].mean()
        outside = np.flatnonzero(np.abs(err - final) > max(0.02 * abs(err[0] - final), 0.05))
        dgs.append(
            {
                "steady_error_V": np.abs(err[-tail:]).mean(),
                "peak_deviation_V": np.abs(err).max(),
                "settling_time_s": (outside[-1] + 1) * T_S if outside.size else 0.0,
                "overshoot_V": (err - final).max(),
                "undershoot_V": (err - final).min(),
                "saturated_s": trace["saturated"][a:b, i].sum() * T_S,
                "peak_integrator_Vs": np.abs(integrator[a:b, i]).max(),
            }
        )
    pu = trace["I_t_A"][b - 1] / rated_A
    return dgs, float(pu.max() - pu.min()), float(abs(trace["V_V"][b - 1].mean() - V_ref.mean()))


def test_every_metrics_column_is_what_the_recorded_data_gives(run, gains_dir):
    gains = load_gain_dir(builtin_grid(), gains_dir)
    V_ref = np.array([g.operating_point.V_ref_V for g in gains])
    rated = np.array([g.operating_point.rated_current_A for g in gains])
    trace = np.load(run / "plant_trace.npz")
    K = trace["V_V"].shape[0]
    integrator = np.full((K, len(gains)), np.nan)
    for col, g in enumerate(gains):
        ticks, values = scalar_series(run / "run.rrd", f"/node/dg{g.node_id}/integrator")
        integrator[ticks, col] = values
    assert np.isfinite(integrator).all()
    windows = json.loads((run / "summary.json").read_text())["metrics"]["windows"]
    bounds = [0, *sorted({int(k) for k, _ in trace["events"] if k > 0}), K]
    assert len(windows) == len(bounds) - 1 == 2
    for w, a, b in zip(windows, bounds, bounds[1:], strict=False):
        dgs, spread, mean_error = _expected_window(trace, integrator, V_ref, rated, a, b)
        assert w["sharing_spread"] == pytest.approx(spread, rel=1e-12, abs=1e-15)
        assert w["mean_voltage_error"] == pytest.approx(mean_error, rel=1e-12, abs=1e-15)
        for got, want in zip(w["dgs"], dgs, strict=True):
            for column, value in want.items():
                assert got[column] == pytest.approx(value, rel=1e-12, abs=1e-15), (
                    w["label"],
                    got["dg"],
                    column,
                )
        assert any(d["peak_integrator_Vs"] > 0 for d in w["dgs"])  # a column of zeros would fail
    overshoot = [d["overshoot_V"] for d in windows[1]["dgs"]]
    assert all(v >= 0 for v in overshoot) and all(d["undershoot_V"] <= 0 for d in windows[1]["dgs"])


def test_the_run_s_vector_logs_go_back_to_candump_one_channel_per_bus(run, tmp_path):
    original = [
        (m.channel, round(m.timestamp, 6), m.arbitration_id, bytes(m.data)) for m in read_log(run / "can.log")
    ]
    assert {c for c, *_ in original} == {"hil", "can"}
    blf, back = tmp_path / "from_asc.blf", tmp_path / "back.log"
    write_log(read_log(run / "can.asc"), blf)
    write_log(read_log(blf), back)
    numbers = {"hil": "can0", "can": "can1"}  # the HIL link is ASC channel 1, the microgrid bus 2
    again = [(m.channel, round(m.timestamp, 6), m.arbitration_id, bytes(m.data)) for m in read_log(back)]
    assert again == [(numbers[c], t, i, d) for c, t, i, d in original]


def test_report_rebuilds_the_run_folder_from_per_bus_logs(run, gains_dir, tmp_path, capsys):
    folder = tmp_path / "compose"
    folder.mkdir()
    for name in ("plant.json", "plant_trace.npz", *(f"node{n}.report.json" for n in range(1, 5))):
        shutil.copy(run / name, folder / name)
    shutil.copytree(run / "rrd_parts", folder / "rrd_parts")
    (folder / "rrd_parts" / "bus.rrd").unlink()
    lines = (run / "can.log").read_text().splitlines(keepends=True)
    for bus in ("hil", "can"):
        (folder / f"bus-{bus}.log").write_text("".join(line for line in lines if f") {bus} " in line))
    argv = ["report", str(folder), "--gains", str(gains_dir), "--duration", str(DURATION)]
    argv += ["--bitrate", str(UP_BITRATE_BPS)]  # as the run was made
    argv += ["--interface", "dcmg-loopback", "--channel", "/bus/can.sock", "--hil-channel", "/bus/hil.sock"]
    argv += [
        "--log",
        str(folder / "bus-hil.log"),
        "--log",
        str(folder / "bus-can.log"),
        "--recording-id",
        "x",
    ]
    assert main(argv) == 0
    # the same frames; joined in timestamp order (the launcher's logger writes them as they
    # arrive from the two buses' sockets, which may interleave them a few µs out of order)
    joined = (folder / "can.log").read_text().splitlines()
    assert sorted(joined) == sorted(line.rstrip("\n") for line in lines)
    stamps = [float(line.split(")")[0][1:]) for line in joined]
    assert stamps == sorted(stamps)
    mine, theirs = (json.loads((f / "summary.json").read_text())["metrics"] for f in (folder, run))
    assert mine == theirs
    for name in ("run.png", "run.rrd", "run.rbl", "can.asc", "can.blf", "metrics.md"):
        assert (folder / name).stat().st_size > 0, name
    assert "microgrid bus can" in capsys.readouterr().out


def test_a_run_without_recording_or_plot_writes_the_rest_and_the_same_trace(run, gains_dir, tmp_path, capsys):
    """``--no-recording --no-plot`` (small or emulated hosts): no process writes a rerun
    recording and there is no run.png, the rest of the folder is there, and the lockstep
    trace is the one the recorded run had, bit for bit, over the ticks both ran."""
    out = tmp_path / "bare"
    argv = ["up", "--gains", str(gains_dir), "--duration", "0.1", "--out", str(out)]
    out.mkdir()
    for name in ("run.png", "run.rrd", "run.rbl"):  # an earlier run's, in the same folder: not this one's
        shutil.copy(run / name, out / name)
    assert main([*argv, "--no-recording", "--no-plot"]) == 0
    printed = capsys.readouterr().out
    assert "no plot" in printed and "no rerun recording" in printed and "not reported" not in printed
    assert json.loads((out / "summary.json").read_text())["not_reported"] == []
    for absent in ("run.png", "run.rrd", "run.rbl", "rrd_parts"):
        assert not (out / absent).exists(), absent
    for name in ("summary.json", "metrics.md", "can.log", "can.asc", "can.blf", "plant_trace.npz"):
        assert (out / name).stat().st_size > 0, name
    bare, full = np.load(out / "plant_trace.npz"), np.load(run / "plant_trace.npz")
    k = bare["V_V"].shape[0]
    assert k == 100
    for key in ("V_V", "I_t_A", "command_V", "applied_V"):
        assert np.array_equal(bare[key], full[key][:k]), key
