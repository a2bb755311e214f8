"""Benchmark: design and certify the generated grid corpus (issue #16), family by family.

Run: python benchmarks/corpus.py [--max-dgs N | --sizes 4 8 …] [--seeds K] [--samples S]

Per grid: pass/fail, design time, certificate time (with the oracle), γ (* the sharing
layer's whole-loop γ where the compositional network LMI has none), the oracle's
sampled slowest movable mode at the worst envelope corner, and the largest relative
difference between the designer's model and the linearised running code; then the pass
rate per family and size. Failures print the first line of their error.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from dcmg.design.designer_loop import designer_loop
from dcmg.design.pipeline import run_design
from dcmg.errors import DcmgError
from dcmg.physics.generate import GenerateOptions, random_grid
from dcmg.simulation.certificate import certify
from dcmg.simulation.oracle import MODEL_TOLERANCE, oracle_report

FAMILIES = {
    "radial/cable": GenerateOptions(family="radial", lines="cable", rating_spread=5.0, reference_spread=0.02),
    "ring/lv": GenerateOptions(family="ring", lines="lv", rating_spread=10.0, vsc_headroom=0.6),
    "mesh/stiff": GenerateOptions(family="mesh", lines="stiff", rating_spread=10.0),
    "meshed/wide": GenerateOptions(
        family="meshed",
        lines="wide",
        rating_spread=10.0,
        reference_spread=0.03,
        vsc_floor=0.2,
        vsc_headroom=0.4,
    ),
}
SIZES = (4, 8, 16, 32, 64)


def run_one(family: str, n: int, seed: int, samples: int) -> tuple[bool, str]:
    """Design, certify and oracle-check one grid; prints its row and returns (passed, row)."""
    grid = random_grid(n, seed, options=FAMILIES[family])
    t0 = time.perf_counter()
    try:
        result = run_design(grid)
    except DcmgError as exc:
        first = str(exc).splitlines()[0]
        return False, f"{family:<13} {n:>3} {seed:>4} FAIL design {time.perf_counter() - t0:7.1f}s: {first}"
    design_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    cert = certify(result, samples=samples)
    rep = oracle_report(result, designer_loop(result))
    cert_s = time.perf_counter() - t1
    worst = rep.worst
    oracle_ok = rep.max_difference <= MODEL_TOLERANCE and all(
        f.spectral_radius < 1.0 and f.lyapunov_contraction < 1.0 and f.max_shift_V < rep.shift_limit_V
        for f in rep.corners
    )
    ok = cert.passed and oracle_ok
    why = (
        ""
        if ok
        else "  " + "; ".join(c.name for c in cert.failures())[:160] + ("" if oracle_ok else " oracle")
    )
    gamma = f"{cert.gamma:>9.4g}" if np.isfinite(cert.gamma) else f"{cert.sharing_gamma:>8.4g}*"
    row = (
        f"{family:<13} {n:>3} {seed:>4} {'pass' if ok else 'FAIL':<4} {design_s:>9.2f}s {cert_s:>8.2f}s "
        f"{gamma} {worst.movable_decay_per_s:>10.3f} {rep.max_difference:>9.2e}{why}"
    )
    return ok, row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-dgs", type=int, default=64, help="largest grid size to run")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="grid sizes to run")
    parser.add_argument("--seeds", type=int, default=2, help="grids per family and size")
    parser.add_argument("--samples", type=int, default=20_000, help="sampled dissipation checks per DG")
    args = parser.parse_args()
    print(
        f"{'family':<13} {'DGs':>3} {'seed':>4} {'ok':<4} {'design':>10} {'cert':>9} {'gamma':>9} {'movable':>10} {'model diff':>9}"
    )
    print(f"{'':<13} {'':>3} {'':>4} {'':<4} {'':>10} {'':>9} {'':>9} {'[1/s]':>10}")
    tally: dict[tuple[str, int], list[bool]] = defaultdict(list)
    for n in (s for s in args.sizes if s <= args.max_dgs):
        for family in FAMILIES:
            for seed in range(1, args.seeds + 1):
                ok, row = run_one(family, n, seed, args.samples)
                tally[family, n].append(ok)
                print(row, flush=True)
    print("\npass rate per family and size")
    for (family, n), oks in tally.items():
        print(f"  {family:<13} {n:>3} DGs: {sum(oks)}/{len(oks)}")
    total = [ok for oks in tally.values() for ok in oks]
    print(f"  all: {sum(total)}/{len(total)}")
    print(
        "\nγ: the network LMI's L2 bound w → z; * the sharing layer's whole-loop γ (the "
        "compositional network LMI has no solution, so no γ of the local loops alone)"
    )


if __name__ == "__main__":
    main()
