"""When the plant ticks and which command each tick applies: the plant's run loops.

- Lockstep: every tick waits for every node's command of that tick (reproducible bit for
  bit; the wall clock only bounds a hang).
- Real time: ticks start on a monotonic-clock schedule (sleep, then a short spin before
  each start), and a tick's window closes at the next start. When the plant overruns (a
  slot has already ended when it gets to it), the slots lost are skipped, not caught up:
  the schedule moves on to the slot now running and the next tick starts there, so an
  overrun costs its own time once instead of a burst of back-to-back ticks that overruns
  again. The skipped slots are counted (simulated time then lags the wall clock by them).
  A command that arrives after its tick's window closed is applied when the next window
  closes, as a PWM register written late takes effect at the next period.

:class:`CommandLatch` keeps the honest account of every (DG, tick): on time, late (applied
one tick later), missed (never arrived in time for either), and the duplicate and stale
commands that were ignored; with the latency of every command that arrived, per window
(:attr:`CommandLatch.closed_latency_s`, which the plant spools with its trace).
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dcmg.runtime.plant_process import PlantProcess

TICK_MOD = 65536
"""The command frames' Tick signal wraps at 16 bits."""
DRAIN_POLL_S = 0.05
"""The longest single wait on the buses [s, wall clock]."""


@dataclass(frozen=True)
class CommandAccount:
    """The plant's account of the nodes' commands over a run (counts of (DG, tick) pairs
    and of frames)."""

    on_time: int
    late: int
    """Arrived after their tick's window closed; applied when the next one closed."""
    missed: int
    """Never arrived while they could still be applied: the last command was held."""
    duplicate: int
    """Second and later commands of a node for one tick (ignored)."""
    stale: int
    """Commands for a tick older than the previous one, or for a future one (ignored)."""
    missed_by_dg: tuple[int, ...] = ()
    """The missed commands by DG index."""


class CommandLatch:
    """Collects the commands of one tick window at a time, per DG index.

    ``open(tick)`` starts the window of plant tick ``tick`` (its measurements just went
    out); ``offer`` takes a decoded command; ``close`` returns each DG's command to apply
    (None: hold) and moves on.
    """

    def __init__(self, n: int) -> None:
        """``n`` DGs."""
        self.n = n
        self.tick = -1
        self._sent_s = self._prev_sent_s = 0.0
        self._on_time: list[tuple[float, bool] | None] = [None] * n
        self._late: list[tuple[float, bool] | None] = [None] * n
        self._prev_missing = [False] * n
        """DG indices whose command of the previous tick had not arrived when it closed."""
        self.counts = {"on_time": 0, "late": 0, "missed": 0, "duplicate": 0, "stale": 0}
        self.missed_by_dg = [0] * n
        self._latency_s = np.full((2, n), np.nan)
        self.closed_latency_s = np.full((2, n), np.nan)
        """The last closed window's latencies [s, wall]: row 0 each DG's command for that
        tick, row 1 its late command for the tick before; NaN where none arrived."""

    def open(self, tick: int, sent_s: float) -> None:
        """Start tick ``tick``'s window; its measurements went out at ``sent_s`` [s, wall]."""
        self._prev_sent_s = self._sent_s
        self.tick, self._sent_s = tick, sent_s

    @property
    def complete(self) -> bool:
        """Every DG's command of the open tick is in."""
        return all(c is not None for c in self._on_time)

    def answered(self) -> set[int]:
        """DG indices whose command of the open tick is in."""
        return {k for k, c in enumerate(self._on_time) if c is not None}

    def offer(self, k: int, tick16: int, command_V: float, saturated: bool, arrived_s: float) -> str:
        """Take DG ``k``'s command for 16-bit tick ``tick16``; returns how it was counted."""
        if tick16 == self.tick % TICK_MOD:
            if self._on_time[k] is not None:
                return self._count("duplicate")
            self._on_time[k] = (command_V, saturated)
            self._latency_s[0, k] = arrived_s - self._sent_s
            return self._count("on_time")
        if tick16 == (self.tick - 1) % TICK_MOD:
            if not self._prev_missing[k] or self._late[k] is not None:
                return self._count("duplicate")
            self._late[k] = (command_V, saturated)
            self._latency_s[1, k] = arrived_s - self._prev_sent_s
            self._prev_missing[k] = False
            return self._count("late")
        return self._count("stale")

    def _count(self, kind: str) -> str:
        self.counts[kind] += 1
        return kind

    def close(self) -> list[tuple[float, bool] | None]:
        """End the open window: each DG's on-time command, else its previous tick's late
        one, else None (hold). A previous-tick command still missing now is missed. The
        window's latencies move to :attr:`closed_latency_s`."""
        out = [on if on is not None else late for on, late in zip(self._on_time, self._late, strict=True)]
        self.counts["missed"] += sum(self._prev_missing)
        for k, missing in enumerate(self._prev_missing):
            self.missed_by_dg[k] += missing
        self._prev_missing = [c is None for c in self._on_time]
        self._on_time, self._late = [None] * self.n, [None] * self.n
        self.closed_latency_s, self._latency_s = self._latency_s, self.closed_latency_s
        self._latency_s.fill(np.nan)
        return out

    def account(self) -> CommandAccount:
        """The account so far; commands still owed at the end count as missed."""
        c = self.counts
        return CommandAccount(
            on_time=c["on_time"],
            late=c["late"],
            missed=c["missed"] + sum(self._prev_missing),
            duplicate=c["duplicate"],
            stale=c["stale"],
            missed_by_dg=tuple(m + p for m, p in zip(self.missed_by_dg, self._prev_missing, strict=True)),
        )


class Pacer:
    """A tick schedule on the monotonic clock: slot k starts at t0 + k·period [s, wall].

    ``wait_until`` sleeps in the bus wait until ``spin_s`` before the instant and spins
    (zero-timeout polls) for the rest, so a tick starts within microseconds of its slot
    instead of within the OS's sleep granularity.
    """

    def __init__(self, period_s: float, spin_s: float, clock=time.perf_counter) -> None:
        self.period_s, self.spin_s, self.clock = period_s, spin_s, clock
        self.t0 = clock()

    def start_s(self, k: int) -> float:
        return self.t0 + k * self.period_s

    def align(self, k: int) -> int:
        """Make slot ``k`` the one now running if it has already ended (the plant overran):
        the schedule shifts by the slots lost, which are returned (0 on time)."""
        lost = int((self.clock() - self.start_s(k)) / self.period_s)
        if lost > 0:
            self.t0 += lost * self.period_s
        return max(lost, 0)

    def wait_until(self, t_s: float, poll) -> None:
        """Call ``poll(timeout)`` until ``t_s``; the last ``spin_s`` with zero timeouts."""
        while (rest := t_s - self.clock()) > 0:
            poll(0.0 if rest <= self.spin_s else min(rest - self.spin_s, DRAIN_POLL_S))


def hold_for_supervisor() -> None:
    """Stop this process until it is continued (SIGCONT): the launcher sees the plant
    stopped with the tick before the held one sent, executes that tick's process faults and
    continues it. A signal, not a wait on a pipe: the plant needs no file or socket for it, and
    a stopped plant costs nothing while a node is killed or restarted."""
    os.kill(os.getpid(), signal.SIGSTOP)


def run_lockstep(plant: PlantProcess, ticks: int) -> CommandLatch:
    """Every tick waits for every command of that tick (up to the lockstep timeout) from
    every node still present (:mod:`dcmg.runtime.presence`: a dead node costs one timeout)."""
    latch = CommandLatch(len(plant.ids))
    holds = set(plant.config.hold_before_ticks)
    for k in range(ticks):
        if k in holds:
            hold_for_supervisor()
        latch.open(k, plant.send_tick(k))
        end = time.monotonic() + plant.config.lockstep_timeout_s
        while not plant.presence.complete(latch.answered()) and time.monotonic() < end:
            plant.drain(DRAIN_POLL_S, latch)
        plant.presence.update(k, latch.answered())
        plant.end_tick(latch.close(), latch.closed_latency_s)
    return latch


def run_realtime(plant: PlantProcess, ticks: int) -> tuple[CommandLatch, int]:
    """Ticks on the wall clock; returns the latch and the number of slots skipped. The plant
    waits for nobody, so there is no presence to keep (it is the lockstep wait's): the
    latch counts each DG's late and missed commands (every late command made a one-tick
    "absence" span, thousands a minute, listed in the summary)."""
    cfg = plant.config
    latch = CommandLatch(len(plant.ids))
    pacer = Pacer(cfg.control_period_s / cfg.time_scale, cfg.spin_s)
    skipped = 0
    for k in range(ticks):
        skipped += pacer.align(k)
        latch.open(k, plant.send_tick(k))
        pacer.wait_until(pacer.start_s(k + 1), lambda timeout: plant.drain(timeout, latch))
        plant.end_tick(latch.close(), latch.closed_latency_s)
    return latch, skipped
