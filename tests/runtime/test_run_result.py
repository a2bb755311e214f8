"""Reading a run folder: every process's report as data, what is missing named, the metrics
computed from what was recorded (the files here are written by the test, as the plant, the
nodes and the hub write them)."""

from __future__ import annotations

import io
import json
from collections import Counter

import can
import numpy as np
import pytest

from dcmg.contract.gainfile import Timing
from dcmg.contract.wire import Wire
from dcmg.physics.grid import builtin_grid, grid_hash, with_design
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.can_log import HIL, MICROGRID, SHARED
from dcmg.runtime.gain_files import GainMismatch, control_period_s
from dcmg.runtime.launcher import BusSetup
from dcmg.runtime.recording import ProcessRecorder
from dcmg.runtime.run_result import RunFolder, RunFolderError, read_node_report, read_run
from dcmg.simulation.metrics import compute_metrics, metrics_table
from tests.firmware_sim.conftest import make_gains

K, EVENT_TICK, PERIOD_S = 400, 200, 1e-3


@pytest.fixture
def grid():
    return builtin_grid()


@pytest.fixture
def gains(grid):
    return tuple(make_gains(node_id=d.id, neighbours=(), grid_hash=grid_hash(grid)) for d in grid.dg)


def _voltage_error() -> np.ndarray:
    """Window 0: a +0.6 V peak and a −0.2 V dip about a final 0; window 1: 0.3 V, a −0.5 V
    dip, then a final +0.1 V."""
    err = np.zeros(K)
    err[50], err[60] = 0.6, -0.2
    err[EVENT_TICK:250], err[250:] = 0.3, 0.1
    err[210] = -0.5
    return err


def _write_plant(folder: RunFolder, gains) -> None:
    V = np.array([g.operating_point.V_ref_V for g in gains]) + _voltage_error()[:, None]
    I = np.full_like(V, 12.0)
    buf = io.BytesIO()
    np.savez(
        buf,
        t_s=np.arange(K) * PERIOD_S,
        V_V=V,
        I_t_A=I,
        I_line_A=np.zeros((K, 4)),
        command_V=V,
        applied_V=V,
        saturated=np.zeros_like(V, dtype=bool),
        events=np.array([[EVENT_TICK, 0]]),
    )
    folder.plant_trace.write_bytes(buf.getvalue())
    report = {"ticks": K, "wall_s": 2.0, "missed_commands": 3, "late_commands": 1}
    folder.plant_report.write_text(json.dumps(report))


def _write_node(folder: RunFolder, node_id: int, integrator: np.ndarray) -> None:
    report = {
        "node_id": node_id,
        "state": "RUNNING",
        "faults": ["NEIGHBOUR_STALE"] if node_id == 2 else [],
        "counters": {"ticks": K, "meas_rejected": node_id, "consensus_rejected": 1, "commands_sent": K},
        "gain_version": 7,
    }
    folder.node_report(node_id).write_text(json.dumps(report))
    rec = ProcessRecorder(folder.node_rrd(node_id), "test-run", PERIOD_S)
    rec.scalars(f"/node/dg{node_id}/integrator", np.arange(K), integrator)
    rec.close()


def _write_can_log(folder: RunFolder) -> None:
    wire = Wire()
    with can.Logger(str(folder.can_log)) as log:
        for k in range(K):
            meas = wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": k % 65536})
            meas.channel, meas.timestamp = "vcan0", 100.0 + k * PERIOD_S
            log.on_message_received(meas)
            if k % 10 == 0:
                cons = wire.encode("DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": (k // 10) % 256})
                cons.channel, cons.timestamp = "vcan1", 100.0 + k * PERIOD_S
                log.on_message_received(cons)


@pytest.fixture
def run_folder(tmp_path, gains):
    """Nodes 1, 2 and 4 reported and recorded; node 3 left nothing; no hub statistics."""
    folder = RunFolder(tmp_path)
    folder.rrd_parts.mkdir()
    _write_plant(folder, gains)
    for node_id in (1, 2, 4):
        _write_node(folder, node_id, 0.01 * node_id * np.sin(np.arange(K) / 50.0))
    _write_can_log(folder)
    return folder


def _read(folder, grid, gains, bitrate=250_000):
    buses = BusSetup("socketcan", "vcan1", "vcan0")
    return read_run(
        folder,
        grid=grid,
        scenario=load_scenario("builtin:paper_10s").truncated(1.0),  # its first event: index 0
        gains=gains,
        control_period_s=PERIOD_S,
        roles=buses.roles(),
        bitrate_bps=bitrate,
        hub=True,
    )


def test_the_reports_are_read_and_what_is_missing_is_named(run_folder, grid, gains):
    result = _read(run_folder, grid, gains)
    assert result.plant.ticks == K and result.plant.missed_commands == 3 and result.plant.late_commands == 1
    assert [n.node_id for n in result.nodes] == [1, 2, 4]
    assert result.nodes[1].faults == ("NEIGHBOUR_STALE",) and result.nodes[1].rejected_frames == 3
    assert sum(n.rejected_frames for n in result.nodes) == (1 + 1) + (2 + 1) + (4 + 1)
    assert "node 3 wrote no report (node3.report.json)" in result.missing
    assert "node 3's integrator trace: 0 of 400 ticks recorded" in result.missing
    assert "the loopback hub wrote no statistics (hub.json)" in result.missing
    assert np.isnan(result.traces.integrator_Vs[:, 2]).all()
    np.testing.assert_array_equal(result.traces.integrator_Vs[:, 3], 0.04 * np.sin(np.arange(K) / 50.0))


def test_bus_statistics_name_each_bus_by_its_role_at_the_given_bitrate(run_folder, grid, gains):
    buses = {b.label: b for b in _read(run_folder, grid, gains).buses}
    assert buses["vcan0"].role == HIL and buses["vcan1"].role == MICROGRID
    assert buses["vcan0"].frames == K and buses["vcan1"].frames == K // 10
    assert buses["vcan0"].frames_per_s == pytest.approx(1000.0)
    # DG1_Measurement has 8 data bytes: 64 + 47 + ⌊97/4⌋ = 135 bits, 1000 frames/s on 250 kbit/s.
    assert buses["vcan0"].load == pytest.approx(1000 * 135 / 250_000)
    assert buses["vcan0"].bitrate_bps == 250_000


def test_bus_roles_follow_the_setup():
    assert BusSetup("socketcan", "vcan1", "vcan0").roles() == {"vcan1": MICROGRID, "vcan0": HIL}
    assert BusSetup("socketcan", "vcan1", "vcan1").roles() == {"vcan1": SHARED}
    loopback = BusSetup("dcmg-loopback", "/tmp/x/can.sock", "/tmp/x/hil.sock")
    assert loopback.roles() == {"can": MICROGRID, "hil": HIL}


def test_metrics_come_from_the_recorded_data(run_folder, grid, gains):
    metrics = compute_metrics(_read(run_folder, grid, gains))
    start, after = metrics.windows
    for d in start.dgs:
        assert d.overshoot_V == pytest.approx(0.6) and d.undershoot_V == pytest.approx(-0.2)
    for d in after.dgs:  # signed about the final value +0.1 V, whatever the step's direction
        assert d.overshoot_V == pytest.approx(0.2) and d.undershoot_V == pytest.approx(-0.6)
    recorded = 0.01 * np.sin(np.arange(K) / 50.0)
    for col, d in enumerate(start.dgs):
        if d.dg == "DG3":
            assert np.isnan(d.peak_integrator_Vs)
        else:
            assert d.peak_integrator_Vs == pytest.approx((col + 1) * np.max(np.abs(recorded[:EVENT_TICK])))
    table = metrics_table(metrics, "synthetic")
    assert "| start | DG3 |" in table and table.count("| — |") == 2  # DG3 in both windows
    assert "not recorded" in table


def test_the_summary_says_what_was_not_reported(run_folder, grid, gains):
    from dcmg.cli.up import render_summary

    result = _read(run_folder, grid, gains)
    text = render_summary(result, compute_metrics(result), "lockstep")
    assert "not reported: node 3 wrote no report (node3.report.json)" in text
    assert "node 2 RUNNING [NEIGHBOUR_STALE]" in text
    assert "HIL I/O link vcan0 (measurements and commands): 1000 frames/s, 54.0 % of 250 kbit/s" in text
    assert "microgrid bus vcan1: 100 frames/s" in text and "500 kbit/s" not in text


def test_a_report_for_another_node_or_without_its_fields_is_refused(tmp_path):
    path = tmp_path / "node1.report.json"
    path.write_text(
        json.dumps({"node_id": 2, "state": "READY", "faults": [], "counters": {}, "gain_version": 1})
    )
    with pytest.raises(RunFolderError, match="expected the report of node 1, found node 2"):
        read_node_report(path, 1)
    path.write_text(json.dumps({"node_id": 1, "state": "READY"}))
    with pytest.raises(RunFolderError, match=r"expected node_id, state, faults, counters, gain_version"):
        read_node_report(path, 1)


def test_a_run_folder_without_the_plant_results_is_refused(tmp_path, grid, gains):
    with pytest.raises(RunFolderError, match=r"the plant wrote no plant\.json"):
        _read(RunFolder(tmp_path), grid, gains)


def test_the_plant_refuses_gain_files_that_disagree_on_the_control_period(grid, gains):
    assert control_period_s(grid, gains) == pytest.approx(1e-3)
    half = gains[1].model_copy(update={"timing": Timing(control_period_s=5e-4, consensus_period_s=0.01)})
    with pytest.raises(
        GainMismatch,
        match=r"node 2's control period: expected 0.001 s \(as node 1's gain file\), found 0.0005 s",
    ):
        control_period_s(grid, (gains[0], half, *gains[2:]))
    faster = with_design(grid, control_period_s=5e-4)
    with pytest.raises(
        GainMismatch,
        match=r"node 1's control period: expected 0.0005 s \(the grid file's \[design\] control_period_s\), found 0.001 s",
    ):
        control_period_s(faster, gains)


def test_the_vector_logs_keep_each_bus_on_its_own_channel(run_folder):
    from dcmg.runtime.can_log import export_vector_logs, vector_channels

    roles = BusSetup("socketcan", "vcan1", "vcan0").roles()
    for path in export_vector_logs(run_folder.can_log, vector_channels(roles)):
        counts = Counter(m.channel for m in can.LogReader(str(path)))
        assert counts == {0: K, 1: K // 10}, path.name  # ASC/BLF channel 1: vcan0, 2: vcan1
