"""The run's CAN log (candump ``can.log``): frame counts and bus load per bus, the same in
100 ms windows for the recording, and the log again as Vector ASC and BLF.

Each bus is named by the label its frames carry (``msg.channel``: "can"/"hil" over the
loopback hub, "vcan1"/"vcan0" over SocketCAN) and has a role: the HIL I/O link (measurements
and commands), the microgrid bus (consensus, heartbeats, diagnostics), or both when they
share one channel.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cantools.database.errors import DecodeError

from dcmg.contract.busload import bus_load, frame_bits
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.runtime.log_columns import AscOut, BlfOut, FrameColumns, NotCanonical, chunks
from dcmg.runtime.log_formats import ChannelNumbers, _AscWriter, read_log, write_log
from dcmg.runtime.progress import step

HIL, MICROGRID, SHARED = "HIL I/O link", "microgrid bus", "HIL I/O link and microgrid bus"


@dataclass(frozen=True)
class BusStatistics:
    """One bus over the whole run."""

    label: str
    role: str
    """:data:`HIL`, :data:`MICROGRID` or :data:`SHARED`."""
    frames: int
    """Frames from the first to the last PlantSync (the simulated run)."""
    frames_in_log: int
    """Every frame of the log, the waiting before and after the run included."""
    frames_per_s: float
    """Per simulated second of the run."""
    load: float
    """Share of the bitrate the frames occupy, stuff bits included [1]."""
    bitrate_bps: int


@dataclass(frozen=True)
class BusWindows:
    """One bus in windows of simulated time (a fixed number of ticks; for the recording)."""

    label: str
    ticks: np.ndarray
    """Control tick at the start of each window."""
    frames_per_s: np.ndarray
    """Per simulated second of each window."""
    load: np.ndarray
    load_by_message: Mapping[str, np.ndarray]
    """Message kind ("Measurement", "Consensus", …) → its share of the bitrate [1]."""


@dataclass(frozen=True)
class _Frame:
    timestamp: float
    label: str
    name: str
    dlc: int
    waiting: bool
    """A node's heartbeat of the wait (see :class:`WaitingHeartbeats`)."""


class WaitingHeartbeats:
    """Which frames of a log are the heartbeats nodes send while they wait for the plant.

    Before its first PlantSync a lockstep node sends its status (State Ready, or Boot or
    WaitingForGains, with its authenticator) every 0.1 s of wall time; from then on its
    status frames are paced by ticks. A heartbeat the node sent just before it read the
    first PlantSync can reach the bus after it, so a window that begins at the first
    PlantSync would count it, or not, by a race. Such a heartbeat was sent before the node
    ran tick 0, so before its tick-0 command, which the plant waits for before it sends its
    second PlantSync. Status frames in a state of the wait that come before the second
    PlantSync, and the authenticator after each (same node, same bus), are therefore the
    wait's whatever their place in the log. A node's first status of the run says Running
    (or Fault, or Stopped) and counts; from the second PlantSync on every status frame
    counts (a node still waiting for gains sends its own every 200 ticks, a node restarted
    mid-run its heartbeats until it has read a PlantSync). Fed in log order, a chunk at a
    time (:meth:`mask`) or frame by frame (:meth:`waiting`).
    """

    WAIT = frozenset({NodeState.BOOT, NodeState.WAITING_FOR_GAINS, NodeState.READY})
    """States a node reports while it waits for the plant."""

    def __init__(self, wire: Wire) -> None:
        self._db = wire.db
        self._status: dict[int, int] = {}
        """Frame id of DGn_Status → n."""
        self._auth: dict[int, int] = {}
        """Frame id of DGn_StatusAuth → n."""
        for msg in wire.db.messages:
            head, _, kind = msg.name.partition("_")
            if head.startswith("DG") and head[2:].isdigit() and kind in ("Status", "StatusAuth"):
                (self._status if kind == "Status" else self._auth)[msg.frame_id] = int(head[2:])
        self._sync = wire.frame_id("PlantSync")
        self._ids = np.array(sorted({*self._status, *self._auth, self._sync}), dtype=np.int64)
        self._syncs = 0
        """PlantSync frames so far (from the second on, the wait is over for every node)."""
        self._auth_due: set[tuple[str, int]] = set()
        """(bus, node) whose last status was a heartbeat of the wait: its next authenticator is too."""

    def waiting(self, label: str, arbitration_id: int, data: bytes) -> bool:
        """Whether this frame (on the bus ``label``) is a heartbeat of the wait."""
        if arbitration_id == self._sync:
            self._syncs += 1
            return False
        node = self._status.get(arbitration_id)
        if node is not None:
            waiting = self._syncs < 2 and self._state(arbitration_id, data) in self.WAIT
            (self._auth_due.add if waiting else self._auth_due.discard)((label, node))
            return waiting
        node = self._auth.get(arbitration_id)
        if node is not None and (label, node) in self._auth_due:
            self._auth_due.discard((label, node))
            return True
        return False

    def mask(self, c: FrameColumns) -> np.ndarray:
        """:meth:`waiting` for every frame of ``c``, as a boolean array."""
        out = np.zeros(len(c), dtype=bool)
        for k in np.flatnonzero(np.isin(c.arbitration_id, self._ids)).tolist():
            label = c.labels[int(c.label[k])]
            out[k] = self.waiting(label, int(c.arbitration_id[k]), bytes(c.data[k, : int(c.dlc[k])]))
        return out

    def _state(self, arbitration_id: int, data: bytes) -> int | None:
        """The State signal, or None for a payload that does not decode (a hostile log's)."""
        try:
            return int(self._db.decode_message(arbitration_id, data, decode_choices=False)["State"])
        except (DecodeError, ValueError, KeyError):
            return None


def _frames(path: Path) -> Iterator[_Frame]:
    wire = Wire()
    heartbeats = WaitingHeartbeats(wire)
    for msg in read_log(path):
        try:
            name = wire.db.get_message_by_frame_id(msg.arbitration_id).name
        except KeyError:
            name = f"0x{msg.arbitration_id:X}"
        label = msg.channel or "?"
        waiting = heartbeats.waiting(label, msg.arbitration_id, bytes(msg.data))
        yield _Frame(msg.timestamp, label, name, msg.dlc, waiting)


class _Names:
    """Message name per frame id (the DBC's, else ``0x…``), as arrays for a chunk's ids."""

    def __init__(self) -> None:
        self.db = Wire().db
        self.names: list[str] = []
        self._index: dict[int, int] = {}

    def name(self, arbitration_id: int) -> str:
        try:
            return self.db.get_message_by_frame_id(arbitration_id).name
        except KeyError:
            return f"0x{arbitration_id:X}"

    def of(self, ids: np.ndarray) -> np.ndarray:
        """Index into :attr:`names` of every frame id in ``ids``."""
        uniq, inverse = np.unique(ids, return_inverse=True)
        for i in uniq.tolist():
            if i not in self._index:
                self._index[i] = len(self.names)
                self.names.append(self.name(i))
        return np.array([self._index[i] for i in uniq.tolist()], dtype=np.int64)[inverse]


@dataclass(frozen=True)
class _Counted:
    """What the statistics need of a log: frames per message name and bus in the run, all
    frames per bus, and the DLC of each message (the last one seen in the run)."""

    counts: dict[str, Counter]
    totals: Counter
    dlc: dict[str, int]


def _count_messages(path: Path) -> _Counted:
    """The reference: python-can's reader, frame by frame."""
    frames = list(_frames(path))
    sync = [f.timestamp for f in frames if f.name == "PlantSync"]
    start, end = (sync[0], sync[-1]) if sync else (float("-inf"), float("inf"))
    counts: dict[str, Counter] = {}
    totals: Counter = Counter(f.label for f in frames)
    dlc: dict[str, int] = {}
    for f in frames:
        if start <= f.timestamp <= end and not f.waiting:
            counts.setdefault(f.label, Counter())[f.name] += 1
            dlc[f.name] = f.dlc
    return _Counted(counts, totals, dlc)


def _count_columns(path: Path) -> _Counted:
    """The same from the log's columns (:mod:`dcmg.runtime.log_columns`): 13 bytes a frame
    are kept until the run's first and last PlantSync are known."""
    names, labels, heartbeats = _Names(), _Labels(), WaitingHeartbeats(Wire())
    parts = []
    for c in chunks(path):
        parts.append((c.timestamp, labels.of(c), names.of(c.arbitration_id), c.dlc, heartbeats.mask(c)))
    if not parts:
        return _Counted({}, Counter(), {})
    stamp, label, name, dlc, waiting = (np.concatenate(col) for col in zip(*parts, strict=True))
    del parts
    sync = stamp[name == names.names.index("PlantSync")] if "PlantSync" in names.names else stamp[:0]
    inside = (sync[0] <= stamp) & (stamp <= sync[-1]) if len(sync) else np.ones(len(stamp), dtype=bool)
    inside &= ~waiting
    totals = Counter(
        dict(zip(labels.labels, np.bincount(label, minlength=len(labels.labels)).tolist(), strict=True))
    )
    counts: dict[str, Counter] = {}
    key = label[inside] * len(names.names) + name[inside]
    uniq, number = np.unique(key, return_counts=True)
    for k, n in zip(uniq.tolist(), number.tolist(), strict=True):
        counts.setdefault(labels.labels[k // len(names.names)], Counter())[
            names.names[k % len(names.names)]
        ] = n
    named, dlc_in = name[inside][::-1], dlc[inside][::-1]
    last = dict(zip(*(a.tolist() for a in np.unique(named, return_index=True)), strict=True))
    return _Counted(counts, +totals, {names.names[n]: int(dlc_in[k]) for n, k in last.items()})


class _Labels:
    """Bus labels over the chunks of one log: chunk label index → one index for the log."""

    def __init__(self) -> None:
        self.labels: list[str] = []

    def of(self, c: FrameColumns) -> np.ndarray:
        for label in c.labels:
            if label not in self.labels:
                self.labels.append(label)
        return np.array([self.labels.index(label) for label in c.labels], dtype=np.int64)[c.label]


def bus_statistics(
    path: Path, roles: Mapping[str, str], duration_s: float, bitrate_bps: int
) -> tuple[BusStatistics, ...]:
    """Frames and load per bus of the log at ``path`` over ``duration_s`` of simulated time.

    Only the frames from the first to the last PlantSync count: the heartbeats nodes send
    while they wait for the plant (and after it has stopped) belong to no simulated time,
    and counted against it they inflated the load several times over on a short run. A
    heartbeat of the wait that reached the bus just after the first PlantSync does not
    count either (:class:`WaitingHeartbeats`).
    """
    try:
        counted = _count_columns(path)
    except NotCanonical:
        counted = _count_messages(path)
    out = []
    for label in sorted(counted.totals):
        counts = counted.counts.get(label, Counter())
        load = bus_load(counts, counted.dlc, duration_s, bitrate_bps)
        out.append(
            BusStatistics(
                label=label,
                role=roles.get(label, f"unknown bus (not {', '.join(sorted(roles))})"),
                frames=sum(counts.values()),
                frames_in_log=counted.totals[label],
                frames_per_s=load.frames_per_s,
                load=load.load,
                bitrate_bps=bitrate_bps,
            )
        )
    return tuple(out)


_Windows = dict[str, dict[int, Counter]]
"""Bus label → window index → (message kind, DLC) → frames."""


def _frames_by_tick(frames: list[_Frame]) -> Iterator[tuple[int, _Frame]]:
    """(tick, frame) for the frames from the first PlantSync up to the last, in log order.
    The last is the plant's halt (Running 0, sent once the last tick's commands are in): it
    closes the last tick and starts none."""
    syncs = [i for i, f in enumerate(frames) if f.name == "PlantSync"]
    if not syncs:
        return
    tick = -1
    for f in frames[syncs[0] : syncs[-1]]:
        tick += f.name == "PlantSync"
        if not f.waiting:
            yield tick, f


def _windows_of_messages(path: Path, period_s: float, window_s: float) -> _Windows:
    """The reference: python-can's reader, frame by frame, windows of ticks."""
    ticks_per_window = _ticks_per_window(period_s, window_s)
    per: _Windows = {}
    for tick, f in _frames_by_tick(list(_frames(path))):
        per.setdefault(f.label, {}).setdefault(tick // ticks_per_window, Counter())[
            (f.name.split("_")[-1], f.dlc)
        ] += 1
    return per


def _ticks_per_window(period_s: float, window_s: float) -> int:
    return max(1, round(window_s / period_s))


class _WindowCounter:
    """:func:`_windows_of_messages` from columns, a chunk at a time (counts only).

    A frame's tick is the number of PlantSyncs up to and including it, minus one, counted
    across chunks. The frames of the latest tick are also kept apart (:attr:`tail`): when
    the log ends, that tick is the plant's halt and its frames are taken out again."""

    def __init__(self, period_s: float, window_s: float) -> None:
        self.ticks_per_window = _ticks_per_window(period_s, window_s)
        self.names, self.labels = _Names(), _Labels()
        self.heartbeats = WaitingHeartbeats(Wire())
        self.per: _Windows = {}
        self.syncs = 0
        self.tail: _Windows = {}

    def add(self, c: FrameColumns) -> None:
        if not len(c):
            return
        name, label = self.names.of(c.arbitration_id), self.labels.of(c)
        sync = self.names.names.index("PlantSync") if "PlantSync" in self.names.names else -1
        tick = self.syncs - 1 + np.cumsum(name == sync)
        last = int(tick[-1])
        self.tail = {} if last > self.syncs - 1 else self.tail
        self.syncs = last + 1
        inside = (tick >= 0) & ~self.heartbeats.mask(c)
        self._count(self.per, tick[inside], label[inside], name[inside], c.dlc[inside])
        latest = tick == last
        self._count(
            self.tail,
            tick[latest & inside],
            label[latest & inside],
            name[latest & inside],
            c.dlc[latest & inside],
        )

    def _count(self, into: _Windows, tick, label, name, dlc) -> None:
        if not len(tick):
            return
        w = tick // self.ticks_per_window
        n_names, n_labels, w0 = len(self.names.names), len(self.labels.labels), int(w.min())
        key = (((w - w0) * n_labels + label) * n_names + name) * 9 + dlc
        uniq, counts = np.unique(key, return_counts=True)
        d, rest = uniq % 9, uniq // 9
        name_of, rest = rest % n_names, rest // n_names
        label_of, window = rest % n_labels, rest // n_labels + w0
        kinds = [n.split("_")[-1] for n in self.names.names]
        for win, lab, nm, dd, n in zip(
            *(a.tolist() for a in (window, label_of, name_of, d, counts)), strict=True
        ):
            into.setdefault(self.labels.labels[lab], {}).setdefault(win, Counter())[(kinds[nm], dd)] += n

    def result(self) -> _Windows:
        """The counts without the frames from the last PlantSync on (see the class)."""
        for label, windows in self.tail.items():
            for w, counts in windows.items():
                left = self.per[label][w]
                left.subtract(counts)
                left = +left
                if left:
                    self.per[label][w] = left
                else:
                    del self.per[label][w]
            if not self.per[label]:
                del self.per[label]
        self.tail = {}
        return self.per


def bus_windows(
    path: Path, period_s: float, bitrate_bps: int, window_s: float = 0.1
) -> tuple[BusWindows, ...]:
    """Frames per simulated second and load per ``window_s`` of simulated time, per bus.

    A frame belongs to the tick of the PlantSync before it (the n-th PlantSync starts tick
    n − 1), so a window is ``window_s / period_s`` ticks whatever the wall clock did: in
    lockstep a slow tick is still one tick. Frames before the first PlantSync and from the
    last on (the plant's halt; nodes waiting for the plant, or stopping) belong to no tick
    and are left out, as in :func:`bus_statistics`.
    """
    counter = _WindowCounter(period_s, window_s)
    try:
        for c in chunks(path):
            counter.add(c)
        per = counter.result()
    except NotCanonical:
        per = _windows_of_messages(path, period_s, window_s)
    return windows_from_counts(per, period_s, bitrate_bps, window_s)


def windows_from_counts(
    per: _Windows, period_s: float, bitrate_bps: int, window_s: float
) -> tuple[BusWindows, ...]:
    """:class:`BusWindows` per bus from the frame counts of each window of ticks."""
    ticks_per_window = _ticks_per_window(period_s, window_s)
    span_s = ticks_per_window * period_s
    out = []
    for label, windows in sorted(per.items()):
        idx = sorted(windows)

        def share(w: int, kind: str | None = None, windows=windows) -> float:
            bits = sum(c * frame_bits(dlc) for (k, dlc), c in windows[w].items() if kind in (None, k))
            return bits / span_s / bitrate_bps

        kinds = sorted({k for w in idx for (k, _) in windows[w]})
        out.append(
            BusWindows(
                label=label,
                ticks=np.array(idx, dtype=np.int64) * ticks_per_window,
                frames_per_s=np.array([sum(windows[w].values()) for w in idx]) / span_s,
                load=np.array([share(w) for w in idx]),
                load_by_message={k: np.array([share(w, k) for w in idx]) for k in kinds},
            )
        )
    return tuple(out)


def vector_channels(roles: Mapping[str, str]) -> dict[str, int]:
    """Bus label → 0-based channel number for ASC/BLF (written 1-based): the HIL I/O link
    first, then the microgrid bus, so each bus keeps its own channel as CANoe expects."""
    order = {HIL: 0, SHARED: 0, MICROGRID: 1}
    labels = sorted(roles, key=lambda label: (order.get(roles[label], 2), label))
    return {label: k for k, label in enumerate(labels)}


def export_vector_logs(path: Path, channels: Mapping[str, int]) -> tuple[Path, ...]:
    """The candump log at ``path`` again as Vector ASC and BLF, each bus on its channel from
    ``channels`` (label → 0-based number; other labels after them), absolute timestamps kept."""
    _export(path, channels, None)
    return path.with_suffix(".asc"), path.with_suffix(".blf")


def export_and_window(
    path: Path, channels: Mapping[str, int], period_s: float, bitrate_bps: int, window_s: float = 0.1
) -> tuple[BusWindows, ...]:
    """:func:`export_vector_logs` and :func:`bus_windows` in one pass over the log."""
    counter = _WindowCounter(period_s, window_s)
    per = _export(path, channels, counter)
    if per is None:
        per = _windows_of_messages(path, period_s, window_s)
    return windows_from_counts(per, period_s, bitrate_bps, window_s)


def _export(path: Path, channels: Mapping[str, int], counter: _WindowCounter | None) -> _Windows | None:
    """ASC and BLF (and the window counts) from the log's columns; a log the fast path does
    not take is written again by python-can (and None returned for the counts)."""
    numbers = ChannelNumbers(dict(channels))
    with step(f"CAN log as {path.with_suffix('.asc').name} and {path.with_suffix('.blf').name}"):
        asc, blf = (
            AscOut(path.with_suffix(".asc"), numbers, _AscWriter),
            BlfOut(path.with_suffix(".blf"), numbers),
        )
        try:
            for c in chunks(path):
                asc.add(c)
                blf.add(c)
                if counter is not None:
                    counter.add(c)
        except NotCanonical:
            for ext in (".asc", ".blf"):
                write_log(read_log(path), path.with_suffix(ext), ChannelNumbers(dict(channels)))
            return None
        finally:
            asc.close()
            blf.close()
    return None if counter is None else counter.result()
