"""The node's hardware abstraction: clock and parameter store ("flash"); the bus seam is
:mod:`dcmg.contract.bus`.

The control law imports none of this. A node gets its ports injected, so the same node
runs in a deterministic lockstep test (in-process bus, tick clock, memory store) and in
real time (python-can bus, monotonic clock, gain file).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Protocol

from dcmg.atomic import write_atomic
from dcmg.contract.bus import BusPort

__all__ = [
    "BusPort",
    "Clock",
    "FileParameterStore",
    "MemoryParameterStore",
    "MonotonicClock",
    "ParameterStore",
    "TickClock",
]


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
