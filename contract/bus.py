"""The bus seam every process uses: a python-can bus as a port, acceptance filters, and a
receive that waits on several buses at once.

A receiver may take frames as python-can messages or as *records*: (arbitration id, flags,
DLC, data), the loopback transport's own form, which that transport hands over without
building a ``can.Message`` per frame (:meth:`Receiver.records`). Any other bus's messages
become the same records (:func:`record_of`), so a node has one receive path for all buses.
"""

from __future__ import annotations

import select
from typing import Protocol

import can

Record = tuple[int, int, int, bytes]
"""A received frame: (arbitration id, flags (``FLAG_*``), DLC, data). The data are the frame's
own bytes as a ``can.Message`` would hold them: a frame whose length differs from its DLC is
malformed, and a receiver checks both."""
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR = 1, 2, 4
"""A record's flag bits: extended id, remote frame, error frame (the loopback transport's)."""


class BusPort(Protocol):
    """What a node needs from a CAN bus (python-can's ``BusABC`` satisfies it)."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


class BatchPort(Protocol):
    """A bus that hands over every frame it holds in one call (the loopback transport)."""

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        """Every frame available, waiting up to ``timeout`` [s] for the first."""
        ...


def record_of(msg: can.Message) -> Record:
    """The record of a python-can message (its data as bytes)."""
    flags = (FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
    return (msg.arbitration_id, flags | (FLAG_ERROR if msg.is_error_frame else 0), msg.dlc, bytes(msg.data))


def message_of(
    record: Record, timestamp: float = 0.0, channel: str | None = None, is_rx: bool = True
) -> can.Message:
    """The python-can message of a record (for code that takes messages, e.g. ISO-TP),
    received on ``channel`` at ``timestamp`` [s] (``is_rx`` False: an echo of one's own)."""
    fid, flags, dlc, data = record
    return can.Message(
        arbitration_id=fid,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=bool(flags & FLAG_REMOTE),
        is_error_frame=bool(flags & FLAG_ERROR),
        dlc=dlc,
        data=data,
        timestamp=timestamp,
        channel=channel,
        is_rx=is_rx,
        check=False,
    )


def accept_only(bus: BusPort, frame_ids: list[int]) -> None:
    """Program ``bus``'s acceptance filters to exactly these standard frame IDs, where the
    bus has filters (python-can: SocketCAN kernel filters, the loopback hub's, an adapter's)."""
    set_filters = getattr(bus, "set_filters", None)
    if set_filters is not None:
        set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in frame_ids])


class Receiver:
    """:func:`recv_any` for a fixed set of buses, with what each call would look up found
    once: the file descriptors to wait on, and each bus's way to read what a ``select``
    found ready (``read_ready``: one non-blocking read, no second wait; the loopback
    transport has it) or to drain it. A node and the plant receive this way every tick."""

    def __init__(self, buses: list[BusPort]) -> None:
        self.buses = list(buses)
        fds = [_fileno(bus) for bus in self.buses]
        self._select = len(self.buses) > 1 and all(fd >= 0 for fd in fds)
        self._readers = [
            (fd, getattr(bus, "read_ready", None) or (lambda bus=bus: _drained(bus)))
            for bus, fd in zip(self.buses, fds, strict=True)
        ]
        self._record_readers = [
            (fd, getattr(bus, "read_ready_records", None) or (lambda read=read: _records(read())))
            for bus, (fd, read) in zip(self.buses, self._readers, strict=True)
        ]
        self._fds = fds
        self._held = [getattr(bus, "holds_frames", _never) for bus in self.buses]
        """Per bus: whether it already holds frames read from its socket (a select would not
        see them: the loopback bus reads ahead while it waits for a filter acknowledgement)."""

    def __call__(self, timeout: float) -> list[can.Message]:
        """Frames waiting on any of the buses: waits up to ``timeout`` [s] for the first."""
        if not self._select:
            return recv_any(self.buses, timeout)
        return self._read(self._readers, timeout)

    def records(self, timeout: float, wake_on_first: bool = False) -> list[Record]:
        """The same frames as records (:data:`Record`), each bus's in its order: a bus that
        hands over records (``read_ready_records``, ``recv_batch_records``: the loopback
        transport) builds no ``can.Message``; any other's messages are converted.
        ``wake_on_first``: wait for the first bus only; what the others hold by then is
        read too, without a wait (a real-time node between its measurements: the microgrid
        bus's frames wait for the next one instead of waking it)."""
        if self._select:
            return self._read(self._record_readers, timeout, wake_on_first)
        batch = getattr(self.buses[0], "recv_batch_records", None)
        if len(self.buses) == 1 and batch is not None:
            return batch(timeout)
        return _records(recv_any(self.buses, timeout))

    def _read(self, readers: list, timeout: float, wake_on_first: bool = False) -> list:
        held = [h() for h in self._held]
        wait = 0.0 if any(held) else timeout
        if wake_on_first and wait > 0.0:
            select.select(self._fds[:1], [], [], wait)
            wait = 0.0
        ready = select.select(self._fds, [], [], wait)[0]
        out: list = []
        for (fd, read), holds in zip(readers, held, strict=True):
            if holds or fd in ready:
                out += read()
        return out


def _records(msgs: list[can.Message]) -> list[Record]:
    return [record_of(m) for m in msgs]


def _never() -> bool:
    return False


def _drained(bus: BusPort) -> list[can.Message]:
    out: list[can.Message] = []
    _drain_into(bus, out)
    return out


def recv_any(buses: list[BusPort], timeout: float) -> list[can.Message]:
    """Frames waiting on any of ``buses``: waits up to ``timeout`` for the first one, then
    drains without waiting. Uses ``select`` on the buses' file descriptors when they have
    them (SocketCAN, the loopback transport), otherwise polls."""
    out: list[can.Message] = []
    fds = [_fileno(bus) for bus in buses]
    if len(buses) > 1 and all(fd >= 0 for fd in fds):
        ready, _, _ = select.select(fds, [], [], timeout)
        for bus, fd in zip(buses, fds, strict=True):
            if fd in ready:
                _drain_into(bus, out)
        return out
    if len(buses) == 1 and hasattr(buses[0], "recv_batch"):
        return buses[0].recv_batch(timeout)  # type: ignore[attr-defined]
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


def _fileno(bus: BusPort) -> int:
    """The bus's file descriptor to wait on, or -1 if it has none."""
    try:
        return bus.fileno()  # type: ignore[attr-defined]
    except (AttributeError, NotImplementedError):
        return -1


def _drain_into(bus: BusPort, out: list[can.Message]) -> None:
    batch = getattr(bus, "recv_batch", None)
    if batch is not None:
        out += batch(0.0)
        return
    while True:
        msg = bus.recv(0.0)
        if msg is None:
            return
        out.append(msg)
