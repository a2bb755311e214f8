"""The reference simulation: the lockstep plant and one control law per DG, in one process.

It runs the very code the nodes run (:func:`dcmg.firmware_sim.control_law.step`) with the
node's discrete-time semantics (quantised samples, one tick of computation delay,
consensus values used one consensus period after they were sent), so a lockstep run over
CAN must reproduce it. Controllers:

- ``proposed``: the designed gains;
- ``no-aw``: the same with K_aw = 0, to show what windup does;
- ``hard-graph``: the designed gains run as they are; the caller passes gains designed with
  the communication graph restricted to the physical one (:func:`hard_graph_gains`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dcmg.contract.gainfile import GainSet
from dcmg.contract.wire import Wire
from dcmg.firmware_sim import droop_law
from dcmg.firmware_sim.control_law import LawOutput, LawParams, law_all, pack_all, start_state
from dcmg.physics.grid import Grid, with_design
from dcmg.physics.lockstep import LockstepPlant, Quantiser
from dcmg.physics.model import FloatArray
from dcmg.physics.operating_point import solve_operating_point
from dcmg.physics.scenario import Scenario
from dcmg.simulation import baseline

Controller = Literal["proposed", "no-aw", "hard-graph", "droop"]
CONTROLLERS: tuple[str, ...] = ("proposed", "no-aw", "hard-graph", "droop")


Sharing = Literal["design", "none", "redispatch", "hand-set"]
SHARING: tuple[str, ...] = ("design", "none", "redispatch", "hand-set")


@dataclass(frozen=True)
class SimOptions:
    controller: Controller = "proposed"
    sharing: Sharing = "design"
    """Proportional sharing after load changes: ``design`` runs the secondary layer the gain
    files carry (designed by ``dcmg design``); ``none`` turns it off; ``redispatch`` turns
    it off and re-solves the operating point at every event, sending the new V_r, u_S,
    I_t,ref to all nodes (centralised); ``hand-set`` replaces it by a pure integral layer on
    the physical neighbours with gain ``secondary_gain``."""
    secondary_gain_V_per_pu_s: float = 20.0
    substeps: int = 4
    """Exponential-Euler sub-steps per control period."""
    quantise: bool = True
    """Apply the DBC's quantisation to samples and commands (as over CAN)."""


@dataclass(frozen=True)
class Traces:
    """Per tick k (rows) and DG / line (columns)."""

    t_s: FloatArray
    V_V: FloatArray
    """Sampled (quantised) PCC voltage."""
    I_t_A: FloatArray
    I_line_A: FloatArray
    command_V: FloatArray
    """Node command after its limits, quantised as sent on the wire."""
    unlimited_V: FloatArray
    applied_V: FloatArray
    """VSC voltage the plant applied during [t_k, t_{k+1}] (saturated, delayed)."""
    saturated: np.ndarray
    integrator_Vs: FloatArray
    u_L_V: FloatArray
    u_G_V: FloatArray
    per_unit: FloatArray
    event_ticks: tuple[tuple[int, int], ...]
    """(tick, event index) of every applied scenario event."""

    @classmethod
    def allocate(cls, ticks: int, n_dg: int, n_line: int, period_s: float) -> Traces:
        """Zeroed columns for a run of ``ticks`` periods, filled in place as it goes."""
        shapes = {"t_s": None, "I_line_A": (ticks, n_line), "event_ticks": None}
        columns = {
            f.name: np.zeros(
                shapes.get(f.name) or (ticks, n_dg), dtype=bool if f.name == "saturated" else float
            )
            for f in dataclasses.fields(cls)
            if f.name not in ("t_s", "event_ticks")
        }
        return cls(t_s=np.arange(ticks) * period_s, event_ticks=(), **columns)


@dataclass(frozen=True)
class SimResult:
    grid: Grid
    scenario: Scenario
    options: SimOptions
    gains: tuple[GainSet, ...]
    traces: Traces
    integrator: str
    """How the plant was integrated (method, step)."""


def _params(gains: GainSet, controller: Controller) -> LawParams:
    p = LawParams.from_gains(gains)
    if controller == "no-aw":
        p = dataclasses.replace(p, K_aw=0.0)
    return p


def _with_secondary(grid: Grid, params: list[LawParams], gain: float) -> list[LawParams]:
    """Hand-set secondary links between physical neighbours (symmetric gains)."""
    out = []
    for k, p in enumerate(params):
        me = grid.dg[k].id
        peers = sorted(
            {ln.to_dg if ln.from_dg == me else ln.from_dg for ln in grid.line if me in (ln.from_dg, ln.to_dg)}
        )
        out.append(dataclasses.replace(p, secondary_gains=tuple((j, 0.0, gain) for j in peers)))
    return out


def _redispatch(grid: Grid, plant: LockstepPlant, params: list[LawParams]) -> list[LawParams]:
    """Re-solve the operating point for the loads now on the grid (the supervisor's job)."""
    arrays = dataclasses.replace(
        plant.arrays, Y_load_S=plant.loads.Y_S, I_load_A=plant.loads.I_A, P_load_W=plant.loads.P_W
    )
    op = solve_operating_point(arrays, grid.voltage.min_V, grid.voltage.max_V)
    return [
        dataclasses.replace(
            p, V_ref_V=float(op.V_ref_V[k]), u_S_V=float(op.u_S_V[k]), I_t_ref_A=float(op.I_t_A[k])
        )
        for k, p in enumerate(params)
    ]


@dataclass(frozen=True)
class _Run:
    """What every tick loop of one run shares."""

    grid: Grid
    plant: LockstepPlant
    options: SimOptions
    ids: tuple[int, ...]
    """Node ids in grid order."""
    ticks: int
    consensus_ticks: int
    progress: Callable[[int, int], None] | None
    events: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    """(tick, event index) of every scenario event applied so far."""


def simulate(
    grid: Grid,
    gains: Sequence[GainSet],
    scenario: Scenario,
    options: SimOptions = SimOptions(),
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Run ``scenario`` on ``grid`` with one gain set per DG (in grid order)."""
    gains = tuple(sorted(gains, key=lambda g: grid.index_of(g.node_id)))
    params = [_params(g, options.controller) for g in gains]
    if options.sharing == "hand-set":
        params = _with_secondary(grid, params, options.secondary_gain_V_per_pu_s)
    elif options.sharing != "design":
        params = [dataclasses.replace(p, secondary_gains=()) for p in params]
    timing = gains[0].timing
    Ts = timing.control_period_s
    plant = LockstepPlant(
        grid=grid,
        scenario=scenario,
        period_s=Ts,
        u_S_V=np.array([g.operating_point.u_S_V for g in gains]),
        V_start_V=np.array([g.operating_point.V_ref_V for g in gains]),
        substeps=options.substeps,
        quantiser=Quantiser.from_dbc(Wire()) if options.quantise else None,
    )
    K = round(scenario.duration_s / Ts)
    run = _Run(grid, plant, options, tuple(g.node_id for g in gains), K, timing.consensus_ticks, progress)
    record = Traces.allocate(K, grid.n_dg, grid.n_line, Ts)
    if options.controller == "droop":
        _run_droop(run, baseline.droop_params(grid, gains), record)
    else:
        _run_proposed(run, params, record)
    how = f"exponential Euler, {options.substeps} sub-steps of {Ts / options.substeps * 1e3:g} ms per {Ts * 1e3:g} ms tick"
    return SimResult(
        grid, scenario, options, gains, dataclasses.replace(record, event_ticks=tuple(run.events)), how
    )


def _run_proposed(run: _Run, params: list[LawParams], record: Traces) -> None:
    """The tick loop of the proposed controllers: every DG's law in one compiled call."""
    plant, ids, K, n_c, q = run.plant, list(run.ids), run.ticks, run.consensus_ticks, run.plant.quantiser
    N = len(ids)
    S, LINKS, SOURCE = pack_all(params, ids)
    law_out = np.zeros((7, K, N))
    v, xi = np.zeros(N), np.zeros(N)
    held = np.full(LINKS.shape[:2], np.nan)
    published, have_published = np.zeros(N), np.zeros(N, dtype=np.bool_)
    snapshot, fresh = published.copy(), have_published.copy()
    for k in range(K):
        V, I, applied_events = plant.sample()
        run.events.extend((k, e) for e in applied_events)
        # the supervisor re-dispatches at every event, and for the loads at start
        if run.options.sharing == "redispatch" and (applied_events or k == 0):
            params = _redispatch(run.grid, plant, params)
            S, LINKS, SOURCE = pack_all(params, ids)
            if held.shape != LINKS.shape[:2]:
                held = np.full(LINKS.shape[:2], np.nan)
        if k == 0:  # each node takes over its converter at the operating point
            v[:] = [start_state(p, V[i], I[i]).integrator_Vs for i, p in enumerate(params)]
        if k % n_c == 0:
            snapshot[:], fresh[:] = published, have_published
        law_all(S, LINKS, SOURCE, snapshot, fresh, v, xi, held, V, I, k, law_out)
        cmds = law_out[0, k]
        if k % n_c == 0:  # as the consensus frame carries it
            published[:] = q.per_unit_array(law_out[4, k]) if q is not None else law_out[4, k]
            have_published[:] = True
        _record_and_advance(run, record, k, V, I, cmds)
    record.unlimited_V[:], record.u_L_V[:], record.u_G_V[:] = law_out[1], law_out[2], law_out[3]
    record.per_unit[:], record.integrator_Vs[:] = law_out[4], law_out[5]
    record.saturated[:] = law_out[6] != 0.0


def _run_droop(run: _Run, droop: list[droop_law.DroopParams], record: Traces) -> None:
    """The tick loop of the droop + secondary baseline (one law call per DG)."""
    states = [droop_law.DroopState() for _ in droop]
    published: dict[int, tuple[float, float]] = {}
    usable: dict[int, tuple[float, float]] = {}
    Ts = run.plant.period_s
    for k in range(run.ticks):
        V, I, applied_events = run.plant.sample()
        run.events.extend((k, e) for e in applied_events)
        consensus = k % run.consensus_ticks == 0
        if consensus:
            usable = dict(published)
        secondary_on = consensus and k * Ts >= baseline.START_S - 1e-12
        cmds = np.zeros(len(droop))
        for i, p in enumerate(droop):
            o, states[i] = _droop_tick(
                p, states[i], float(V[i]), float(I[i]), usable if secondary_on else None
            )
            cmds[i] = o.command_V
            _record_droop(record, k, i, o, states[i])
            if consensus:
                published[p.local.node_id] = (float(V[i]), states[i].secondary_V)
        _record_and_advance(run, record, k, V, I, cmds)


def _droop_tick(
    p: droop_law.DroopParams,
    state: droop_law.DroopState,
    V_V: float,
    I_A: float,
    snapshots: dict[int, tuple[float, float]] | None,
) -> tuple[LawOutput, droop_law.DroopState]:
    """One baseline tick of one DG: its secondary layer first when ``snapshots`` are given
    (a consensus tick after the layer's start), then the droop law."""
    if snapshots is not None:
        state = droop_law.secondary_step(p, state, V_V, snapshots)
    return droop_law.step(p, state, V_V, I_A)


def _record_droop(record: Traces, k: int, i: int, o: LawOutput, state: droop_law.DroopState) -> None:
    record.unlimited_V[k, i], record.u_L_V[k, i], record.u_G_V[k, i] = (
        o.unlimited_V,
        o.u_L_V,
        state.secondary_V,
    )
    record.per_unit[k, i] = o.per_unit_current
    record.integrator_Vs[k, i] = state.local.integrator_Vs
    record.saturated[k, i] = o.saturated


def _record_and_advance(run: _Run, record: Traces, k: int, V: FloatArray, I: FloatArray, cmds) -> None:
    """Record tick k's samples and commands (as sent on the wire), then integrate the plant."""
    plant = run.plant
    record.V_V[k], record.I_t_A[k] = V, I
    record.command_V[k] = cmds if plant.quantiser is None else plant.quantiser.command(cmds)
    record.I_line_A[k] = plant.state.I_line_A
    plant.advance(cmds)
    record.applied_V[k] = plant.applied
    if run.progress is not None and k % 1000 == 0:
        run.progress(k, run.ticks)


def hard_graph_gains(grid: Grid) -> tuple[GainSet, ...]:
    """The default design with its sharing-layer links restricted to physical neighbours."""
    from dcmg.design.certificate import require
    from dcmg.design.export import gain_sets
    from dcmg.design.pipeline import run_design
    from dcmg.simulation.certificate import certify

    result = run_design(with_design(grid, graph="hard"))
    certificate = certify(result)
    require(certificate)
    return gain_sets(result, certificate)
