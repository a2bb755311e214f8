"""When a node's tick runs: the lockstep and the real-time driver.

- Lockstep: the tick is the arrival of this node's measurement frame and time is the
  plant's tick count. A consensus tick uses the values every neighbour (and this node)
  published at the *previous* consensus round, identified by the frame's Seq, and waits
  for them (``consensus_wait_s``, wall clock), because the consensus bus and the HIL bus
  are not ordered with each other. Every node then works on the same snapshot one
  consensus period old, whatever the arrival order: deterministic, and the reference
  simulation's semantics.
- Real time: event-driven, as firmware on a receive interrupt. Each new measurement is
  answered at once with one command for its tick (a batch of queued measurements with
  one, for the newest); consensus inputs by round as in lockstep, without waiting. No
  tick is ever answered twice; without measurements a watchdog tick keeps faults, state
  and status going.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from dcmg.contract.faults import Fault
from dcmg.contract.states import NodeState

if TYPE_CHECKING:
    from dcmg.firmware_sim.node import Node

LOCKSTEP_IDLE_POLL_S = 0.05
"""Lockstep: how long one poll of the idle main loop waits for a frame (wall clock)."""
PENDING_POLL_S = 1e-3
"""Lockstep: while a tick waits for consensus inputs, polls wait at most this long."""
HEARTBEAT_S = 0.1
"""Lockstep: the status frame's period (wall clock) until the plant's first PlantSync; from
then on status frames are paced by ticks (the logic's status period)."""
REALTIME_POLL_S = 0.01
"""Real time: the longest single wait on the buses [s, wall clock]."""
FLOWING_PERIODS = 2
"""Real time: measurements flow while the last one is younger than this many periods."""
BOOT_WATCHDOG_PERIODS = 5
"""Real time without gains: a watchdog tick every this many control periods."""
DEADLINE_SHARE = 0.5
"""Real time: a tick that sends its command later than this share of a control period
after its measurement arrived is a deadline miss."""


class Driver(Protocol):
    def answers_first(self) -> bool:
        """A poll hands the node's PlantSync and measurements over first and ticks right after
        them, before the batch's other frames (real time: the command before the mailbox)."""
        ...

    def on_measurement(self) -> None:
        """The logic has just taken a new measurement."""
        ...

    def poll_timeout(self, timeout: float) -> float:
        """How long a poll asked to wait ``timeout`` may block [s, wall clock]."""
        ...

    def after_poll(self) -> None: ...

    def wakes_on_hil_only(self) -> bool:
        """A poll now waits for the HIL link only (the other bus is read when it wakes)."""
        ...

    def tick(self) -> None:
        """Run one control tick now."""
        ...

    def serve(self) -> None:
        """One turn of the node process's main loop."""
        ...


class LockstepDriver:
    """Ticks on measurement frames, consensus inputs by round."""

    def __init__(
        self, node: Node, consensus_wait_s: float, wall_clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.node = node
        self.consensus_wait_s = consensus_wait_s
        self.wall_clock = wall_clock
        self.pending_since: float | None = None
        """Wall time at which a measurement arrived whose tick has not run yet."""
        self._last_beat = -float("inf")

    def on_measurement(self) -> None:
        self.pending_since = self.wall_clock()
        self.try_tick()

    def poll_timeout(self, timeout: float) -> float:
        return timeout if self.pending_since is None else min(timeout, PENDING_POLL_S)

    def answers_first(self) -> bool:
        return False  # a tick may wait for a consensus frame of the same batch

    def wakes_on_hil_only(self) -> bool:
        return False  # a consensus tick may wait for a frame of the microgrid bus

    def after_poll(self) -> None:
        self.try_tick()

    def try_tick(self) -> None:
        """Run the pending tick once its consensus inputs are in (or waited for)."""
        if self.pending_since is None:
            return
        logic = self.node.logic
        if (
            logic.missing_inputs(logic.plant_tick.value, self.node.clock.now())
            and self.wall_clock() - self.pending_since < self.consensus_wait_s
        ):
            return
        self.pending_since = None
        self.tick()

    def tick(self) -> None:
        logic = self.node.logic
        k = logic.plant_tick.value
        seq = logic.consensus_round(k)
        self.node.run_tick(k, logic.inbox.round(seq) if seq is not None else None)

    def serve(self) -> None:
        """Poll the buses; until the plant ticks, send the status frame now and then."""
        self.node.poll(LOCKSTEP_IDLE_POLL_S)
        waiting = self.node.counters.ticks == 0 and not self.node.logic.plant_synced
        if waiting and self.wall_clock() - self._last_beat > HEARTBEAT_S:
            self.node.heartbeat()
            self._last_beat = self.wall_clock()


@dataclass
class RealtimeCounters:
    """What the real-time driver saw, beyond the logic's counters (in the node's report)."""

    measurements_superseded: int = 0
    """Measurements a newer one replaced before the node could tick on them (the node was
    descheduled): the node ticks once, on the newest."""
    duplicate_measurements: int = 0
    """Measurements of a tick the node had already commanded (not ticked again)."""
    measurement_gaps: int = 0
    """Ticks of the plant for which no measurement reached the node."""
    watchdog_ticks: int = 0
    """Ticks without a new measurement (state, faults and status only, no command)."""


class RealtimeDriver:
    """Event-driven, as firmware on a SYNC/receive interrupt: each new measurement is
    answered at once with exactly one command for its tick.

    The consensus inputs follow the lockstep rule (the previous round, by Seq) without
    waiting for late ones. Without measurements a watchdog tick runs every measurement
    timeout: faults, state and status go on, no command (a command would repeat a tick
    already answered). A poll's other frames wait until the measurement's command is out, as
    an interrupt's work comes before the mailbox's (:meth:`answers_first`).
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self.counters = RealtimeCounters()
        self.pending = False
        """A measurement arrived whose tick has not run yet."""
        self.commanded: int | None = None
        """The plant tick (unwrapped) of the last command sent."""
        self._last_tick_s = -float("inf")

    def on_measurement(self) -> None:
        if self.pending:
            self.counters.measurements_superseded += 1
        self.pending = True

    def poll_timeout(self, timeout: float) -> float:
        return timeout

    def answers_first(self) -> bool:
        """Unless a consensus round lasts one tick: then a neighbour's frame of the round the
        next tick uses may come in the same batch as that tick's measurement."""
        c = self.node.logic.tick_constants()
        return c is None or c.consensus_ticks > 1

    def wakes_on_hil_only(self) -> bool:
        """While measurements come (the last one within :data:`FLOWING_PERIODS` periods, the
        node running, rounds of two ticks or more), only the next one wakes the node: the
        microgrid bus's frames (consensus, status, diagnostics) are read with it, not each
        in a wake-up of its own while the tick's commands are owed. A neighbour's frame of
        round r comes after its command of tick r·n_c, so it is in by tick r·n_c + 2 ≤
        (r + 1)·n_c, where it is used; a diagnostic request waits one period more."""
        logic = self.node.logic
        meas, c = logic.meas, logic.tick_constants()
        if meas is None or c is None or c.consensus_ticks < 2 or logic.state != NodeState.RUNNING:
            return False
        return self.node.clock.now() - meas.received_s < FLOWING_PERIODS * self.node.period_s

    def after_poll(self) -> None:
        """Answer the newest measurement of the poll (one tick for the whole batch)."""
        if not self.pending:
            return
        self.pending = False
        if self.node.logic.plant_tick.value == self.commanded:
            self.counters.duplicate_measurements += 1
            return
        self.tick()

    def tick(self) -> None:
        """Answer the current measurement, or run a watchdog tick if it was answered."""
        logic = self.node.logic
        k = logic.plant_tick.value
        if logic.meas is None or k == self.commanded:
            self._watchdog_tick(k)
            return
        if self.commanded is not None and k > self.commanded + 1:
            self.counters.measurement_gaps += k - self.commanded - 1
        self.commanded = k
        seq = logic.consensus_round(k)
        self.node.run_tick(k, logic.inbox.round(seq) if seq is not None else None)
        self._last_tick_s = self.node.clock.now()
        if self._last_tick_s - logic.meas.received_s > DEADLINE_SHARE * self.node.period_s:
            logic.counters.deadline_misses += 1
            logic.faults |= Fault.DEADLINE_MISSED

    def _watchdog_tick(self, k: int) -> None:
        """Once the measurement is older than its timeout: faults, state and status (the
        law does not run without a fresh measurement); no command is sent."""
        logic, now = self.node.logic, self.node.clock.now()
        if logic.meas is not None and now - logic.meas.received_s <= self.watchdog_s():
            return
        self.counters.watchdog_ticks += 1
        self.node.run_tick(k, None, status_only=True)
        self._last_tick_s = self.node.clock.now()

    def watchdog_s(self) -> float:
        """How long the node waits for a measurement before a watchdog tick [s, node time]."""
        gains = self.node.logic.gains
        return gains.timeouts.measurement_s if gains else BOOT_WATCHDOG_PERIODS * self.node.period_s

    def serve(self) -> None:
        """Wait for frames; run a watchdog tick when measurements stay away."""
        clock = self.node.clock
        wait = self._quiet_since() + self.watchdog_s() - clock.now()
        self.node.poll(min(max(clock.wall_s(wait), 0.0), REALTIME_POLL_S))
        if clock.now() - self._quiet_since() > self.watchdog_s():
            self._watchdog_tick(self.node.logic.plant_tick.value)

    def _quiet_since(self) -> float:
        """The last tick or measurement [s, node time]: the watchdog counts from there."""
        meas = self.node.logic.meas
        return max(self._last_tick_s, meas.received_s if meas else -float("inf"))
