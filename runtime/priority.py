"""Optional real-time scheduling for the tick loops: SCHED_FIFO while a loop runs.

Under Linux's ordinary scheduler a node woken by its measurement waits behind whatever
else is runnable (another node, the hub, an unrelated build) and can be preempted in the
middle of its tick. Under ``SCHED_FIFO`` it runs as soon as a core is free of FIFO work and
until it blocks again: a firmware task on an interrupt. ``dcmg up --rt-priority N`` gives
the nodes' loops priority N, the hub's N + 1 and the plant's N + 2 (N = 1 … 97): the plant
preempts a node at its tick's deadline, so the schedule is kept, and the hub preempts a
node to pass a frame on; the start-up before a loop and the outputs after it
(recordings, reports: seconds of CPU) run at the ordinary policy, so a run never holds
both cores at FIFO for long.

It needs the right to (root, CAP_SYS_NICE, or an ``RLIMIT_RTPRIO`` ≥ N, e.g. from
``/etc/security/limits.conf``); without it the run is refused before it starts, naming
the reason. Every loop under it blocks in ``select`` between frames (the real-time
plant's spin before a tick is 50 µs), so a FIFO process does not starve the machine; the
kernel's RT throttling (``/proc/sys/kernel/sched_rt_runtime_us``) is the backstop.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

from dcmg.errors import DcmgError

PRIORITY_RANGE = (1, 99)
"""SCHED_FIFO's priorities on Linux."""
ROLE_PRIORITY_OFFSET = {"node": 0, "hub": 1, "plant": 2}
"""A run's priorities above the one asked for, by process (``dcmg up --rt-priority N``)."""


class PriorityRefused(DcmgError, PermissionError):
    """The OS does not let this process run at the real-time priority asked for."""


def check_priority(priority: int, highest: int | None = None) -> None:
    """Raise :class:`PriorityRefused` unless the calling process may use SCHED_FIFO from
    ``priority`` up to ``highest`` (default: ``priority``; tried on the calling thread, then
    undone)."""
    lo, hi = PRIORITY_RANGE
    top = priority if highest is None else highest
    if not lo <= priority <= top <= hi:
        raise PriorityRefused(
            f"--rt-priority: expected {lo} … {hi - (top - priority)} (SCHED_FIFO), found {priority}"
        )
    with realtime_priority(top):
        pass


def scheduling() -> str:
    """The calling thread's policy as the OS reports it: ``"SCHED_FIFO 10"``, ``"SCHED_OTHER"``
    (``""`` where the OS does not say)."""
    if not hasattr(os, "sched_getscheduler"):
        return ""
    policy = os.sched_getscheduler(0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}  # fmt: skip
    name = names.get(policy, f"policy {policy}")
    return f"{name} {os.sched_getparam(0).sched_priority}" if policy in (os.SCHED_FIFO, os.SCHED_RR) else name


@contextlib.contextmanager
def realtime_priority(priority: int | None) -> Iterator[str]:
    """The calling thread at SCHED_FIFO ``priority`` while inside (None: unchanged), its
    previous policy and priority after; yields the policy in force inside (:func:`scheduling`)."""
    if priority is None:
        yield scheduling()
        return
    if not hasattr(os, "sched_setscheduler"):
        raise PriorityRefused("--rt-priority: this OS has no SCHED_FIFO (Linux only)")
    lo, hi = PRIORITY_RANGE
    if not lo <= priority <= hi:
        raise PriorityRefused(f"--rt-priority: expected {lo} … {hi} (SCHED_FIFO), found {priority}")
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        raise PriorityRefused(
            f"--rt-priority {priority}: the OS refused SCHED_FIFO ({exc.strerror}); it needs root, "
            f"CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority} (ulimit -r)"
        ) from None
    try:
        yield scheduling()
    finally:
        os.sched_setscheduler(0, policy, param)
