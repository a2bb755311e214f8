"""CAN logs in the formats users already read — candump ``.log``, Vector ``.asc``/``.blf`` and
``.csv`` — with each bus on its own channel and absolute timestamps, both ways.

python-can does the reading and writing; three things are added so that a round trip
(ASC → BLF → log, say) keeps what it should: ASC is read with absolute timestamps and
written with a measurement start on a whole millisecond (the header holds only ms, the
lines µs), bus labels ("hil", "can", "vcan0") become channel numbers for the formats that
only hold numbers, and the CSV carries a ``channel`` column (python-can's CSV has none).
"""

from __future__ import annotations

import csv
import heapq
import math
import re
from collections.abc import Iterable, Iterator
from datetime import datetime
from pathlib import Path

import can

from dcmg.errors import DcmgError

SUFFIXES = (".log", ".asc", ".blf", ".csv")
CSV_COLUMNS = ("timestamp", "channel", "arbitration_id", "extended", "remote", "error", "dlc", "data_hex")
PYTHON_CAN_CSV = "timestamp,arbitration_id,extended,remote,error,dlc,data"
#: Labels the project gives its buses → channel number (0-based; ASC/BLF write it 1-based):
#: the HIL I/O link first, then the microgrid bus, as in the run's own ASC/BLF exports.
KNOWN_LABELS = {"hil": 0, "can": 1}


class LogFormatError(DcmgError, ValueError):
    """A CAN log file is missing, of an unknown kind, or holds a line that is not a frame."""


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise LogFormatError(f"{path}: expected a CAN log ending in {', '.join(SUFFIXES)}, found {suffix!r}")
    return suffix


def read_log(path: str | Path) -> Iterator[can.Message]:
    """Every frame of the log at ``path``, with absolute timestamps [s since the epoch]."""
    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise LogFormatError(f"{path}: no such CAN log")
    if suffix == ".asc":
        return iter(can.ASCReader(str(path), relative_timestamp=False))
    if suffix == ".csv":
        return _read_csv(path)
    return iter(can.LogReader(str(path)))


class ChannelNumbers:
    """Bus label → channel number for ASC/BLF, stable within one file: numbers stay numbers,
    ``hil``/``can`` take 0/1, a label ending in digits (``vcan1``) takes those digits, and any
    other label (or one whose number is taken) the next free number."""

    def __init__(self, fixed: dict[str, int] | None = None) -> None:
        self._by_label: dict[str, int] = dict(fixed or {})

    def __call__(self, channel: str | int | None) -> int:
        if isinstance(channel, int):
            return channel
        label = channel or "?"
        if label not in self._by_label:
            wanted = KNOWN_LABELS.get(label)
            digits = re.search(r"(\d+)$", label)
            if wanted is None and digits:
                wanted = int(digits.group(1))
            taken = set(self._by_label.values())
            if wanted is None or wanted in taken:
                wanted = next(n for n in range(len(taken) + 1) if n not in taken)
            self._by_label[label] = wanted
        return self._by_label[label]


def write_log(messages: Iterable[can.Message], out: str | Path, numbers: ChannelNumbers | None = None) -> int:
    """Write ``messages`` to ``out`` in the format its suffix names; returns the frame count.

    ASC and BLF hold channel numbers only: labels become numbers by ``numbers`` (default
    :class:`ChannelNumbers`). candump ``.log`` and ``.csv`` keep labels as they are.
    """
    out = Path(out)
    suffix = _suffix(out)
    numbers = numbers or ChannelNumbers()
    if suffix == ".csv":
        return _write_csv(messages, out)
    count = 0
    writer = _AscWriter(str(out)) if suffix == ".asc" else can.Logger(str(out))
    with writer:
        for msg in messages:
            if suffix in (".asc", ".blf"):
                msg.channel = numbers(msg.channel)
            writer.on_message_received(msg)
            count += 1
    return count


class _AscWriter(can.ASCWriter):
    """python-can's ASC writer with the measurement start on a whole millisecond, so that
    the header's ms date plus the lines' µs offsets give back each absolute timestamp."""

    def _format_header_datetime(self, dt: datetime) -> str:
        """The header date with its milliseconds as three digits: python-can writes 58 ms as
        ".58", which its own reader takes for 580 ms."""
        return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000 % 1000:03d}"))

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if not self.header_written and timestamp is not None:
            start = math.floor(timestamp * 1e3) / 1e3
            self.started = self.last_timestamp = start
            self.file.write(
                f"Begin Triggerblock {self._format_header_datetime(datetime.fromtimestamp(start))}\n"
            )
            self.header_written = True
            super().log_event("Start of measurement")
        super().log_event(message, timestamp)


def _write_csv(messages: Iterable[can.Message], out: Path) -> int:
    count = 0
    with out.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_COLUMNS)
        for msg in messages:
            writer.writerow(
                [
                    f"{msg.timestamp:.6f}",
                    "" if msg.channel is None else msg.channel,
                    f"0x{msg.arbitration_id:X}",
                    int(msg.is_extended_id),
                    int(msg.is_remote_frame),
                    int(msg.is_error_frame),
                    msg.dlc,
                    bytes(msg.data).hex(),
                ]
            )
            count += 1
    return count


def _read_csv(path: Path) -> Iterator[can.Message]:
    with path.open(encoding="utf-8", newline="") as f:
        header = f.readline().strip()
        if header == PYTHON_CAN_CSV:
            yield from can.CSVReader(str(path))
            return
        if header != ",".join(CSV_COLUMNS):
            raise LogFormatError(
                f"{path}: expected the CSV header {','.join(CSV_COLUMNS)!r}, found {header!r}"
            )
        for line_no, row in enumerate(csv.reader(f), start=2):
            yield _csv_message(path, line_no, row)


def _csv_message(path: Path, line_no: int, row: list[str]) -> can.Message:
    if len(row) != len(CSV_COLUMNS):
        raise LogFormatError(f"{path}:{line_no}: expected {len(CSV_COLUMNS)} columns, found {len(row)}")
    stamp, channel, arb_id, extended, remote, error, dlc, data = row
    try:
        return can.Message(
            timestamp=float(stamp),
            channel=int(channel) if channel.isdigit() else (channel or None),
            arbitration_id=int(arb_id, 16),
            is_extended_id=extended == "1",
            is_remote_frame=remote == "1",
            is_error_frame=error == "1",
            dlc=int(dlc),
            data=bytes.fromhex(data),
            check=True,
        )
    except ValueError as exc:
        raise LogFormatError(f"{path}:{line_no}: not a CAN frame ({exc}): {','.join(row)!r}") from exc


def merge_logs(paths: Iterable[str | Path], out: str | Path) -> int:
    """One log of the frames of ``paths`` (one per bus, say), in timestamp order, written to
    ``out`` in the format its suffix names; returns the frame count."""
    streams = [read_log(p) for p in paths]
    return write_log(heapq.merge(*streams, key=lambda m: m.timestamp), out)
