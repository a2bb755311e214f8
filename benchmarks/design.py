"""Benchmark: design time per stage and certificate time for 4 … 64 DGs.

``other`` sums the remaining stages, listed by name under the row: the ones the designer
ran again or did not take (voltage loops placed for T_s only, the sharing layer of a
design it discarded), the line indices, the whole-network certificate when the
compositional one fails. When the T_s-only loops are taken, "local" is the time of the
discarded range-bandwidth loops and the loops used are under "other".

Run: python benchmarks/design.py [max_dgs]
"""

from __future__ import annotations

import sys
import time

from dcmg.design.pipeline import run_design
from dcmg.errors import DcmgError
from dcmg.physics.generate import random_grid
from dcmg.simulation.certificate import certify


def main() -> None:
    top = int(sys.argv[1]) if len(sys.argv) > 1 else 64
    sizes = [n for n in (4, 8, 16, 32, 64) if n <= top]
    print(
        f"{'DGs':>4} {'lines':>5} {'op.point':>9} {'local':>8} {'global':>8} {'sharing':>8} {'other':>8} {'total':>8} "
        f"{'certificate':>12} {'slowest pole':>13} {'movable':>8} {'links':>5} {'gamma':>8}"
    )
    for n in sizes:
        grid = random_grid(n, seed=1)
        t0 = time.perf_counter()
        try:
            result = run_design(grid)
        except DcmgError as exc:
            print(f"{n:>4} {grid.n_line:>5} design failed after {time.perf_counter() - t0:.1f} s: {exc}")
            continue
        total = time.perf_counter() - t0
        t1 = time.perf_counter()
        cert = certify(result, samples=100_000)
        tc = time.perf_counter() - t1
        s = result.stage_seconds
        listed = ("operating point", "local LMIs", "global LMI", "sharing layer")
        other = {k: v for k, v in s.items() if k not in listed}
        print(
            f"{n:>4} {grid.n_line:>5} {s['operating point']:>8.3f}s {s['local LMIs']:>7.2f}s {s['global LMI']:>7.2f}s "
            f"{s.get('sharing layer', 0.0):>7.2f}s {sum(other.values()):>7.2f}s {total:>7.2f}s {tc:>11.2f}s {cert.slowest_pole_per_s:>12.4f} "
            f"{cert.slowest_controllable_pole_per_s:>8.3f} {len(result.secondary.links) if result.secondary else 0:>5} "
            f"{cert.gamma:>8.3g}" + ("" if cert.passed else "  CERTIFICATE FAILED")
        )
        named = [f"{k} {v:.2f} s" for k, v in other.items() if v >= 0.005]
        if named:
            print("      other: " + ", ".join(named))


if __name__ == "__main__":
    main()
