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
    """The node's time base. Lockstep time is the plant's tick count times the control
    period; real time is the wall clock, optionally slowed down."""

    def now(self) -> float:
        """Simulated seconds on a monotonic time base."""
        ...

    def follow_tick(self, tick: int, period_s: float) -> None:
        """The plant's tick number of the measurement being handled and the control period:
        a lockstep clock takes its time from them, a wall clock ignores them."""
        ...

    def wall_s(self, sim_s: float) -> float:
        """Wall-clock seconds in which ``sim_s`` simulated seconds pass (how long to wait)."""
        ...


class ParameterStore(Protocol):
    """Non-volatile storage of one blob (the gain set)."""

    def read(self) -> bytes | None: ...

    def write(self, data: bytes) -> None:
        """Replace the blob atomically: after a crash the old or the new blob is there."""
        ...

    def sibling(self, name: str) -> ParameterStore:
        """Another blob of the same medium, named ``name`` (the gain bank's other slot, its
        state, the security-access record)."""
        ...


class MonotonicClock:
    """Wall-clock time base for real-time nodes; ``scale`` simulated seconds per wall second
    (0.1 runs the node ten times slower than real time, with the plant)."""

    def __init__(self, scale: float = 1.0) -> None:
        self.scale = scale

    def now(self) -> float:
        return time.monotonic() * self.scale

    def follow_tick(self, tick: int, period_s: float) -> None:
        """Real time runs on the wall clock, whatever tick the plant is at."""

    def wall_s(self, sim_s: float) -> float:
        return sim_s / self.scale


class TickClock:
    """Lockstep time: the plant's tick number times the control period (the gain file's),
    deterministic and independent of the wall clock; 0 before the first measurement."""

    def __init__(self) -> None:
        self.tick = 0
        self.period_s = 0.0

    def now(self) -> float:
        return self.tick * self.period_s

    def follow_tick(self, tick: int, period_s: float) -> None:
        self.tick, self.period_s = tick, period_s

    def wall_s(self, sim_s: float) -> float:
        """Lockstep is paced by the plant, not by this clock: no conversion."""
        return sim_s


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

    def sibling(self, name: str) -> FileParameterStore:
        """``<path>.<name>``, beside this file."""
        return FileParameterStore(f"{self.path}.{name}")


class MemoryParameterStore:
    def __init__(self, data: bytes | None = None) -> None:
        self.data = data
        self.siblings: dict[str, MemoryParameterStore] = {}

    def sibling(self, name: str) -> MemoryParameterStore:
        """The same named sibling every time (a restart with this store finds it again)."""
        return self.siblings.setdefault(name, MemoryParameterStore())

    def read(self) -> bytes | None:
        return self.data

    def write(self, data: bytes) -> None:
        self.data = bytes(data)
