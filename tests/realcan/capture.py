"""Reading what tests/realcan/session.sh left on the host: the candump capture, the two run
folders and the kernel's receive lists. Plain functions over files, so the heavy analysis
runs on the host and not under emulation."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can

#: The marker frames session.sh sends before and after the socketcan run (an ID the DBC
#: does not define); they bracket the capture and are not microgrid traffic.
MARK_ID = 0x7FF
START = bytes.fromhex("4443414E53545254")
END = bytes.fromhex("4443414E454E4420")

_CANDUMP_LINE = re.compile(
    r"^\((?P<t>[0-9.]+)\) (?P<dev>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>[0-9A-F]*)(?: [RT])?$"
)


@dataclass(frozen=True)
class CapturedFrame:
    """One line of ``candump -L``: kernel timestamp [s], interface, ID, payload."""

    timestamp_s: float
    channel: str
    frame_id: int
    data: bytes


@dataclass(frozen=True)
class Capture:
    """A candump capture split into its marker frames, the run's frames, and the lines
    that are neither (``DROPCOUNT`` notices when candump could not keep up, anything else)."""

    markers: tuple[CapturedFrame, ...]
    frames: tuple[CapturedFrame, ...]
    other_lines: tuple[str, ...]

    def per_bus(self) -> Counter:
        """Frames per interface."""
        return Counter(f.channel for f in self.frames)

    def per_bus_and_id(self) -> Counter:
        """Frames per (interface, frame ID)."""
        return Counter((f.channel, f.frame_id) for f in self.frames)


def read_candump(path: Path) -> Capture:
    """Parse a ``candump -L`` file (classic frames, with or without the direction flag that
    newer can-utils append; remote and FD frames would be "other")."""
    markers, frames, other = [], [], []
    for line in path.read_text().splitlines():
        m = _CANDUMP_LINE.match(line.strip())
        if m is None:
            other.append(line)
            continue
        frame = CapturedFrame(float(m["t"]), m["dev"], int(m["id"], 16), bytes.fromhex(m["data"]))
        (markers if frame.frame_id == MARK_ID and frame.data in (START, END) else frames).append(frame)
    return Capture(tuple(markers), tuple(frames), tuple(other))


def launcher_log_counts(path: Path) -> Counter:
    """Frames per (channel, frame ID) in a run folder's can.log (the launcher's own logger)."""
    return Counter((msg.channel, msg.arbitration_id) for msg in can.LogReader(str(path)))


@dataclass(frozen=True)
class KernelFilter:
    """One entry of a /proc/net/can/rcvlist_* table: a socket's filter on one device."""

    device: str
    can_id: int
    mask: int
    socket: str


_RCVLIST_ROW = re.compile(
    r"^\s*(?P<dev>\S+)\s+(?P<id>[0-9a-fA-F]+)\s+(?P<mask>[0-9a-fA-F]+)\s+\S+\s+(?P<user>[0-9a-fA-F]+)"
)


def read_rcvlist(path: Path) -> list[KernelFilter]:
    """Entries of one receive-list table (rows of ``device can_id can_mask function userdata
    matches ident``; the header and the "(no entry)" lines are skipped)."""
    out = []
    for line in path.read_text().splitlines():
        m = _RCVLIST_ROW.match(line)
        if m is None or m["dev"] == "device":
            continue
        out.append(KernelFilter(m["dev"], int(m["id"], 16), int(m["mask"], 16), m["user"]))
    return out


@dataclass(frozen=True)
class Step:
    """One line of steps.tsv: a step of the session, its exit status and when it ran."""

    status: int
    seconds: int
    start_s: float
    """Epoch seconds, the clock of candump's timestamps."""
    end_s: float


def read_steps(path: Path) -> dict[str, Step]:
    """steps.tsv as {step name: Step}."""
    out = {}
    for line in path.read_text().splitlines():
        name, status, seconds, start, end = line.split("\t")
        out[name] = Step(int(status), int(seconds), float(start), float(end))
    return out
