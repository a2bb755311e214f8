"""One BLAS thread for the designer's and the certificate's small matrices.

Their matrices have tens to a few hundred rows, and their time goes to many small
eigenvalue, Schur and Riccati solves: OpenBLAS's worker threads cost more than they give
there. On this project's 2-core machine a generated 16-DG design took 39.4 s with the
default two threads and 16.6 s with one, its certificate 3.4 s and 2.2 s
(``python benchmarks/design.py 16``, with and without ``OPENBLAS_NUM_THREADS=1``).
:func:`single_blas_thread` limits every BLAS library loaded in the process for the
duration of a call (threadpoolctl) and restores the user's setting afterwards; without
threadpoolctl (a node-side install, which has no designer) it does nothing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_blas_thread() -> Iterator[None]:
    """Context manager and decorator: one BLAS thread inside, the previous limits after."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
