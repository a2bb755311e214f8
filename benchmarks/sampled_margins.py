"""Benchmark: the sampled-loop certificate's margins (design/sampled.py) on a grid.

Run: python benchmarks/sampled_margins.py [GRID] (default: the built-in grid; GRID as for
``dcmg design``, or ``random:N`` for the generated N-DG grid of seed 1)
"""

from __future__ import annotations

import sys
import time

from dcmg.design.designer_loop import rebuilt_network
from dcmg.design.pipeline import run_design
from dcmg.design.sampled import sampled_certificate
from dcmg.physics.generate import random_grid
from dcmg.physics.grid import resolve_grid


def main() -> None:
    spec = sys.argv[1] if len(sys.argv) > 1 else None
    grid = random_grid(int(spec[7:]), seed=1) if spec and spec.startswith("random:") else resolve_grid(spec)
    t0 = time.perf_counter()
    result = run_design(grid)
    t1 = time.perf_counter()
    for note in result.warnings:
        print(f"warning: {note}")
    sec, d = result.secondary, grid.design
    if sec is None:
        print("no sharing layer: nothing to certify here")
        return
    cert = sampled_certificate(
        rebuilt_network(result), sec.weights, sec.gains, d.control_period_s, d.consensus_period_s
    )
    t2 = time.perf_counter()
    print(
        f"{'T_s [ms]':>9} {'T_c [ms]':>9} {'lost':>4} {'passed':>6} {'contraction':>12} {'decay [1/s]':>12} method"
    )
    for c in cert.cases:
        print(
            f"{c.T_s * 1e3:>9.3f} {c.T_c * 1e3:>9.3f} {c.lost_frames:>4} {c.passed!s:>6} {c.contraction:>12.6g} "
            f"{c.decay_per_s:>12.4g} {c.method}"
        )
    print(
        f"T_s range {cert.T_s_range_s[0] * 1e3:g}–{cert.T_s_range_s[1] * 1e3:g} ms, T_c range "
        f"{cert.T_c_range_s[0] * 1e3:g}–{cert.T_c_range_s[1] * 1e3:g} ms, lost frames {cert.lost_frames}, "
        f"box passed {cert.passed}; design {t1 - t0:.1f} s, certificate {t2 - t1:.1f} s"
    )


if __name__ == "__main__":
    main()
