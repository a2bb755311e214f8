"""Metrics of a run, per DG and per event window (pure functions of the traces).

A window runs from one event (or t = 0) to the next (or the end). Per DG: steady-state
voltage error (mean |V − V_r| over the last 10 % of the window), peak deviation, settling
time into a 2 % band of the voltage step (or ±0.05 V, whichever is wider), overshoot and
undershoot (the signed peaks of V above and below its final value), time in saturation and
peak |integrator|; per window: the per-unit sharing spread max − min of I_t/P_n at the end.
The run is also checked against the region where the certificate holds (voltage band),
naming the first time and DG that left it.

The traces may come from the reference simulation or from a run over CAN
(:class:`dcmg.runtime.run_result.RunResult`): anything shaped like :class:`RecordedRun`.
A column that was not recorded (NaN) gives NaN, never a made-up value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dcmg.contract.gainfile import GainSet
from dcmg.physics.grid import Grid
from dcmg.physics.model import FloatArray
from dcmg.physics.reach import forced_band_exits
from dcmg.physics.scenario import Scenario


class RecordedTraces(Protocol):
    """Per tick k (rows) and DG (columns), as :class:`dcmg.simulation.reference.Traces`."""

    t_s: FloatArray
    V_V: FloatArray
    applied_V: FloatArray
    saturated: np.ndarray
    integrator_Vs: FloatArray
    per_unit: FloatArray
    event_ticks: tuple[tuple[int, int], ...]


class RecordedRun(Protocol):
    """What the metrics read: the grid, the scenario, the gains and the traces of one run."""

    @property
    def grid(self) -> Grid: ...
    @property
    def scenario(self) -> Scenario: ...
    @property
    def gains(self) -> Sequence[GainSet]: ...
    @property
    def traces(self) -> RecordedTraces: ...


@dataclass(frozen=True)
class DGWindowMetrics:
    dg: str
    steady_error_V: float
    peak_deviation_V: float
    settling_time_s: float
    overshoot_V: float
    """Signed peak of V − V_final over the window [V] (≥ 0 when V rises above its final value)."""
    undershoot_V: float
    """Signed trough of V − V_final over the window [V] (≤ 0 when V dips below its final value)."""
    saturated_s: float
    peak_integrator_Vs: float
    """Peak |integrator state| [V·s]; NaN where the integrator was not recorded."""


@dataclass(frozen=True)
class WindowMetrics:
    start_s: float
    end_s: float
    label: str
    dgs: tuple[DGWindowMetrics, ...]
    sharing_spread: float
    mean_voltage_error: float
    """|mean(V) − mean(V_r)| at the end of the window [V]."""


@dataclass(frozen=True)
class RegionReport:
    stayed_inside: bool
    first_exit_s: float | None
    first_exit_dg: str | None
    time_outside_s: float
    forced_by_plant_s: tuple[float, ...] = ()
    """Load steps [s] after which the plant alone leaves the band before any command can
    react (:func:`dcmg.physics.reach.forced_band_exits`): no controller could have held it."""


@dataclass(frozen=True)
class RunMetrics:
    windows: tuple[WindowMetrics, ...]
    region: RegionReport

    def worst_steady_error_V(self) -> float:
        return max(d.steady_error_V for w in self.windows for d in w.dgs)

    def final_sharing_spread(self) -> float:
        return self.windows[-1].sharing_spread


def window_bounds(result: RecordedRun) -> list[tuple[int, int, str]]:
    """The run cut at each event: (first tick, end tick, label of the events that open it)."""
    tr = result.traces
    K = tr.t_s.size
    starts = sorted({k for k, _ in tr.event_ticks if k > 0})
    bounds = [0, *starts, K]
    labels = ["start"]
    by_tick: dict[int, list[int]] = {}
    for k, e in tr.event_ticks:
        by_tick.setdefault(k, []).append(e)
    for k in starts:
        labels.append(", ".join(_event_label(result, e) for e in by_tick[k]))
    return [(bounds[i], bounds[i + 1], labels[i]) for i in range(len(bounds) - 1)]


def _event_label(result: RecordedRun, e: int) -> str:
    ev = result.scenario.event[e]
    parts = [f"{c}×{getattr(ev, c):g}" for c in ("Z", "I", "P") if getattr(ev, c) is not None]
    if ev.converter:
        parts.append(f"converter {ev.converter}")
    if ev.line:
        parts.append(f"line {ev.line} {ev.line_action}")
    if ev.disturbance_A is not None:
        parts.append(f"disturbance {ev.disturbance_A:g} A")
    where = "all" if ev.dgs == "all" else ",".join(f"DG{d}" for d in ev.dgs)
    return f"t={ev.t_s:g}s {where}: " + " ".join(parts)


def compute_metrics(result: RecordedRun) -> RunMetrics:
    tr = result.traces
    Ts = float(tr.t_s[1] - tr.t_s[0]) if tr.t_s.size > 1 else 1.0
    V_ref = np.array([g.operating_point.V_ref_V for g in result.gains])
    names = [d.name for d in result.grid.dg]
    windows = []
    for a, b, label in window_bounds(result):
        dgs = [_dg_window(tr, a, b, i, name, float(V_ref[i]), Ts) for i, name in enumerate(names)]
        pu_end = tr.per_unit[b - 1]
        windows.append(
            WindowMetrics(
                start_s=float(tr.t_s[a]),
                end_s=float(tr.t_s[b - 1] + Ts),
                label=label,
                dgs=tuple(dgs),
                sharing_spread=float(pu_end.max() - pu_end.min()),
                mean_voltage_error=float(abs(np.mean(tr.V_V[b - 1]) - np.mean(V_ref))),
            )
        )
    return RunMetrics(windows=tuple(windows), region=region_report(result, Ts))


def _dg_window(tr: RecordedTraces, a: int, b: int, i: int, name: str, V_ref: float, Ts: float):
    """One DG's metrics over ticks [a, b)."""
    err = tr.V_V[a:b, i] - V_ref
    tail = max(1, (b - a) // 10)
    final = float(np.mean(err[-tail:]))
    step = abs(float(err[0]) - final)
    band = max(0.02 * step, 0.05)
    outside = np.flatnonzero(np.abs(err - final) > band)
    integrator = tr.integrator_Vs[a:b, i]
    return DGWindowMetrics(
        dg=name,
        steady_error_V=float(np.mean(np.abs(err[-tail:]))),
        peak_deviation_V=float(np.max(np.abs(err))),
        settling_time_s=float((outside[-1] + 1) * Ts) if outside.size else 0.0,
        overshoot_V=float(np.max(err - final)),
        undershoot_V=float(np.min(err - final)),
        saturated_s=float(np.sum(tr.saturated[a:b, i]) * Ts),
        # a gap in the recording makes the peak unknown, not the peak of what is left
        peak_integrator_Vs=float(np.max(np.abs(integrator))) if np.isfinite(integrator).all() else np.nan,
    )


def region_report(result: RecordedRun, Ts: float) -> RegionReport:
    lo, hi = result.grid.voltage.min_V, result.grid.voltage.max_V
    V: FloatArray = result.traces.V_V
    out = (lo > V) | (hi < V)
    if not out.any():
        return RegionReport(True, None, None, 0.0)
    k, i = np.argwhere(out)[0]
    V_start = np.array([g.operating_point.V_ref_V for g in result.gains])
    return RegionReport(
        False,
        float(result.traces.t_s[k]),
        result.grid.dg[int(i)].name,
        float(out.any(axis=1).sum() * Ts),
        forced_band_exits(result.grid, result.scenario, V_start),
    )


def metrics_table(metrics: RunMetrics, title: str) -> str:
    """Markdown table of the per-window metrics ("—" for what was not recorded)."""
    rows = [
        f"### {title}",
        "",
        "| window | DG | steady err [V] | peak dev [V] | settle [s] | overshoot [V] | undershoot [V] "
        "| sat [s] | peak ∫ [V·s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for w in metrics.windows:
        for d in w.dgs:
            rows.append(
                f"| {w.label} | {d.dg} | {d.steady_error_V:.4f} | {d.peak_deviation_V:.3f} | {d.settling_time_s:.3f} | "
                f"{d.overshoot_V:+.3f} | {d.undershoot_V:+.3f} | {d.saturated_s:.3f} | "
                f"{_or_dash(d.peak_integrator_Vs, '.4f')} |"
            )
        rows.append(
            f"| {w.label} | sharing spread | {w.sharing_spread:.4f} pu | mean V err {w.mean_voltage_error:.4f} V | | | | | |"
        )
    r = metrics.region
    rows.append("")
    rows.append(
        "Stayed inside the certified voltage band."
        if r.stayed_inside
        else f"Left the certified voltage band at t = {r.first_exit_s:.3f} s ({r.first_exit_dg}); {r.time_outside_s:.3f} s outside in total."
        + _forced_note(r)
    )
    if any(not np.isfinite(d.peak_integrator_Vs) for w in metrics.windows for d in w.dgs):
        rows.append("— : not recorded (a node's integrator trace is missing or incomplete).")
    return "\n".join(rows) + "\n"


def _or_dash(value: float, fmt: str) -> str:
    return format(value, fmt) if np.isfinite(value) else "—"


def _forced_note(r: RegionReport) -> str:
    if not r.forced_by_plant_s:
        return ""
    times = ", ".join(f"{t:g}" for t in r.forced_by_plant_s)
    return (
        f" After the load steps at t = {times} s the plant leaves the band before any command can react "
        "(two held control periods), whatever the gains: docs/theory.md §6.3."
    )
