"""A tester that drives nodes by message and signal names over a python-can bus."""

from __future__ import annotations

import can

from dcmg.contract.wire import Frame, Wire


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
