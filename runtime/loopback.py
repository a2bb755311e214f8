"""A multi-process CAN bus for hosts without SocketCAN: a hub and a python-can interface.

The hub listens on a unix socket (or 127.0.0.1:PORT) and forwards every frame it receives
to every other client in the order it received them: one total order for all receivers,
as on a real bus. Each client has a bounded queue in the hub; when a slow client's queue
is full, frames for it are dropped and counted (SocketCAN drops on a full receive queue
the same way). The client side is a python-can ``BusABC`` registered as the interface
``dcmg-loopback`` (entry point ``can.interface``), so every python-can tool works on it:

    python -m dcmg.runtime.loopback /tmp/dcmg/can.sock          # the hub
    python -m can.logger -i dcmg-loopback -c /tmp/dcmg/can.sock  # any client

Timestamps are taken by the receiving client (like SocketCAN's receive timestamps); own
frames are echoed only with ``receive_own_messages=True``, with ``is_rx`` False. A lost
hub raises ``can.CanOperationError``. Acceptance filters (``can_filters`` /
``set_filters``) are applied in the hub, as SocketCAN applies them in the kernel: a client
is not woken for frames it does not accept. This is a development stand-in: real
deployments use SocketCAN or a real adapter.

A client opens with one hello byte: ``N`` plain, ``E`` echo own frames, ``L`` lossless
(a capture tap such as the run's logger: its queue in the hub is :data:`LOSSLESS_QUEUE`
frames, so a flood delays what it receives instead of dropping it), ``M`` lossless with echo.

Transport record (not a CAN layout): u32 arbitration id | u8 flags | u8 dlc | 8 data bytes.
A record with the control flag set is addressed to the hub, not forwarded: "filters
follow" (dlc = their count), one filter (id, u32 mask in data[0:4], data[4] = 0 any /
1 standard only / 2 extended only), or "sync" (:meth:`LoopbackBus.sync`). The hub answers
each with an acknowledgement record (control flag, dlc = the kind acknowledged).
"""

from __future__ import annotations

import contextlib
import os
import select
import selectors
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import can

from dcmg.contract.bus import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, Record, message_of
from dcmg.runtime.priority import realtime_priority

RECORD = struct.Struct("<IBB8s")
FLAG_CONTROL, FLAG_ECHO = 0x40, 0x80
CTRL_FILTERS, CTRL_FILTER, CTRL_SYNC = 1, 2, 3
ID = struct.Struct("<I")
DEFAULT_QUEUE = 20_000
#: A lossless client's queue in the hub [frames] (≈ 28 MB): a capture tap falls behind
#: during a flood and catches up; only beyond this are its frames dropped (and counted).
LOSSLESS_QUEUE = 2_000_000
ACK = RECORD.pack(0, FLAG_CONTROL, 0, bytes(8))
SYNC_ACK = RECORD.pack(0, FLAG_CONTROL, CTRL_SYNC, bytes(8))
#: Reads of each other client a sync may make (64 KiB each) before it is acknowledged.
SYNC_READS = 256
HELLO = {b"N": (False, False), b"E": (True, False), b"L": (False, True), b"M": (True, True)}
STAMP = struct.Struct("<d")
CAPTURE_RECORD_SIZE = STAMP.size + RECORD.size
"""A capture file's record: the hub's receive time [s, Unix time], then the transport record."""
CAPTURE_FLUSH_BYTES = 1 << 16
"""The hub writes its capture when this much is buffered (and when it stops)."""


_DONTWAIT = getattr(socket, "MSG_DONTWAIT", None)
_NOT_CONTROL = bytes(b for b in range(256) if not b & FLAG_CONTROL)
"""Every flags byte without the control bit: what ``bytes.translate`` deletes to find one."""


def _address(channel: str):
    if channel.startswith("tcp:"):
        host, port = channel[4:].rsplit(":", 1)
        if host not in ("127.0.0.1", "localhost"):
            raise can.CanInitializationError(f"loopback hub: only 127.0.0.1 is allowed, found {host!r}")
        return socket.AF_INET, ("127.0.0.1", int(port))
    return socket.AF_UNIX, channel


def channel_label(channel: str) -> str:
    """The name frames of ``channel`` carry, like an interface name: the socket's stem
    ("can", "hil") or "tcp127.0.0.1PORT"."""
    return Path(channel).stem if not channel.startswith("tcp:") else channel.replace(":", "")


def encode_record(msg: can.Message) -> bytes:
    flags = (FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
    flags |= FLAG_ERROR if msg.is_error_frame else 0
    data = bytes(msg.data)
    if len(data) > 8:
        raise can.CanOperationError(f"loopback bus: classic CAN carries ≤ 8 data bytes, found {len(data)}")
    return RECORD.pack(msg.arbitration_id, flags, len(data), data.ljust(8, b"\0"))


def encode_filters(filters) -> bytes:
    """Control records that replace a client's acceptance filters (none: accept all)."""
    filters = list(filters or [])
    out = [
        RECORD.pack(
            0, FLAG_CONTROL, CTRL_FILTERS, bytes([len(filters) & 0xFF, len(filters) >> 8]).ljust(8, b"\0")
        )
    ]
    for f in filters:
        ext = f.get("extended")
        mode = 0 if ext is None else (2 if ext else 1)
        data = ID.pack(int(f["can_mask"]) & 0x1FFFFFFF) + bytes([mode])
        out.append(
            RECORD.pack(int(f["can_id"]) & 0x1FFFFFFF, FLAG_CONTROL, CTRL_FILTER, data.ljust(8, b"\0"))
        )
    return b"".join(out)


class _Acceptance:
    """One client's acceptance filters, as python-can defines them. Filters on exact
    standard IDs (mask 0x7FF, extended False: what a node sets) become one set lookup."""

    def __init__(self, filters: list[tuple[int, int, int]]) -> None:
        self.filters = filters
        exact = all(mask == 0x7FF and mode == 1 for _, mask, mode in filters)
        self.standard_ids = frozenset(i & 0x7FF for i, _, _ in filters) if exact else None

    def keep(self, heads: list[tuple[int, int]]) -> list[int]:
        """Indices of the records (id, flags) this client accepts."""
        ids = self.standard_ids
        if ids is not None:
            return [i for i, (arb, flags) in enumerate(heads) if arb in ids and not flags & FLAG_EXTENDED]
        return [i for i, (arb, flags) in enumerate(heads) if self.accepts(arb, flags)]

    def accepts(self, arb: int, flags: int) -> bool:
        ext = bool(flags & FLAG_EXTENDED)
        if self.standard_ids is not None:
            return not ext and arb in self.standard_ids
        return any(
            arb & mask == can_id & mask and (mode == 0 or (mode == 2) == ext)
            for can_id, mask, mode in self.filters
        )


class Hub:
    """The bus itself: forwards frames from each client to all the others, in order."""

    def __init__(
        self, channel: str, queue_frames: int = DEFAULT_QUEUE, faults=None, capture: str | Path | None = None
    ) -> None:
        """``queue_frames``: each ordinary client's queue in the hub [frames]; ``faults``: the
        :class:`dcmg.runtime.fault_injection.HubFaults` this hub applies to frames in flight;
        ``capture``: a file the hub writes every frame it forwards to, with its receive time,
        in bus order (the run's CAN log, taken where no client can fall behind:
        :func:`read_capture`)."""
        self.channel = channel
        self._capture = None if capture is None else open(capture, "wb")  # noqa: SIM115 - closed in close()
        self._capture_buf = bytearray()
        self.faults = faults
        self.queue_bytes = queue_frames * RECORD.size
        family, address = _address(channel)
        if family == socket.AF_UNIX:
            Path(address).parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(address)
        self.server = socket.socket(family, socket.SOCK_STREAM)
        if family == socket.AF_INET:
            self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(address)
        self.server.listen(64)
        self.server.setblocking(False)
        self.selector = selectors.DefaultSelector()
        self.selector.register(self.server, selectors.EVENT_READ)
        self.clients: dict[socket.socket, dict] = {}
        self._routes: dict[tuple[int, int], tuple[tuple[socket.socket, dict], ...]] = {}
        """(id, extended flag) → the clients whose filters accept it, with their state;
        built on first use, forgotten whenever a client comes, goes or changes its filters."""
        self._dirty: set[socket.socket] = set()
        """Clients with output queued: the only ones a flush visits."""
        self.frames = 0
        self.dropped = 0
        self.lossless_queue_bytes = LOSSLESS_QUEUE * RECORD.size
        self._stop = threading.Event()
        self.cpu_s = 0.0
        """CPU time of the thread that served this hub [s] (``time.thread_time``), at its end."""

    def stop(self) -> None:
        self._stop.set()

    def serve(self, duration_s: float | None = None) -> None:
        end = None if duration_s is None else time.monotonic() + duration_s
        cpu0 = time.thread_time()
        try:
            while not self._stop.is_set() and (end is None or time.monotonic() < end):
                for key, events in self.selector.select(timeout=0.05):
                    sock = key.fileobj
                    if sock is self.server:
                        self._accept()
                    elif events & selectors.EVENT_READ:
                        self._read(sock)
                self._flush()
        finally:  # a failure (a full disk under the capture) still writes what was captured
            self.cpu_s = time.thread_time() - cpu0
            self.close()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
            except BlockingIOError:
                return
            conn.setblocking(False)
            if conn.family == socket.AF_INET:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients[conn] = {
                "inbuf": b"",
                "out": bytearray(),
                "echo": False,
                "lossless": False,
                "hello": False,
                "accept": None,
                "pending_filters": None,
            }
            self._routes.clear()
            self.selector.register(conn, selectors.EVENT_READ)

    def _read(self, sock: socket.socket) -> None:
        state = self.clients.get(sock)
        if state is None:
            return
        try:
            chunk = sock.recv(1 << 16)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop_client(sock)
            return
        buf = state["inbuf"] + chunk
        if not state["hello"]:
            state["echo"], state["lossless"] = HELLO.get(bytes(buf[:1]), (False, False))
            state["hello"] = True
            buf = buf[1:]
        n = len(buf) // RECORD.size * RECORD.size
        records, state["inbuf"] = buf[:n], buf[n:]
        if records and records[4 :: RECORD.size].translate(None, _NOT_CONTROL):  # a control record
            records, syncs = self._take_control(state, records)
            if syncs:
                self._forward(sock, records)
                records = b""
                self._read_others(sock)
                state["out"] += SYNC_ACK * syncs
        if records:
            self._forward(sock, records)
        if state["out"]:  # acknowledgements of its control records
            self._dirty.add(sock)

    def _read_others(self, sock: socket.socket) -> None:
        """Take in everything the other clients have sent so far (a sync's promise: what was
        on the bus before it is queued for the syncing client before its acknowledgement)."""
        for other in list(self.clients):
            for _ in range(SYNC_READS):  # bounded: a client still flooding cannot hold the hub
                if other is sock or other not in self.clients or not select.select([other], [], [], 0)[0]:
                    break
                self._read(other)

    def _forward(self, sock: socket.socket, records: bytes) -> None:
        """Queue a client's frames for every client that accepts them (itself if it echoes)."""
        if self.faults is not None:
            records = self.faults.apply(records, RECORD.size, _record_id)
        n, rec = len(records), RECORD.size
        self.frames += n // rec
        if self._capture is not None and n:
            self._capture_frames(records)
        if n == rec:
            self._forward_one(sock, records)
        else:
            self._forward_many(sock, records)

    def _route(self, arb: int, flags: int) -> tuple[tuple[socket.socket, dict], ...]:
        """The clients (with their state) whose filters accept frame ``arb`` (its flags)."""
        key = (arb, flags & FLAG_EXTENDED)
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = tuple(
                (other, ostate)
                for other, ostate in self.clients.items()
                if ostate["accept"] is None or ostate["accept"].accepts(arb, flags)
            )
        return route

    def _forward_one(self, sock: socket.socket, record: bytes) -> None:
        """One frame (a node's command, a consensus frame) to the clients that accept it."""
        for other, ostate in self._route(ID.unpack_from(record)[0], record[4]):
            if other is not sock:
                self._queue(other, ostate, record)
            elif ostate["echo"]:
                self._queue(other, ostate, _mark_echo(record))

    def _forward_many(self, sock: socket.socket, records: bytes) -> None:
        """Several frames of one write: each client gets those it accepts, in order."""
        rec = RECORD.size
        parts: dict[socket.socket, tuple[dict, list[bytes]]] = {}
        for k in range(0, len(records), rec):
            record = records[k : k + rec]
            for other, ostate in self._route(ID.unpack_from(record)[0], record[4]):
                if other is not sock or ostate["echo"]:
                    parts.setdefault(other, (ostate, []))[1].append(record)
        for other, (ostate, kept) in parts.items():
            payload = b"".join(kept)
            self._queue(other, ostate, payload if other is not sock else _mark_echo(payload))

    def _queue(self, other: socket.socket, ostate: dict, payload: bytes) -> None:
        """Queue ``payload`` for one client, within its queue's room (the rest is dropped
        and counted)."""
        out = ostate["out"]
        size = len(payload)
        limit = self.lossless_queue_bytes if ostate["lossless"] else self.queue_bytes
        if len(out) + size > limit:
            room = max(0, (limit - len(out)) // RECORD.size * RECORD.size)
            self.dropped += (size - room) // RECORD.size
            payload = payload[:room]
        out += payload
        self._dirty.add(other)

    def _capture_frames(self, records: bytes) -> None:
        """Each frame of one write into the capture, stamped with one receive time."""
        stamp, buf, rec = STAMP.pack(time.time()), self._capture_buf, RECORD.size
        if len(records) == rec:  # a node's command, a consensus frame: the common case
            buf += stamp
            buf += records
        else:
            for k in range(0, len(records), rec):
                buf += stamp
                buf += records[k : k + rec]
        if len(buf) >= CAPTURE_FLUSH_BYTES:
            self._write_capture()

    def _write_capture(self) -> None:
        if self._capture is not None and self._capture_buf:
            self._capture.write(self._capture_buf)
            self._capture_buf.clear()

    def _take_control(self, state: dict, records: bytes) -> tuple[bytes, int]:
        """Apply the client's control records (its acceptance filters); return the frames
        and how many syncs it asked for."""
        frames = []
        syncs = 0
        for k in range(0, len(records), RECORD.size):
            arb, flags, kind, data = RECORD.unpack_from(records, k)
            if not flags & FLAG_CONTROL:
                frames.append(records[k : k + RECORD.size])
            elif kind == CTRL_SYNC:
                syncs += 1
            elif kind == CTRL_FILTERS:
                count = data[0] | data[1] << 8
                state["pending_filters"] = ([], count)
                if count == 0:
                    self._routes.clear()
                    state["accept"], state["pending_filters"] = None, None
                    state["out"] += ACK
            elif kind == CTRL_FILTER and state["pending_filters"] is not None:
                got, count = state["pending_filters"]
                got.append((arb, ID.unpack_from(data)[0], data[4]))
                if len(got) == count:
                    self._routes.clear()
                    state["accept"], state["pending_filters"] = _Acceptance(got), None
                    state["out"] += ACK
        return b"".join(frames), syncs

    def _flush(self) -> None:
        for sock in list(self._dirty):
            state = self.clients.get(sock)
            out = state["out"] if state is not None else b""
            if not out:
                self._dirty.discard(sock)
                continue
            try:
                sent = sock.send(out)
                del out[:sent]
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                self._drop_client(sock)
                continue
            if not out:
                self._dirty.discard(sock)

    def _drop_client(self, sock: socket.socket) -> None:
        self._dirty.discard(sock)
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(sock)
        self.clients.pop(sock, None)
        self._routes.clear()
        sock.close()

    def close(self) -> None:
        if self._capture is not None:
            self._write_capture()
            self._capture.close()
        for sock in list(self.clients):
            self._drop_client(sock)
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(self.server)
        self.server.close()
        family, address = _address(self.channel)
        if family == socket.AF_UNIX:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(address)


def _record_id(record: bytes) -> int:
    return ID.unpack_from(record)[0]


def _mark_echo(records: bytes) -> bytes:
    """Mark echoed own frames (bit 7 of the flags byte) so the client sets is_rx False."""
    out = bytearray(records)
    for k in range(0, len(out), RECORD.size):
        out[k + 4] |= FLAG_ECHO
    return bytes(out)


class LoopbackBus(can.BusABC):
    """python-can interface ``dcmg-loopback``: ``can.Bus(interface="dcmg-loopback", channel=PATH)``."""

    def __init__(
        self,
        channel: str,
        receive_own_messages: bool = False,
        connect_timeout: float = 5.0,
        lossless: bool = False,
        **kwargs,
    ) -> None:
        self.channel_info = f"dcmg-loopback hub at {channel}"
        self._channel = str(channel)
        self._label = channel_label(self._channel)
        family, address = _address(self._channel)
        deadline = time.monotonic() + connect_timeout
        while True:
            sock = socket.socket(family, socket.SOCK_STREAM)
            try:
                sock.connect(address)
                break
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                sock.close()
                if time.monotonic() > deadline:
                    raise can.CanInitializationError(f"no loopback hub at {channel}: {exc}") from exc
                time.sleep(0.02)
        if family == socket.AF_INET:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.sendall(next(k for k, v in HELLO.items() if v == (bool(receive_own_messages), bool(lossless))))
        self._sock = sock
        self._buf = b""
        self._pending: deque[tuple[Record | None, float, bool]] = deque()
        """What was read and not yet handed over, in order: (record, receive time [s, Unix
        time], whether the hub had this client's filters), or (None, …) for a sync mark."""
        self._filters_sent = self._filters_acked = 0
        self._syncs_sent = self._syncs_acked = 0
        self._closed = False
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self._sock.fileno()

    def _apply_filters(self, filters) -> None:
        """Acceptance filters run in the hub (frames that do not pass never reach this
        client); returns once the hub has taken them, as a kernel filter is set synchronously."""
        try:
            self._sock.sendall(encode_filters(filters))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc
        self._filters_sent += 1
        deadline = time.monotonic() + 5.0
        while self._filters_acked < self._filters_sent:
            if time.monotonic() > deadline:
                raise can.CanOperationError(f"loopback hub at {self._channel} did not take the filters")
            self._fill(0.1)

    def sync(self) -> None:
        """Ask the hub for a sync mark: once :attr:`synced`, every frame other clients had
        sent before the request has been received by this client (read by whoever reads it,
        e.g. a :class:`can.Notifier`). A capture uses it to know it holds the whole run."""
        self._syncs_sent += 1
        try:
            self._sock.sendall(RECORD.pack(0, FLAG_CONTROL, CTRL_SYNC, bytes(8)))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc

    @property
    def synced(self) -> bool:
        """Every sync asked for has been answered and read."""
        return self._syncs_acked >= self._syncs_sent

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002 - BusABC.send
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        try:
            self._sock.sendall(encode_record(msg))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc

    def send_record(self, frame_id: int, data: bytes) -> None:
        """Send a standard data frame given by its id and payload (≤ 8 bytes), as :meth:`send`
        sends ``can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)``,
        without building the message."""
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        if len(data) > 8:
            raise can.CanOperationError(
                f"loopback bus: classic CAN carries ≤ 8 data bytes, found {len(data)}"
            )
        try:
            self._sock.sendall(RECORD.pack(frame_id, 0, len(data), data))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc

    def send_records(self, frames: list[tuple[int, bytes]]) -> None:
        """Send standard data frames given as (id, payload ≤ 8 bytes) pairs in one write, in
        order: :meth:`send_many` of the messages :meth:`send_record` describes, without
        building them (the plant's frames of a tick)."""
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        if any(len(data) > 8 for _, data in frames):
            longest = max(len(data) for _, data in frames)
            raise can.CanOperationError(f"loopback bus: classic CAN carries ≤ 8 data bytes, found {longest}")
        pack = RECORD.pack
        try:
            self._sock.sendall(b"".join([pack(fid, 0, len(data), data) for fid, data in frames]))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc

    def send_many(self, msgs: list[can.Message]) -> None:
        """Send several frames in one write (they keep their order on the bus)."""
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        try:
            self._sock.sendall(b"".join(encode_record(m) for m in msgs))
        except OSError as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc

    def _fill(self, timeout: float | None) -> None:
        """Read what the hub sent, waiting up to ``timeout`` [s] (None: until something comes).
        The wait is a ``select``: the socket stays blocking, so a send from another thread
        never meets EAGAIN while this one polls."""
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        try:
            if timeout is not None and not select.select([self._sock], [], [], max(0.0, timeout))[0]:
                return
            chunk = self._sock.recv(1 << 16)
        except InterruptedError:
            return
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc
        self._take(chunk)

    def _fill_now(self) -> None:
        """Read what the hub sent without waiting (one non-blocking ``recv``; a zero-timeout
        ``select`` first where the OS has no MSG_DONTWAIT)."""
        if _DONTWAIT is None:
            self._fill(0.0)
            return
        if self._closed:
            raise can.CanOperationError("loopback bus is shut down")
        try:
            chunk = self._sock.recv(1 << 16, _DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"loopback hub at {self._channel} is gone: {exc}") from exc
        self._take(chunk)

    def _take(self, chunk: bytes) -> None:
        """Queue the whole records of what was read (a record cut between reads waits), each
        with its data cut to its DLC as a ``can.Message`` holds it; the message is built only
        for a reader that asks for messages (:meth:`_message`)."""
        if not chunk:
            raise can.CanOperationError(f"loopback hub at {self._channel} closed the connection")
        buf = self._buf + chunk if self._buf else chunk
        n = len(buf) // RECORD.size * RECORD.size
        stamp = time.time()
        append = self._pending.append
        filtered = self._filters_acked == self._filters_sent
        for arb, flags, dlc, data in RECORD.iter_unpack(buf[:n] if n < len(buf) else buf):
            if flags & FLAG_CONTROL:
                if dlc == CTRL_SYNC:  # a mark in the queue: synced once the frames before it are read
                    append((None, stamp, False))
                else:
                    self._filters_acked += 1
                    filtered = self._filters_acked == self._filters_sent
                continue
            append(((arb, flags, dlc, data[:dlc]), stamp, filtered))
        self._buf = buf[n:]

    def _message(self, record: Record, stamp: float) -> can.Message:
        return message_of(record, stamp, self._label, is_rx=not record[1] & FLAG_ECHO)

    def _passes(self, record: Record, stamp: float, filtered: bool) -> bool:
        """Whether a frame is handed over: the hub filtered it, or (read before the hub took
        the filters) python-can's filters accept it."""
        return filtered or self._matches_filters(self._message(record, stamp))

    def _skip_stale(self) -> None:
        """Pass sync marks, and drop frames from before the hub took the filters that the
        filters refuse: a client that set its filters late must not read a backlog of
        refused frames one per call (python-can's ``recv(0)`` returns None on each)."""
        while self._pending:
            record, stamp, filtered = self._pending[0]
            if record is None:
                self._syncs_acked += 1
            elif self._passes(record, stamp, filtered):
                return
            self._pending.popleft()

    def _recv_internal(self, timeout: float | None):
        if not self._pending:
            self._fill(timeout)
            while not self._pending and self._buf:
                self._fill(timeout)
        self._skip_stale()
        if self._pending:
            # Frames that arrived after the hub took this client's filters were filtered
            # there (own echoes too, as SocketCAN does); older ones python-can filters.
            record, stamp, filtered = self._pending.popleft()
            return self._message(record, stamp), filtered
        return None, False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's ``recv``, with a short way for a frame the hub already filtered and
        that is waiting here (``BusABC.recv`` costs a loop, a filter check and a log call
        per frame; a capture tap reads every frame of the bus this way)."""
        pending = self._pending
        if pending:
            record, stamp, filtered = pending[0]
            if filtered and record is not None:
                pending.popleft()
                return self._message(record, stamp)
        return super().recv(timeout)

    def recv_batch(self, timeout: float | None) -> list[can.Message]:
        """Every frame received so far, waiting up to ``timeout`` [s] (None: forever) for the
        first: one ``select`` and one read for a whole batch, where ``recv`` makes a call per
        frame and one more to find the queue empty (:func:`dcmg.contract.bus.recv_any`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        self._fill_until_whole(timeout, deadline)
        return self._take_pending(as_messages=True)

    def recv_batch_records(self, timeout: float | None) -> list[Record]:
        """:meth:`recv_batch`'s frames as records (:data:`dcmg.contract.bus.Record`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        self._fill_until_whole(timeout, deadline)
        return self._take_pending(as_messages=False)

    def holds_frames(self) -> bool:
        """Frames (or sync marks) are already read from the socket and wait here."""
        return bool(self._pending)

    def read_ready(self) -> list[can.Message]:
        """Every frame received so far, after a ``select`` found the socket readable: one
        non-blocking read, no second ``select`` (:class:`dcmg.contract.bus.Receiver`)."""
        self._fill_now()
        return self._take_pending(as_messages=True)

    def read_ready_records(self) -> list[Record]:
        """:meth:`read_ready`'s frames as records, no ``can.Message`` built (a node's tick)."""
        self._fill_now()
        return self._take_pending(as_messages=False)

    def _take_pending(self, as_messages: bool) -> list:
        """The pending frames that pass the filters, in order, as messages or as records
        (sync marks passed)."""
        out: list = []
        pending = self._pending
        while pending:
            record, stamp, filtered = pending.popleft()
            if record is None:
                self._syncs_acked += 1
            elif filtered or self._matches_filters(self._message(record, stamp)):
                out.append(self._message(record, stamp) if as_messages else record)
        return out

    def _fill_until_whole(self, timeout: float | None, deadline: float | None) -> None:
        """Read until a whole frame is pending or the wait is over (a record split across
        two reads does not end a wait early)."""
        if self._pending:
            return
        self._fill(timeout)
        while not self._pending and self._buf:
            rest = None if deadline is None else deadline - time.monotonic()
            if rest is not None and rest <= 0:
                return
            self._fill(rest)

    def shutdown(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(OSError):
                self._sock.close()
        super().shutdown()


def capture_path(folder: str | Path, channel: str) -> Path:
    """Where the hub of ``channel`` writes its capture in ``folder``."""
    return Path(folder) / f"{channel_label(channel)}.cap"


def read_capture(path: str | Path, label: str) -> Iterator[can.Message]:
    """The frames of a hub's capture file in bus order, as received messages of channel
    ``label`` stamped with the hub's receive time. A record cut short at the end (a hub
    killed while writing) is left out."""
    for stamp, *record in _capture_records(path):
        yield message_of(tuple(record), stamp, label)


def _capture_records(path: str | Path) -> Iterator[tuple[float, int, int, int, bytes]]:
    """(receive time [s], id, flags, dlc, data) of each whole record of a capture file."""
    with Path(path).open("rb") as f:
        while chunk := f.read(CAPTURE_RECORD_SIZE * 4096):
            whole = len(chunk) // CAPTURE_RECORD_SIZE * CAPTURE_RECORD_SIZE
            for k in range(0, whole, CAPTURE_RECORD_SIZE):
                (stamp,) = STAMP.unpack_from(chunk, k)
                arb, flags, dlc, data = RECORD.unpack_from(chunk, k + STAMP.size)
                yield stamp, arb, flags, dlc, data[: min(dlc, 8)]
            if whole < len(chunk):
                return


CANDUMP_ERROR_ID = 0x20000080
"""The id candump -L writes for an error frame: CAN_ERR_FLAG | CAN_ERR_BUSERROR (python-can's)."""


def candump_lines(path: str | Path, label: str) -> Iterator[tuple[float, str]]:
    """The frames of a hub's capture as (receive time [s], ``candump -L`` line of channel
    ``label``), the lines python-can's ``CanutilsLogWriter`` writes for them (received frames:
    `` R``; tests/runtime/test_loopback.py keeps the two equal), formatted from the records
    without a ``can.Message`` each. A record cut short at the end is left out."""
    for stamp, arb, flags, _dlc, data in _capture_records(path):
        yield stamp, _candump_line(stamp, label, arb, flags, data)


def _candump_line(stamp: float, label: str, arb: int, flags: int, data: bytes) -> str:
    if flags & FLAG_ERROR:
        return f"({stamp:f}) {label} {CANDUMP_ERROR_ID:08X}#{data.hex().upper()}\n"
    ident = f"{arb:08X}" if flags & FLAG_EXTENDED else f"{arb:03X}"
    body = "R" if flags & FLAG_REMOTE else data.hex().upper()
    return f"({stamp:f}) {label} {ident}#{body} R\n"


def hub_stats(hubs: list[Hub]) -> dict:
    """What each hub forwarded and dropped, per channel (the run folder's ``hub.json``)."""
    return {
        "channels": [
            {
                "channel": h.channel,
                "label": channel_label(h.channel),
                "frames": h.frames,
                "dropped": h.dropped,
                "cpu_s": h.cpu_s,
                "faults": [] if h.faults is None else h.faults.stats(),
            }
            for h in hubs
        ]
    }


def _hub_faults(args) -> list:
    """One rule set per channel, sharing one simulated clock (none without ``--faults``)."""
    if not args.faults:
        return [None] * len(args.channels)
    from dcmg.runtime.fault_injection import HubFaults, SimClock

    clock = SimClock(args.sync_id)
    text = Path(args.faults).read_text(encoding="utf-8")
    return [HubFaults.from_json(text, clock) for _ in args.channels]


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json
    import signal

    parser = argparse.ArgumentParser(
        prog="python -m dcmg.runtime.loopback", description="Run loopback CAN hubs until SIGTERM/SIGINT."
    )
    parser.add_argument(
        "channels", nargs="+", metavar="CHANNEL", help="unix socket path or tcp:127.0.0.1:PORT, one hub each"
    )
    parser.add_argument(
        "--stats", help="write the frames forwarded and dropped per channel here (JSON) at exit"
    )
    parser.add_argument("--faults", help="JSON file of fault rules to apply to frames in flight")
    parser.add_argument(
        "--capture-dir", help="write every forwarded frame of each channel to DIR/<label>.cap (read_capture)"
    )
    parser.add_argument(
        "--sync-id", type=int, default=0x80, help="frame id whose count is the simulated tick (PlantSync)"
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="serve each bus at this SCHED_FIFO priority, 1 … 99 (Linux; needs root, CAP_SYS_NICE or ulimit -r)",
    )
    args = parser.parse_args(argv)
    labels = [channel_label(c) for c in args.channels]
    if args.capture_dir and len(set(labels)) < len(labels):
        parser.error(f"--capture-dir: expected channels with distinct names, found {labels}")
    hubs = [
        Hub(c, faults=f, capture=capture_path(args.capture_dir, c) if args.capture_dir else None)
        for c, f in zip(args.channels, _hub_faults(args), strict=True)
    ]
    done = threading.Event()
    failed: list[str] = []

    def serve(hub: Hub) -> None:
        try:
            with realtime_priority(args.rt_priority):  # this thread's policy
                hub.serve()
        except Exception as exc:  # a dead channel ends the hub process, visibly
            failed.append(f"{hub.channel}: {exc!r}")
            done.set()

    threads = [threading.Thread(target=serve, args=(h,), daemon=True) for h in hubs]
    for t in threads:
        t.start()
    print("loopback hub ready: " + ", ".join(args.channels), flush=True)
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait()
    for h in hubs:
        h.stop()
    for t in threads:
        t.join(timeout=2)
    if args.stats:
        from dcmg.atomic import write_atomic

        write_atomic(args.stats, (json.dumps(hub_stats(hubs), indent=2) + "\n").encode())
    total = sum(h.frames for h in hubs)
    dropped = sum(h.dropped for h in hubs)
    print(f"loopback hub stopped: {total} frames forwarded, {dropped} dropped", file=sys.stderr, flush=True)
    for problem in failed:
        print(f"error: loopback hub failed on {problem}", file=sys.stderr, flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
