"""The launcher's view of simulated time, and the frames it injects on schedule.

:class:`TickWatch` reads the plant's tick from the counter the plant shares
(:mod:`dcmg.runtime.tick_counter`: no frame a tick for the launcher to read), counts the
nodes' status frames on the launcher's capture of the buses, and keeps the last frames of
every ID a replay names. :class:`Injector` is a separate bus client (so the capture logs what it
sends): at an injection's tick it babbles (``frames`` frames of the first ID, zero data,
as fast as the bus takes them) or replays the captured frames.
"""

from __future__ import annotations

import contextlib
from collections import deque

import can

from dcmg.runtime.bus_open import open_all
from dcmg.runtime.fault_injection import Injection
from dcmg.runtime.supervision import InjectionDone
from dcmg.runtime.tick_counter import TickReader


class TickWatch(can.Listener):
    """The plant's tick; counts each node's status frames; keeps the recent frames replays
    will need."""

    def __init__(
        self, counter: TickReader, injections: tuple[Injection, ...], status_ids: dict[int, int]
    ) -> None:
        self.counter = counter
        self.status_ids = status_ids
        """Frame id → node id of the nodes' status frames."""
        self.statuses: dict[int, int] = dict.fromkeys(status_ids.values(), 0)
        self.kept: dict[int, deque] = {}
        for inj in injections:
            if inj.kind == "replay":
                for i in inj.ids:
                    self.kept[i] = deque(maxlen=max(inj.frames, len(self.kept.get(i, ()))))

    @property
    def tick(self) -> int:
        """The tick the plant has sent last (-1 before its first)."""
        return self.counter.tick

    def frame_ids(self) -> list[int]:
        """The frames the watch reads: the status frames and those replays keep."""
        return sorted({*self.status_ids, *self.kept})

    def on_message_received(self, msg: can.Message) -> None:
        arb = msg.arbitration_id
        if arb in self.status_ids:
            self.statuses[self.status_ids[arb]] += 1
        kept = self.kept.get(arb)
        if kept is not None:
            kept.append(msg)

    def captured(self, ids: tuple[int, ...]) -> list[can.Message]:
        frames = [m for i in ids for m in list(self.kept.get(i, ()))]
        return sorted(frames, key=lambda m: m.timestamp)


class Injector:
    """Sends a plan's injections at their ticks from its own bus clients."""

    def __init__(self, plan, watch: TickWatch) -> None:
        self.plan, self.watch = plan, watch
        self.pending = sorted(plan.faults.injections, key=lambda i: i.tick)
        self.buses: dict[bool, can.BusABC] = {}
        self.done: list[InjectionDone] = []

    def __enter__(self) -> Injector:
        if self.pending:
            setup = self.plan.buses
            hil = setup.hil_channel or setup.can_channel
            hil_bus, can_bus = open_all(setup.open, (hil, setup.can_channel))
            self.buses = {True: hil_bus, False: can_bus}
        return self

    def __exit__(self, *exc) -> None:
        for bus in {id(b): b for b in self.buses.values()}.values():
            with contextlib.suppress(Exception):
                bus.shutdown()

    def due(self, tick: int, log=None) -> None:
        while self.pending and self.pending[0].tick <= tick:
            inj = self.pending.pop(0)
            frames = self._frames(inj)
            bus = self.buses[inj.hil]
            many = getattr(bus, "send_many", None)
            if many is not None:
                many(frames)
            else:
                for f in frames:
                    bus.send(f)
            done = InjectionDone(inj.label, tick, len(frames))
            self.done.append(done)
            if log is not None:
                log.injections.append(done)

    def _frames(self, inj: Injection) -> list[can.Message]:
        if inj.kind == "replay":
            return [
                can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False)
                for m in self.watch.captured(inj.ids)[-inj.frames :]
            ]
        length = 8
        return [can.Message(arbitration_id=inj.ids[0], data=bytes(length), is_extended_id=False)] * inj.frames
