"""How late the kernel may wake a sleeping process: Linux's per-thread timer slack.

A ``select`` with a timeout wakes up to the thread's timer slack after its deadline (50 µs
by default for ordinary threads), which is 5 % of a 1 ms control period. A real-time plant
or node asks for 1 µs (``prctl(PR_SET_TIMERSLACK)``, allowed to every process), so its
short sleeps before a deadline end on time and it needs to spin less. Elsewhere (another
OS, no libc) nothing changes and the caller is told so.
"""

from __future__ import annotations

import ctypes
import sys

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
REALTIME_SLACK_NS = 1_000
"""The slack a real-time process asks for [ns]."""


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack [ns]; None where the OS has no such setting."""
    libc = _libc()
    return None if libc is None else int(libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))


def set_timer_slack(slack_ns: int = REALTIME_SLACK_NS) -> int | None:
    """Set the calling thread's timer slack [ns] (threads it starts later inherit it);
    returns the slack now in force, None where the OS has no such setting."""
    libc = _libc()
    if libc is None or libc.prctl(PR_SET_TIMERSLACK, slack_ns, 0, 0, 0) != 0:
        return None
    return timer_slack_ns()
