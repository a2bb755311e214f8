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

from dcmg.grid import Grid
from dcmg.model import FloatArray, grid_arrays
from dcmg.plant import Loads, Plant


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


def held_command_excursion(
    grid: Grid,
    V_start_V: FloatArray,
    before: tuple[float, float, float],
    after: tuple[float, float, float],
    ticks: int = 2,
    substeps: int = 8,
) -> HeldCommandExcursion:
    """Start from the DC steady state at ``V_start_V`` with the loads ``before`` (Z, I, P
    as multiples of nominal), switch to ``after`` and hold each VSC at its steady-state
    voltage V + R_t I_t for ``ticks`` control periods."""
    if ticks < 1:
        raise ValueError(f"held_command_excursion: expected ticks ≥ 1, found {ticks}")
    arrays = grid_arrays(grid)
    plant = Plant(arrays, grid.design.control_period_s, substeps)
    nominal, topology = plant.nominal_loads(), plant.full_topology()

    def scaled(z: float, i: float, p: float) -> Loads:
        return Loads(nominal.Y_S * z, nominal.I_A * i, nominal.P_W * p)

    V = np.asarray(V_start_V, dtype=float)
    start = scaled(*before)
    I_t = arrays.laplacian_S() @ V + start.Y_S * V + start.I_A + start.P_W / V
    state = plant.steady_state(V, I_t, topology)
    command = V + arrays.R_t_ohm * I_t
    loads = scaled(*after)
    for _ in range(ticks):
        state, _ = plant.advance(state, command, loads, topology)
    return HeldCommandExcursion(state.V_V.copy(), ticks, (grid.voltage.min_V, grid.voltage.max_V))
