"""Benchmark: reference simulation speed (simulated seconds per wall second) for the paper's
10 s scenario on the default grid, at the default control period (target ≥ 50×).

Run: python benchmarks/simulation.py
"""

from __future__ import annotations

import time

from dcmg.design.export import gain_sets
from dcmg.design.pipeline import run_design
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.simulation.certificate import certify
from dcmg.simulation.reference import SimOptions, simulate


def main() -> None:
    grid = builtin_grid()
    result = run_design(grid)
    gains = gain_sets(result, certify(result, samples=2000))
    scenario = load_scenario("builtin:paper_10s")
    print(
        f"reference simulation, {grid.name}, {scenario.name}, T_s = {grid.design.control_period_s * 1e3:g} ms"
    )
    for substeps in (1, 2, 4):
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            simulate(grid, gains, scenario, SimOptions(substeps=substeps))
            best = min(best, time.perf_counter() - t0)
        print(
            f"  {substeps} sub-step(s) per tick: {best:.2f} s wall, {scenario.duration_s / best:.1f}× real time"
        )


if __name__ == "__main__":
    main()
