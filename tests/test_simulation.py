"""Reference simulation: quantisation as on the wire, scenario validation, metrics."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.contract.wire import Wire
from dcmg.errors import ScenarioError
from dcmg.physics.grid import builtin_grid
from dcmg.physics.lockstep import Quantiser
from dcmg.physics.scenario import check_against, load_scenario, parse_scenario
from dcmg.simulation.metrics import compute_metrics
from dcmg.simulation.reference import simulate


@pytest.fixture(scope="module")
def gains(default_gain_sets):
    """The session's certified default gain sets (tests/conftest.py)."""
    return default_gain_sets


def test_quantiser_rounds_exactly_like_the_dbc_codec():
    wire = Wire()
    q = Quantiser.from_dbc(wire)
    rng = np.random.default_rng(0)
    V = rng.uniform(40, 56, 400)
    I = rng.uniform(-30, 30, 400)
    V[:4] = [47.0005, 47.0015, 48.0025, 45.0035]  # exact half-steps
    for v, i in zip(V, I, strict=True):
        frame = wire.decode(wire.encode("DG1_Measurement", {"Voltage": v, "Current": i, "Tick": 0}))
        assert frame.signals["Voltage"] == q.voltage(v)
        assert frame.signals["Current"] == q.current(i)


def test_scenario_errors_name_the_problem():
    grid = builtin_grid()
    sc = parse_scenario(
        {
            "name": "x",
            "duration_s": 2.0,
            "event": [{"t_s": 3.0, "dgs": [9]}, {"t_s": 1.0, "line": 7, "line_action": "trip"}],
        }
    )
    with pytest.raises(ScenarioError) as info:
        check_against(sc, grid)
    text = str(info.value)
    assert "event #1 (t = 3 s): expected t_s ≤ duration_s = 2 s, found 3 s" in text
    assert "event #1 (t = 3 s): unknown DG id 9; expected one of [1, 2, 3, 4]" in text
    assert "event #2 (t = 1 s): unknown line 7; the grid has lines 1 … 4" in text
    with pytest.raises(ScenarioError, match=r"event.0.P: Input should be greater than or equal to 0"):
        parse_scenario({"name": "x", "duration_s": 1.0, "event": [{"t_s": 0.5, "P": -1.0}]})
    with pytest.raises(ScenarioError, match="no built-in scenario 'mars'"):
        load_scenario("builtin:mars")


def test_paper_scenario_voltages_return_to_their_references(gains):
    grid = builtin_grid()
    result = simulate(grid, gains, load_scenario("builtin:paper_10s"))
    metrics = compute_metrics(result)
    assert len(metrics.windows) == 5  # start + 4 events
    for w in metrics.windows:
        for d in w.dgs:
            assert d.steady_error_V < 0.05, (w.label, d)
    # The 1 kHz loop cannot hold the PCC through 10 A steps: the run leaves the band.
    assert not metrics.region.stayed_inside and metrics.region.first_exit_dg is not None
    # Saturation is entered around the Z-load disconnection and left again.
    sat = result.traces.saturated.any(axis=1)
    t = result.traces.t_s
    assert sat[(t > 3.99) & (t < 4.2)].any() and not sat[t > 4.5].any()


def test_sharing_is_lost_after_load_changes_without_a_remedy(gains):
    """With fixed V_r and integral voltage action the loads and lines set the currents."""
    from dcmg.simulation.reference import SimOptions

    grid = builtin_grid()
    options = SimOptions(sharing="none")
    metrics = compute_metrics(simulate(grid, gains, load_scenario("builtin:paper_10s"), options))
    assert metrics.windows[2].sharing_spread > 0.05  # after the Z loads go at 4 s


def _regulated_from_s(traces, V_ref_V, a: int, b: int) -> float:
    """Time after tick ``a`` from which, up to tick ``b``, every voltage stays within 0.05 V
    of its reference and the per-unit spread under 1 % [s] (inf: never)."""
    err_V = np.abs(traces.V_V[a:b] - V_ref_V).max(axis=1)
    spread = np.ptp(traces.per_unit[a:b], axis=1)
    bad = np.flatnonzero((err_V >= 0.05) | (spread >= 0.01))
    if bad.size and bad[-1] == b - a - 1:
        return np.inf
    return (bad[-1] + 1 if bad.size else 0) * float(traces.t_s[1] - traces.t_s[0])


@pytest.mark.parametrize("scenario", ["paper_10s", "cpl_double"])
def test_designed_sharing_layer_shares_within_one_percent_after_every_event(gains, scenario):
    """The designed secondary layer (issue #16): no band exit before the first event;
    within 0.5 s of every event the voltages are within 0.05 V of their references and the
    per-unit spread is under 1 %, and stay so; mean voltage within 0.1 % at every window's end."""
    grid = builtin_grid()
    result = simulate(grid, gains, load_scenario(f"builtin:{scenario}"))
    metrics = compute_metrics(result)
    assert metrics.region.first_exit_s is None or metrics.region.first_exit_s >= 1.0  # the first event
    tr, V_ref = result.traces, np.array([g.operating_point.V_ref_V for g in gains])
    starts = sorted({k for k, _ in tr.event_ticks if k > 0})
    for a, b, w in zip(starts, [*starts[1:], tr.t_s.size], metrics.windows[1:], strict=True):
        assert _regulated_from_s(tr, V_ref, a, b) <= 0.5, w.label
    for w in metrics.windows:
        assert w.sharing_spread < 0.01, w.label
        assert w.mean_voltage_error < 0.048, w.label
        assert all(d.steady_error_V < 0.05 for d in w.dgs), w.label


def test_sensors_saturate_at_the_dbc_range_instead_of_failing():
    q = Quantiser.from_dbc(Wire())
    assert q.voltage(72.3) == 65.0 and q.voltage(-1.0) == 0.0
    assert q.current(-80.0) == -60.0


def test_redispatch_lowers_the_spread_after_every_event(gains):
    """Remedy (a): re-solving the operating point at each event; the slow inter-DG mode
    (about −0.1 1/s) keeps the spread from reaching zero within the 1 s windows. Measured
    (the start at the operating point, the well-posed local LMIs' anti-windup gains): 0.055–0.060
    after the events against 0.064–0.139 without it (ratios 0.66, 0.72, 0.87, 0.40)."""
    from dcmg.simulation.reference import SimOptions

    grid = builtin_grid()
    scenario = load_scenario("builtin:paper_10s")
    plain = compute_metrics(simulate(grid, gains, scenario, SimOptions(sharing="none")))
    fixed = compute_metrics(simulate(grid, gains, scenario, SimOptions(sharing="redispatch")))
    for w_fixed, w_plain in zip(fixed.windows[1:], plain.windows[1:], strict=True):
        assert w_fixed.sharing_spread < 0.9 * w_plain.sharing_spread, w_fixed.label
    assert fixed.windows[-1].sharing_spread < 0.5 * plain.windows[-1].sharing_spread
    assert all(w.mean_voltage_error < 0.048 for w in fixed.windows)  # 0.1 % of 48 V


def test_secondary_layer_keeps_the_sum_of_reference_shifts():
    """Symmetric secondary links compare the same (one-period-old) snapshots at both ends."""
    import dataclasses as dc

    from dcmg.firmware_sim.control_law import LawParams, LawState, step
    from tests.firmware_sim.conftest import make_gains

    base = LawParams.from_gains(make_gains(neighbours=()))
    p1 = dc.replace(base, node_id=1, secondary_gains=((2, 2.0, 5.0),))
    p2 = dc.replace(base, node_id=2, secondary_gains=((1, 2.0, 5.0),))
    s1 = s2 = LawState()
    sent = {1: 0.9, 2: 0.6}
    for _ in range(50):
        _, s1 = step(p1, s1, 48.0, 14.0, sent)
        _, s2 = step(p2, s2, 48.0, 10.0, sent)
    assert s1.xi_V < 0 < s2.xi_V  # the over-loaded DG lowers its reference
    assert s1.xi_V + s2.xi_V == pytest.approx(0.0, abs=1e-12)


def test_compare_runs_every_controller_and_shows_where_sharing_falls_short(gains, tmp_path, capsys):
    from dcmg.cli import main
    from dcmg.contract.gainfile import encode

    gdir = tmp_path / "gains"
    gdir.mkdir()
    for g in gains:
        (gdir / f"node{g.node_id}.json").write_bytes(encode(g))
    out = tmp_path / "cmp"
    assert main(["compare", "--gains", str(gdir), "--out", str(out)]) == 0
    table = (out / "comparison.md").read_text()
    rows = {line.split("|")[1].strip(): line.split("|") for line in table.splitlines()[2:]}
    assert set(rows) == {
        "proposed",
        "no-aw",
        "hard-graph",
        "droop",
        "proposed-no-sharing",
        "proposed-redispatch",
    }
    worst_spread = {k: float(v[3]) for k, v in rows.items()}
    worst_error = {k: float(v[2]) for k, v in rows.items()}
    assert worst_spread["proposed"] < 0.01 and worst_spread["hard-graph"] < 0.01
    assert worst_spread["proposed-no-sharing"] > 0.05  # sharing is lost without the layer
    # where droop falls short: the droop deviation before its secondary layer starts, and
    # sharing an order of magnitude looser than the designed layer
    assert worst_error["droop"] > 0.05 > worst_error["proposed"]
    assert worst_spread["droop"] > 10 * worst_spread["proposed"]
    assert (out / "hard-graph.png").exists() and "hard-graph" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("before", "after", "ticks", "leaves"),
    [
        ((1, 1, 0), (0, 1, 0), 1, True),  # Z loads off at 4 s: out of the band within one tick
        ((1, 0, 0), (1, 1, 0), 2, True),  # I loads on at 1 s: out within the two held ticks
        ((0, 1, 0), (0, 1, 1), 2, False),  # CPLs on at 5 s: still inside
    ],
)
def test_no_controller_holds_the_band_through_the_paper_load_steps(before, after, ticks, leaves):
    """Held-command bound (dcmg.physics.reach): the commands cannot react for the first ticks after
    a step, so these excursions happen whatever the gains."""
    from dcmg.physics.model import grid_arrays
    from dcmg.physics.operating_point import solve_operating_point
    from dcmg.physics.reach import held_command_excursion

    grid = builtin_grid()
    op = solve_operating_point(grid_arrays(grid), grid.voltage.min_V, grid.voltage.max_V)
    bound = held_command_excursion(grid, op.V_ref_V, before, after, ticks=ticks)
    assert bound.leaves_band is leaves
    if before[0] == 1 and after[0] == 0:
        assert bound.V_V.min() > grid.voltage.max_V + 1.5  # > 51.9 V after 1 ms


def test_region_report_names_the_exits_the_plant_forces(gains):
    result = simulate(builtin_grid(), gains, load_scenario("builtin:paper_10s"))
    region = compute_metrics(result).region
    assert not region.stayed_inside
    assert region.forced_by_plant_s == (1.0, 4.0, 7.0)  # the I and both Z steps, not the CPL step


def test_the_held_command_bound_is_the_same_as_python_and_compiled():
    """Above PYTHON_UP_TO_DGS DGs the bound runs compiled, up to it as Python: the same numbers."""
    from dcmg.physics.model import grid_arrays
    from dcmg.physics.plant import Plant

    grid = builtin_grid()
    arrays = grid_arrays(grid)
    plants = [Plant(arrays, 1e-3, 8, compiled=c) for c in (True, False)]
    nominal, topology = plants[0].nominal_loads(), plants[0].full_topology()
    start = plants[0].dc_steady_state(np.full(grid.n_dg, 48.0), nominal, topology)
    command = start.V_V + arrays.R_t_ohm * start.I_t_A + 0.5
    ends = [p.advance(start, command, nominal, topology)[0] for p in plants]
    assert np.array_equal(ends[0].V_V, ends[1].V_V) and np.array_equal(ends[0].I_line_A, ends[1].I_line_A)
