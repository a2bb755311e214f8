"""What no controller can prevent: the plant under held commands right after a load step.

A node samples V and I_t at t_k and its command takes effect over [t_{k+1}, t_{k+2})
(one tick of computation delay; :mod:`dcmg.design.linear`). A load that steps at t_k does
not move the sample at t_k: V and I_t are continuous. So a controller at rest keeps its
command for the first ``ticks`` periods after the step (two with the delay, one even
without it). Whatever its gains, the plant then runs open loop from the old steady state
with the new loads, and the voltages it reaches over those ticks are a lower bound on the
excursion that any such controller allows. When that bound already leaves the voltage band,
no design can keep the run inside the certified region (docs/theory.md §6.3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from dcmg.physics.grid import Grid
from dcmg.physics.model import FloatArray, grid_arrays
from dcmg.physics.plant import Loads, Plant
from dcmg.physics.scenario import Scenario

PYTHON_UP_TO_DGS = 12
"""Up to this many DGs the few held periods run as Python (≈ 12 ms per load step at 4 DGs,
0.1 s at 16, 0.5 s at 64 on this project's 2-core machine), so a caller such as the
launcher's metrics need not load numba (≈ 0.6 s of CPU, far more under emulation)."""


@dataclass(frozen=True)
class HeldCommandExcursion:
    """PCC voltages after ``ticks`` periods of held commands following a load step [V]."""

    V_V: FloatArray
    ticks: int
    band_V: tuple[float, float]

    @property
    def leaves_band(self) -> bool:
        lo, hi = self.band_V
        return bool(np.any((lo > self.V_V) | (hi < self.V_V)))


Scales = tuple[ArrayLike, ArrayLike, ArrayLike]
"""(Z, I, P) as multiples of each DG's nominal load: scalars or one value per DG."""


def held_command_excursion(
    grid: Grid,
    V_start_V: FloatArray,
    before: Scales,
    after: Scales,
    ticks: int = 2,
    substeps: int = 8,
) -> HeldCommandExcursion:
    """Start from the DC steady state at ``V_start_V`` with the loads ``before``, switch to
    ``after`` and hold each VSC at its steady-state voltage V + R_t I_t for ``ticks``
    control periods."""
    if ticks < 1:
        raise ValueError(f"held_command_excursion: expected ticks ≥ 1, found {ticks}")
    arrays = grid_arrays(grid)
    plant = Plant(arrays, grid.design.control_period_s, substeps, compiled=arrays.n_dg > PYTHON_UP_TO_DGS)
    nominal, topology = plant.nominal_loads(), plant.full_topology()

    def scaled(z: ArrayLike, i: ArrayLike, p: ArrayLike) -> Loads:
        return Loads(nominal.Y_S * np.asarray(z), nominal.I_A * np.asarray(i), nominal.P_W * np.asarray(p))

    state = plant.dc_steady_state(V_start_V, scaled(*before), topology)
    command = state.V_V + arrays.R_t_ohm * state.I_t_A
    loads = scaled(*after)
    for _ in range(ticks):
        state, _ = plant.advance(state, command, loads, topology)
    return HeldCommandExcursion(state.V_V.copy(), ticks, (grid.voltage.min_V, grid.voltage.max_V))


def forced_band_exits(
    grid: Grid, scenario: Scenario, V_start_V: FloatArray, ticks: int = 2
) -> tuple[float, ...]:
    """Times [s] of the scenario's load steps after which the plant leaves the voltage band
    within ``ticks`` held control periods, starting from the steady state at ``V_start_V``
    (the regulated references) with the loads of that moment."""
    N = grid.n_dg
    ids = np.array([d.id for d in grid.dg])
    now = [np.full(N, getattr(scenario.initial, c), dtype=float) for c in ("Z", "I", "P")]
    forced = []
    for ev in sorted(scenario.event, key=lambda e: e.t_s):
        changes = [getattr(ev, c) for c in ("Z", "I", "P")]
        if all(c is None for c in changes):
            continue
        sel = np.ones(N, dtype=bool) if ev.dgs == "all" else np.isin(ids, ev.dgs)
        after = [x.copy() for x in now]
        for x, c in zip(after, changes, strict=True):
            if c is not None:
                x[sel] = c
        bound = held_command_excursion(grid, V_start_V, tuple(now), tuple(after), ticks)
        if bound.leaves_band:
            forced.append(float(ev.t_s))
        now = after
    return tuple(forced)
