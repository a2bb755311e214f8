"""Test helpers: a tester that drives nodes by message and signal names over a python-can
bus, and :func:`wait_for`, which waits on a condition instead of sleeping."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

import can

from dcmg.contract.bus import record_of
from dcmg.contract.wire import Frame, Wire

T = TypeVar("T")

#: How long :func:`wait_for` waits by default [s]. Generous on purpose: it bounds a hang on a
#: loaded machine; a healthy run meets the condition far sooner and never waits this long.
WAIT_S = 60.0


def wait_for(condition: Callable[[], T], what: str, timeout_s: float = WAIT_S, poll_s: float = 0.01) -> T:
    """Return ``condition()``'s first truthy value, polled every ``poll_s`` [s].

    The outcome depends only on the condition, never on how long it took: the deadline
    ``timeout_s`` [s] only turns a hang into a failure that says ``what`` was awaited.
    """
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)
    return value


class Tester:
    """send("DG1_Measurement", {...}); expect("DG1_Command") → signals."""

    def __init__(self, wire: Wire, bus: can.BusABC) -> None:
        self.wire = wire
        self.bus = bus
        self.seen: list[Frame] = []

    def send(self, name: str, signals: dict) -> None:
        self.bus.send(self.wire.encode(name, signals))

    def send_raw(self, frame_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def collect(self) -> list[Frame]:
        """Every frame received since the last call, in bus order."""
        got = []
        while (raw := self.bus.recv(0.0)) is not None:
            frame = self.wire.decode(raw)
            if frame is not None:
                got.append(frame)
        self.seen += got
        return got

    def expect(self, name: str) -> dict[str, float]:
        """Signals of the first new frame called ``name`` (fails if there is none)."""
        for frame in self.collect() or self.seen:
            if frame.name == name:
                return frame.signals
        raise AssertionError(f"no {name} frame received; got {[f.name for f in self.seen]}")


class Sink:
    """A bus that keeps what is sent, as records, and receives nothing."""

    def __init__(self) -> None:
        self.sent: list = []

    def send(self, msg, timeout=None) -> None:  # noqa: ARG002 - BusPort.send
        self.sent.append(record_of(msg))

    def recv(self, timeout=None) -> None:  # noqa: ARG002 - BusPort.recv
        return None


def frame_cases(kinds: tuple[str, ...]):
    """Hypothesis strategy of 1–40 (kind, tick, payload, flags) cases for the fast-path tests
    that feed a receiver genuine, replayed and damaged frames (kind from ``kinds``)."""
    from hypothesis import strategies as st

    case = st.tuples(
        st.sampled_from(kinds), st.integers(0, 2**16), st.binary(max_size=9), st.integers(0, 255)
    )
    return st.lists(case, min_size=1, max_size=40)
