"""The oracle's report on one grid: model difference per block, the running plant's step against its
vector field (without and with the CPLs) and the sampled loop per corner.

Run: python benchmarks/oracle.py [GRID]   (default builtin:paper_4dg)
"""

from __future__ import annotations

import sys
import time

from dcmg.design.designer_loop import designer_loop
from dcmg.design.pipeline import run_design
from dcmg.physics.grid import resolve_grid
from dcmg.simulation.certificate import build
from dcmg.simulation.oracle import oracle_report


def main() -> None:
    grid = resolve_grid(sys.argv[1] if len(sys.argv) > 1 else "builtin:paper_4dg")
    result = run_design(grid)
    t0 = time.perf_counter()
    rep = oracle_report(result, designer_loop(result))
    print(
        f"grid {grid.name}: oracle {time.perf_counter() - t0:.2f} s, T_s = {rep.control_period_s * 1e3:g} ms, "
        f"T_c = {rep.consensus_period_s * 1e3:g} ms"
    )
    for block, diff in rep.model_difference.items():
        print(f"  {block:<34} {diff:.2e}")
    run = build(result)
    print(f"  {'plant step vs vector field':<34} {run.step_residual:.2e} (CPL removed)")
    print(f"  {'... with CPLs (exponential Euler)':<34} {run.cpl_residual:.2e}")
    print(
        f"  {'corner (Z ×, CPL ×)':<22} {'radius':>8} {'decay':>8} {'movable':>8} {'|δ| [V]':>8} {'Lyap.':>9}"
    )
    for f in rep.corners:
        print(
            f"  {f'{f.corner.impedance:g}, {f.corner.power:g}':<22} {f.spectral_radius:>8.5f} {f.decay_per_s:>8.3f} "
            f"{f.movable_decay_per_s:>8.3f} {f.max_shift_V:>8.3f} {f.lyapunov_contraction:>9.6f}"
        )


if __name__ == "__main__":
    main()
