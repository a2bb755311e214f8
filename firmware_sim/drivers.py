"""When a node's tick runs: the lockstep and the real-time driver.

- Lockstep: the tick is the arrival of this node's measurement frame and time is the
  plant's tick count. A consensus tick uses the values every neighbour (and this node)
  published at the *previous* consensus round, identified by the frame's Seq, and waits
  for them (``consensus_wait_s``, wall clock), because the consensus bus and the HIL bus
  are not ordered with each other. Every node then works on the same snapshot one
  consensus period old, whatever the arrival order: deterministic, and the reference
  simulation's semantics.
- Real time: the node keeps its own absolute-deadline timer, phase-locked to the
  measurement frames, and uses the latest measurement and the latest consensus values
  with their age (stale ones are dropped by the logic).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from dcmg.contract.faults import Fault

if TYPE_CHECKING:
    from dcmg.firmware_sim.node import Node

LOCKSTEP_IDLE_POLL_S = 0.05
"""Lockstep: how long one poll of the idle main loop waits for a frame (wall clock)."""
PENDING_POLL_S = 1e-3
"""Lockstep: while a tick waits for consensus inputs, polls wait at most this long."""
HEARTBEAT_S = 0.1
"""Lockstep: the status frame's period (wall clock) before the plant's first tick."""
REALTIME_POLL_S = 0.01
"""Real time: the longest single wait on the buses before the next deadline."""


class Driver(Protocol):
    def on_measurement(self) -> None:
        """The logic has just taken a new measurement."""
        ...

    def poll_timeout(self, timeout: float) -> float:
        """How long a poll asked to wait ``timeout`` may block [s, wall clock]."""
        ...

    def after_poll(self) -> None: ...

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

    def after_poll(self) -> None:
        self.try_tick()

    def try_tick(self) -> None:
        """Run the pending tick once its consensus inputs are in (or waited for)."""
        if self.pending_since is None:
            return
        logic = self.node.logic
        waited = self.wall_clock() - self.pending_since
        if (
            logic.missing_inputs(logic.plant_tick.value, self.node.clock.now())
            and waited < self.consensus_wait_s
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
        if self.node.counters.ticks == 0 and self.wall_clock() - self._last_beat > HEARTBEAT_S:
            self.node.heartbeat()
            self._last_beat = self.wall_clock()


class RealtimeDriver:
    """Ticks on an absolute-deadline timer, the latest consensus values."""

    def __init__(self, node: Node, sync_offset: float) -> None:
        self.node = node
        self.sync_offset = sync_offset
        self.meas_arrival_s: float | None = None
        self.deadline_s: float | None = None

    def on_measurement(self) -> None:
        meas = self.node.logic.meas
        self.meas_arrival_s = meas.received_s if meas else None

    def poll_timeout(self, timeout: float) -> float:
        return timeout

    def after_poll(self) -> None:
        """Real-time ticks run on the timer, not on arrivals."""

    def tick(self) -> None:
        logic = self.node.logic
        # k numbers the node's own ticks, this one included
        self.node.run_tick(logic.counters.ticks + 1, dict(logic.inbox.latest))

    def serve(self) -> None:
        if self.deadline_s is None:
            self.deadline_s = self.node.clock.now() + self.node.period_s
        self.deadline_s = self.step(self.deadline_s)

    def step(self, deadline_s: float) -> float:
        """Handle frames until ``deadline_s``, run one tick, return the next deadline
        (absolute deadlines, so jitter does not accumulate into drift)."""
        node, clock = self.node, self.node.clock
        while (remaining := deadline_s - clock.now()) > 0:
            node.poll(min(clock.wall_s(remaining), REALTIME_POLL_S))
        period = node.period_s
        if clock.now() - deadline_s > 0.5 * period:
            node.counters.deadline_misses += 1
            node.logic.faults |= Fault.DEADLINE_MISSED
        self.tick()
        if self.meas_arrival_s is None:
            return deadline_s + period
        # phase lock: the next tick is sync_offset after the next expected measurement
        nxt = self.meas_arrival_s + self.sync_offset * period
        now = clock.now()
        while nxt <= now:
            nxt += period
        return nxt
