"""The designer's independent eigenvalue problems on every core, results in their order.

A large design spends its time in dense LAPACK calls on a few hundred rows (the sampled
loop's eigenvalues for each load corner and period of a gain fit, a Riccati equation for
each multiplier pair of a scan), one after the other; :func:`~dcmg.blas.single_blas_thread`
keeps BLAS to one thread, which is faster for matrices that size, so one core worked while
the other waited. LAPACK releases the GIL, so a thread pool runs these calls side by side:
:func:`ordered` hands back ``fn(item)`` for each item *in order*, computed up to one
worker's share ahead, and a caller that stops early (a gain candidate already worse than
the best, a scan's first feasible pair) closes the generator, which cancels what has not
started. Every task is a pure function of its item, so a design is the same bit for bit
with one worker or several: only what is computed ahead and then not needed differs.

``DCMG_DESIGN_WORKERS`` sets the number of workers (1: the calling thread alone, no pool);
by default one per core the process may run on, at most :data:`MAX_WORKERS`.
"""

from __future__ import annotations

import os
import queue
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future
from typing import TypeVar

from dcmg.errors import EnvironmentSettingError

T = TypeVar("T")
R = TypeVar("R")

MAX_WORKERS = 4
"""Beyond this the early stops of the callers waste more than the workers give (a gain
fit's evaluation stops at its first corner worse than the best)."""
ENV = "DCMG_DESIGN_WORKERS"
POOL_FROM_STATES = 40
"""Loops of fewer states solve in the calling thread (``ordered(..., states=n)``): their
LAPACK calls take well under a millisecond, and the Python around them (holding the GIL)
costs the second thread more than it gives. Measured on the corpus's 4-DG grids (24
states): mesh/stiff seed 1 designed in 0.58 s with one worker and 0.88 s with two; at 8 DGs
(49 states) 2.14 s and 1.94 s, at 16 (99 states) 11.8 s and 10.1 s."""

_lock = threading.Lock()
_pool: _Workers | None = None
_inside = threading.local()
"""``worker`` is set in the pool's threads: an :func:`ordered` called from a task runs in
that task's thread (waiting there for the pool's other threads could leave none to run)."""


class _Workers:
    """Daemon threads that run submitted calls (a pool that never keeps the interpreter
    from exiting: one idle between designs is no leftover)."""

    def __init__(self, n: int) -> None:
        self.size = n
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        for i in range(n):
            threading.Thread(target=self._serve, name=f"dcmg-design-{i}", daemon=True).start()

    def submit(self, fn: Callable[[T], R], item: T) -> Future[R]:
        future: Future[R] = Future()
        self._queue.put((future, fn, item))
        return future

    def retire(self) -> None:
        """Let every thread end once it has taken what is queued before this."""
        for _ in range(self.size):
            self._queue.put(None)

    def _serve(self) -> None:
        _inside.worker = True
        while (job := self._queue.get()) is not None:
            future, fn, item = job
            if not future.set_running_or_notify_cancel():
                continue  # cancelled before it started
            try:
                future.set_result(fn(item))
            except BaseException as exc:  # handed to the caller, raised where it reads the result
                future.set_exception(exc)


def workers() -> int:
    """The number of tasks :func:`ordered` runs at once (``DCMG_DESIGN_WORKERS``, else the
    cores this process may use, at most :data:`MAX_WORKERS`)."""
    asked = os.environ.get(ENV)
    if asked is not None:
        try:
            n = int(asked)
        except ValueError:
            n = 0
        if n < 1:
            raise EnvironmentSettingError(
                f"{ENV}: expected a whole number ≥ 1 of design workers, found {asked!r}"
            )
        return n
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(MAX_WORKERS, cores))


def _workers(n: int) -> _Workers:
    global _pool
    with _lock:
        if _pool is None or _pool.size != n:
            if _pool is not None:
                _pool.retire()
            _pool = _Workers(n)
        return _pool


def ordered(fn: Callable[[T], R], items: Iterable[T], states: int | None = None) -> Iterator[R]:
    """``fn(item)`` for each of ``items``, in their order, with up to :func:`workers` of them
    computing at once (one, in the calling thread, for a loop of fewer than
    :data:`POOL_FROM_STATES` ``states``). An exception of ``fn`` is raised where its result
    would be. Closing the generator (``break`` out of the loop over it) cancels the tasks
    not yet started; those already running finish and are dropped."""
    n = workers()  # read (and checked) whatever the size
    if (states is not None and states < POOL_FROM_STATES) or getattr(_inside, "worker", False):
        n = 1
    if n == 1:
        for item in items:
            yield fn(item)
        return
    pool = _workers(n)
    source = iter(items)
    pending: deque[Future[R]] = deque()
    try:
        for item in source:
            pending.append(pool.submit(fn, item))
            if len(pending) >= n:
                break
        while pending:
            done = pending.popleft()
            for item in source:  # keep n in flight: one more for the one taken
                pending.append(pool.submit(fn, item))
                break
            yield done.result()
    finally:
        for future in pending:
            future.cancel()
