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
from dcmg.firmware_sim.control_law import LawParams, law_all, pack_all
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
    Ts = gains[0].timing.control_period_s
    n_c = max(1, round(gains[0].timing.consensus_period_s / Ts))
    q = Quantiser.from_dbc(Wire()) if options.quantise else None
    plant = LockstepPlant(
        grid=grid,
        scenario=scenario,
        period_s=Ts,
        u_S_V=np.array([g.operating_point.u_S_V for g in gains]),
        V_start_V=np.array([g.operating_point.V_ref_V for g in gains]),
        substeps=options.substeps,
        quantiser=q,
    )
    N, L = grid.n_dg, grid.n_line
    K = round(scenario.duration_s / Ts)
    out = {name: np.zeros((K, N)) for name in ("V", "I", "cmd", "unl", "app", "integ", "uL", "uG", "pu")}
    out["Il"] = np.zeros((K, L))
    sat = np.zeros((K, N), dtype=bool)
    ids = [g.node_id for g in gains]
    events: list[tuple[int, int]] = []
    droop = baseline.droop_params(grid, gains) if options.controller == "droop" else None
    if droop is not None:
        _run_droop(plant, droop, gains, K, Ts, n_c, out, sat, events, progress)
    else:
        _run_proposed(grid, plant, params, ids, options, q, K, n_c, out, sat, events, progress)
    traces = Traces(
        t_s=np.arange(K) * Ts,
        V_V=out["V"],
        I_t_A=out["I"],
        I_line_A=out["Il"],
        command_V=out["cmd"],
        unlimited_V=out["unl"],
        applied_V=out["app"],
        saturated=sat,
        integrator_Vs=out["integ"],
        u_L_V=out["uL"],
        u_G_V=out["uG"],
        per_unit=out["pu"],
        event_ticks=tuple(events),
    )
    how = f"exponential Euler, {options.substeps} sub-steps of {Ts / options.substeps * 1e3:g} ms per {Ts * 1e3:g} ms tick"
    return SimResult(grid, scenario, options, gains, traces, how)


def _run_proposed(grid, plant, params, ids, options, q, K, n_c, out, sat, events, progress) -> None:
    """The tick loop of the proposed controllers: every DG's law in one compiled call."""
    N = len(ids)
    S, LINKS, SOURCE = pack_all(params, ids)
    law_out = np.zeros((7, K, N))
    v, xi = np.zeros(N), np.zeros(N)
    published, have_published = np.zeros(N), np.zeros(N, dtype=np.bool_)
    snapshot, fresh = published.copy(), have_published.copy()
    for k in range(K):
        V, I, applied_events = plant.sample()
        events += [(k, e) for e in applied_events]
        # the supervisor re-dispatches at every event, and for the loads at start
        if options.sharing == "redispatch" and (applied_events or k == 0):
            params = _redispatch(grid, plant, params)
            S, LINKS, SOURCE = pack_all(params, ids)
        if k % n_c == 0:
            snapshot[:], fresh[:] = published, have_published
        law_all(S, LINKS, SOURCE, snapshot, fresh, v, xi, V, I, k, law_out)
        cmds = law_out[0, k]
        if k % n_c == 0:  # as the consensus frame carries it
            published[:] = q.per_unit_array(law_out[4, k]) if q is not None else law_out[4, k]
            have_published[:] = True
        _record_and_advance(plant, k, V, I, cmds, out, progress, K)
    out["unl"][:], out["uL"][:], out["uG"][:] = law_out[1], law_out[2], law_out[3]
    out["pu"][:], out["integ"][:] = law_out[4], law_out[5]
    sat[:] = law_out[6] != 0.0


def _run_droop(plant, droop, gains, K, Ts, n_c, out, sat, events, progress) -> None:
    """The tick loop of the droop + secondary baseline (one law call per DG)."""
    N = len(gains)
    d_states = [droop_law.DroopState() for _ in range(N)]
    d_published: dict[int, tuple[float, float]] = {}
    d_usable: dict[int, tuple[float, float]] = {}
    for k in range(K):
        V, I, applied_events = plant.sample()
        events += [(k, e) for e in applied_events]
        if k % n_c == 0:
            d_usable = dict(d_published)
        cmds = np.zeros(N)
        for i in range(N):
            cmds[i] = _droop_tick(
                droop[i], d_states, i, k, Ts, n_c, V, I, gains[i], d_usable, d_published, out, sat
            )
        _record_and_advance(plant, k, V, I, cmds, out, progress, K)


def _record_and_advance(plant, k, V, I, cmds, out, progress, K) -> None:
    """Record tick k's samples and commands (as sent on the wire), then integrate the plant."""
    out["V"][k], out["I"][k] = V, I
    out["cmd"][k] = cmds if plant.quantiser is None else plant.quantiser.command(cmds)
    out["Il"][k] = plant.state.I_line_A
    plant.advance(cmds)
    out["app"][k] = plant.applied
    if progress is not None and k % 1000 == 0:
        progress(k, K)


def _droop_tick(p, d_states, i, k, Ts, n_c, V, I, gains, usable, published, out, sat) -> float:
    """One baseline tick of DG i (secondary at consensus ticks from its start time)."""
    consensus = k % n_c == 0
    if consensus and k * Ts >= baseline.START_S - 1e-12:
        d_states[i] = droop_law.secondary_step(p, d_states[i], float(V[i]), usable)
    o, d_states[i] = droop_law.step(p, d_states[i], float(V[i]), float(I[i]))
    out["unl"][k, i], out["uL"][k, i], out["uG"][k, i] = o.unlimited_V, o.u_L_V, d_states[i].secondary_V
    out["pu"][k, i] = o.per_unit_current
    out["integ"][k, i] = d_states[i].local.integrator_Vs
    sat[k, i] = o.saturated
    if consensus:
        published[p.local.node_id] = (float(V[i]), d_states[i].secondary_V)
    return o.command_V


def hard_graph_gains(grid: Grid) -> tuple[GainSet, ...]:
    """The default design with its sharing-layer links restricted to physical neighbours."""
    from dcmg.design.certificate import certify, require
    from dcmg.design.export import gain_sets
    from dcmg.design.pipeline import run_design

    result = run_design(with_design(grid, graph="hard"))
    certificate = certify(result)
    require(certificate)
    return gain_sets(result, certificate)
