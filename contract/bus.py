"""The bus seam every process uses: a python-can bus as a port, acceptance filters, and a
receive that waits on several buses at once."""

from __future__ import annotations

import select
from typing import Protocol

import can


class BusPort(Protocol):
    """What a node needs from a CAN bus (python-can's ``BusABC`` satisfies it)."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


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
