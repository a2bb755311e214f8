"""The local anti-windup search of the built-in grid per control period (docs/theory.md §4.3.2).

For each T_s: the dead-zone sector θ the pipeline settled on, each DG's accepted K_aw (and
k in K_aw,0 / 2^k), its ρ_V as a share of the unsaturated best, the accepted slack t*/ε, how
far the independent check clears its margin (−λ_max(M + ½ diag m) / min m) and the network γ.

Run: python benchmarks/local_search.py [T_s_ms ...]   (default: 0.05 0.1 0.2 0.5 1 2)
"""

from __future__ import annotations

import sys

import cvxpy as cp
import numpy as np

import dcmg.design.local as local
from dcmg.design.pipeline import run_design
from dcmg.physics.grid import builtin_grid, with_design


def _search(result) -> tuple[list, list]:
    """The DGs designed again at the result's options, with every saturated solve recorded."""
    log = []
    solve = local._AntiWindupLmis.solve

    def spy(self, K_aw, rho_target):
        out = solve(self, K_aw, rho_target)
        log.append((self.dg.name, out[0], out[1]))
        return out

    local._AntiWindupLmis.solve = spy
    try:
        again = [local.design_local(p, result.local_options) for p in result.plants]
    finally:
        local._AntiWindupLmis.solve = solve
    return again, log


def main() -> None:
    periods_ms = [float(a) for a in sys.argv[1:]] or [0.05, 0.1, 0.2, 0.5, 1.0, 2.0]
    print("T_s [ms]  θ     DG   K_aw      k    ρ_V [S]  share  t*/ε   check/min(m)  γ       statuses")
    for T_ms in periods_ms:
        result = run_design(with_design(builtin_grid(), control_period_s=T_ms * 1e-3))
        opts = result.local_options
        _, log = _search(result)
        statuses = sorted({s for _, s, _ in log})
        for plant, d in zip(result.plants, result.local, strict=True):
            cons, _, rho_V, _ = local._certify(plant, d.K, 0.0, opts, None, saturation=False)
            local._solve(cons, cp.Maximize(rho_V), opts.solver)
            k = np.log2(local.default_anti_windup(d.K, opts) / d.K_aw)
            accepted = max(t for name, _, t in log if name == plant.name)
            check = -local.local_lmi_violation(plant, d, opts) / local.design_margins(plant, d, opts).min()
            print(
                f"{T_ms:8.2f}  {opts.saturation_theta:<4g}  {plant.name:<4} {d.K_aw:<9.4g} {k:<4.0f} "
                f"{d.rho[0]:<8.4f} {d.rho[0] / float(rho_V.value):<6.3f} {accepted / opts.margin:<6.2f} "
                f"{check:<13.2f} {result.global_design.gamma:<7.4g} {','.join(statuses)}"
            )


if __name__ == "__main__":
    main()
