"""The node's hardware abstraction: bus, clock and parameter store ("flash").

The control law imports none of this. A node gets its ports injected, so the same node
runs in a deterministic lockstep test (in-process bus, tick clock, memory store) and in
real time (python-can bus, monotonic clock, gain file).
"""

from __future__ import annotations

import select
import time
from pathlib import Path
from typing import Protocol

import can

from dcmg.atomic import write_atomic


class BusPort(Protocol):
    """What a node needs from a CAN bus (python-can's ``BusABC`` satisfies it)."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


class Clock(Protocol):
    def now(self) -> float:
        """Seconds on a monotonic time base."""
        ...


class ParameterStore(Protocol):
    """Non-volatile storage of one blob (the gain set)."""

    def read(self) -> bytes | None: ...

    def write(self, data: bytes) -> None:
        """Replace the blob atomically: after a crash the old or the new blob is there."""
        ...


class MonotonicClock:
    """Wall-clock time base for real-time nodes; ``scale`` simulated seconds per wall second
    (0.1 runs the node ten times slower than real time, with the plant)."""

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale

    def now(self) -> float:
        return time.monotonic() * self.scale


class TickClock:
    """Time derived from the control tick: deterministic, advanced by the node in lockstep."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.tick = 0

    def now(self) -> float:
        return self.tick * self.period_s


class FileParameterStore:
    """A file as the parameter store; writes go through :func:`dcmg.atomic.write_atomic`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def read(self) -> bytes | None:
        try:
            return self.path.read_bytes()
        except FileNotFoundError:
            return None

    def write(self, data: bytes) -> None:
        write_atomic(self.path, data)


class MemoryParameterStore:
    def __init__(self, data: bytes | None = None) -> None:
        self.data = data

    def read(self) -> bytes | None:
        return self.data

    def write(self, data: bytes) -> None:
        self.data = bytes(data)


def accept_only(bus: BusPort, frame_ids: list[int]) -> None:
    """Program ``bus``'s acceptance filters to exactly these standard frame IDs, where the
    bus has filters (python-can: SocketCAN kernel filters, the loopback hub's, an adapter's)."""
    set_filters = getattr(bus, "set_filters", None)
    if set_filters is not None:
        set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in frame_ids])


def recv_any(buses: list[BusPort], timeout: float) -> list[can.Message]:
    """Frames waiting on any of ``buses``: waits up to ``timeout`` for the first one, then
    drains without waiting. Uses ``select`` on the buses' file descriptors when they have
    them (SocketCAN, the loopback transport), otherwise polls."""
    out: list[can.Message] = []
    fds = []
    for bus in buses:
        try:
            fd = bus.fileno()  # type: ignore[attr-defined]
        except (AttributeError, NotImplementedError):
            fd = -1
        fds.append(fd)
    if len(buses) > 1 and all(fd >= 0 for fd in fds):
        ready, _, _ = select.select(fds, [], [], timeout)
        for bus, fd in zip(buses, fds, strict=True):
            if fd in ready:
                _drain_into(bus, out)
        return out
    first = buses[0].recv(timeout if len(buses) == 1 else 0.0)
    if first is not None:
        out.append(first)
    for bus in buses:
        _drain_into(bus, out)
    if not out and len(buses) > 1:
        msg = buses[1].recv(timeout)
        if msg is not None:
            out.append(msg)
            _drain_into(buses[1], out)
    return out


def _drain_into(bus: BusPort, out: list[can.Message]) -> None:
    while True:
        msg = bus.recv(0.0)
        if msg is None:
            return
        out.append(msg)
