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

from dcmg.contract.busload import bus_load, frame_bits
from dcmg.contract.wire import Wire
from dcmg.runtime.log_formats import ChannelNumbers, read_log, write_log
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


def _frames(path: Path) -> Iterator[_Frame]:
    wire = Wire()
    for msg in read_log(path):
        try:
            name = wire.db.get_message_by_frame_id(msg.arbitration_id).name
        except KeyError:
            name = f"0x{msg.arbitration_id:X}"
        yield _Frame(msg.timestamp, msg.channel or "?", name, msg.dlc)


def bus_statistics(
    path: Path, roles: Mapping[str, str], duration_s: float, bitrate_bps: int
) -> tuple[BusStatistics, ...]:
    """Frames and load per bus of the log at ``path`` over ``duration_s`` of simulated time.

    Only the frames from the first to the last PlantSync count: the heartbeats nodes send
    while they wait for the plant (and after it has stopped) belong to no simulated time,
    and counted against it they inflated the load several times over on a short run.
    """
    frames = list(_frames(path))
    sync = [f.timestamp for f in frames if f.name == "PlantSync"]
    start, end = (sync[0], sync[-1]) if sync else (float("-inf"), float("inf"))
    counts: dict[str, Counter] = {}
    totals: Counter = Counter(f.label for f in frames)
    dlc: dict[str, int] = {}
    for f in frames:
        if start <= f.timestamp <= end:
            counts.setdefault(f.label, Counter())[f.name] += 1
            dlc[f.name] = f.dlc
    out = []
    for label in sorted(totals):
        load = bus_load(counts.get(label, Counter()), dlc, duration_s, bitrate_bps)
        out.append(
            BusStatistics(
                label=label,
                role=roles.get(label, f"unknown bus (not {', '.join(sorted(roles))})"),
                frames=sum(counts.get(label, Counter()).values()),
                frames_in_log=totals[label],
                frames_per_s=load.frames_per_s,
                load=load.load,
                bitrate_bps=bitrate_bps,
            )
        )
    return tuple(out)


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
    ticks_per_window = max(1, round(window_s / period_s))
    per: dict[str, dict[int, Counter]] = {}
    for tick, f in _frames_by_tick(list(_frames(path))):
        w = tick // ticks_per_window
        per.setdefault(f.label, {}).setdefault(w, Counter())[(f.name.split("_")[-1], f.dlc)] += 1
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
        yield tick, f


def vector_channels(roles: Mapping[str, str]) -> dict[str, int]:
    """Bus label → 0-based channel number for ASC/BLF (written 1-based): the HIL I/O link
    first, then the microgrid bus, so each bus keeps its own channel as CANoe expects."""
    order = {HIL: 0, SHARED: 0, MICROGRID: 1}
    labels = sorted(roles, key=lambda label: (order.get(roles[label], 2), label))
    return {label: k for k, label in enumerate(labels)}


def export_vector_logs(path: Path, channels: Mapping[str, int]) -> tuple[Path, ...]:
    """The candump log at ``path`` again as Vector ASC and BLF, each bus on its channel from
    ``channels`` (label → 0-based number; other labels after them), absolute timestamps kept."""
    written = []
    for ext in (".asc", ".blf"):
        target = path.with_suffix(ext)
        with step(f"CAN log as {target.name}"):
            write_log(read_log(path), target, ChannelNumbers(dict(channels)))
        written.append(target)
    return tuple(written)
