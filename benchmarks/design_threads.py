"""Benchmark: the designer's dense LAPACK calls one after the other and side by side.

NumPy's ``eigvals`` and SciPy's ``schur`` hold the GIL through LAPACK; the designer's own
calls (``dcmg.design.lapack``) release it, so ``dcmg.design.parallel.ordered`` runs them on
both cores. Prints the wall time of each set of calls serially and through the pool, for
the NumPy/SciPy calls and the designer's, with one BLAS thread as the designer runs.

Run: python benchmarks/design_threads.py [size, default 450]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import scipy.linalg

from dcmg.blas import single_blas_thread
from dcmg.design import lapack, parallel


def timed(fn, items) -> tuple[float, float]:
    """(serial, pooled) wall seconds of ``fn`` over ``items``."""
    t = time.perf_counter()
    for item in items:
        fn(item)
    serial = time.perf_counter() - t
    t = time.perf_counter()
    list(parallel.ordered(fn, items))
    return serial, time.perf_counter() - t


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 450
    rng = np.random.default_rng(0)
    square = [rng.standard_normal((n, n)) for _ in range(8)]
    hamiltonian = [rng.standard_normal((2 * n, 2 * n)) for _ in range(4)]
    cases = (
        ("numpy.linalg.eigvals", np.linalg.eigvals, square),
        ("design.lapack.eigenvalues", lapack.eigenvalues, square),
        ("scipy.linalg.schur(sort='lhp')", lambda H: scipy.linalg.schur(H, sort="lhp"), hamiltonian),
        ("design.lapack.schur_stable_first", lapack.schur_stable_first, hamiltonian),
    )
    print(f"{parallel.workers()} workers, load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'call':<34} {'matrices':>9} {'serial s':>9} {'pooled s':>9}")
    with single_blas_thread():
        for name, fn, items in cases:
            serial, pooled = timed(fn, items)
            size = items[0].shape[0]
            print(f"{name:<34} {len(items):>3} × {size:<4} {serial:>9.2f} {pooled:>9.2f}")


if __name__ == "__main__":
    main()
