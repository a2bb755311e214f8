"""Benchmark: operating-point solve time for 4 … 64 DGs (target < 0.1 s at 64 DGs).

Run: python benchmarks/operating_point.py
"""

from __future__ import annotations

import platform
import time

from dcmg.physics.generate import random_grid
from dcmg.physics.model import grid_arrays
from dcmg.physics.operating_point import solve_operating_point


def main() -> None:
    print(
        f"operating point (Newton + homotopy + bounded 1-D search) on {platform.processor() or platform.machine()}"
    )
    print(f"{'DGs':>4} {'lines':>5} {'best of 5 [ms]':>15} {'residual [A]':>13} {'I_s':>7}")
    for n in (4, 8, 16, 32, 64):
        arr = grid_arrays(random_grid(n, seed=1))
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            op = solve_operating_point(arr, 45.6, 50.4)
            times.append(time.perf_counter() - t0)
        print(
            f"{n:>4} {arr.n_line:>5} {min(times) * 1e3:>15.1f} {op.residual_A:>13.2e} {op.sharing_ratio:>7.4f}"
        )


if __name__ == "__main__":
    main()
