"""The run's candump log as numpy columns, read in chunks, for the post-processing of long runs.

An hour of a 4-DG real-time run is some 36 million frames. python-can's reader makes a
``can.Message`` of every line (≈ 30 µs each here), and the statistics, the window figures and
the ASC and BLF exports each read the log again. Here each chunk of ≈ 16 MB of lines is
parsed at once with numpy (positions of the separators, hex digits through a table), every
consumer of one pass gets the same chunk, and no per-frame Python object is made except the
ASC text lines themselves.

Only the lines python-can's candump writer makes for classic data frames are taken
(``(1797456235.072541) can 301#02000100AD49EDC2 R``: six decimals, a label that is not a
number, a 3- or 8-digit id, up to 8 data bytes, the direction). A log holding anything else
(remote, error or CAN FD frames, other timestamp forms) raises :class:`NotCanonical`, and
the callers fall back to python-can's reader, whose results these equal
(``tests/runtime/test_log_columns.py``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.errors import DcmgError

CHUNK_BYTES = 16 * 2**20
MAX_LABEL = 16
"""Longest bus label of the fast path [bytes]."""
MAX_LABELS = 64
"""Most bus labels in one chunk of the fast path."""
_HEX = np.full(256, -1, dtype=np.int16)
for _k, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _k
for _k, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _k
_CAN_ERR_FLAG, _CAN_ERR_BUSERROR = 0x20000000, 0x00000080


class NotCanonical(DcmgError, ValueError):
    """A line of the log is not a classic data frame as python-can's candump writer makes it."""


@dataclass(frozen=True)
class FrameColumns:
    """Frames of (part of) a log, one array element per frame, in log order."""

    timestamp: np.ndarray
    """float64 [s since the epoch], equal to python-can's ``float()`` of the line's text."""
    label: np.ndarray
    """int index into :attr:`labels` (the bus label, ``msg.channel``)."""
    labels: tuple[str, ...]
    arbitration_id: np.ndarray
    """uint32, without the extended flag."""
    extended: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    """(n, 8) uint8, zero past the DLC."""
    rx: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamp)


def chunks(path: Path, chunk_bytes: int | None = None) -> Iterator[FrameColumns]:
    """The frames of the candump log at ``path``, a chunk of lines at a time.

    Raises
    ------
    NotCanonical
        A line the fast path does not take (the caller reads the log with python-can).
    """
    carry, size = b"", chunk_bytes or CHUNK_BYTES
    with Path(path).open("rb") as f:
        while block := f.read(size):
            block = carry + block
            cut = block.rfind(b"\n") + 1
            carry = block[cut:]
            if cut:
                yield parse(block[:cut])
    if carry.strip():
        yield parse(carry + b"\n")


def parse(text: bytes) -> FrameColumns:
    """The frames of whole candump lines (``text`` ends in a newline)."""
    a = np.frombuffer(text, dtype=np.uint8)
    ends = np.flatnonzero(a == 10)
    starts = np.concatenate(([0], ends[:-1] + 1))
    spaces = _per_line(a == 32, ends, 3, "three spaces")
    hashes = _per_line(a == 35, ends, 1, "one '#'")[:, 0]
    if not (np.all(a[starts] == 40) and np.all(a[spaces[:, 0] - 1] == 41)):
        raise NotCanonical("a line does not start with '(timestamp)'")
    if not (np.all(spaces[:, 1] < hashes) and np.all(hashes < spaces[:, 2])):
        raise NotCanonical("a line's frame is not between its label and its direction")
    if not np.all(ends == spaces[:, 2] + 2):
        raise NotCanonical("a line does not end in its direction (R or T)")
    label, labels = _labels(a, spaces[:, 0] + 1, spaces[:, 1])
    arb, extended = _ids(a, spaces[:, 1] + 1, hashes)
    dlc, data = _data(a, hashes + 1, spaces[:, 2])
    direction = a[spaces[:, 2] + 1] | 0x20  # lower case
    if not np.all((direction == ord("r")) | (direction == ord("t"))):
        raise NotCanonical("a line's direction is neither R nor T")
    stamp = _timestamps(a, starts + 1, spaces[:, 0] - 1)
    return FrameColumns(stamp, label, labels, arb, extended, dlc, data, direction == ord("r"))


def _per_line(hits: np.ndarray, ends: np.ndarray, count: int, what: str) -> np.ndarray:
    """Positions of ``count`` hits on every line, shape (lines, count)."""
    pos = np.flatnonzero(hits)
    per = np.diff(np.concatenate(([0], np.searchsorted(pos, ends))))
    if len(pos) != count * len(ends) or not np.all(per == count):
        raise NotCanonical(f"expected {what} on every line")
    return pos.reshape(len(ends), count)


def _gather(a: np.ndarray, first: np.ndarray, stop: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Bytes ``first`` … ``stop`` − 1 of each line, right-aligned in ``width`` columns, and
    where they are (a mask); longer fields are refused."""
    length = stop - first
    if np.any(length > width) or np.any(length < 0):
        raise NotCanonical(f"a field is longer than {width} characters")
    cols = np.arange(width) - width
    idx = stop[:, None] + cols[None, :]
    mask = cols[None, :] >= -length[:, None]
    return np.where(mask, a[np.where(mask, idx, 0)], 0), mask


def _hex(a: np.ndarray, first: np.ndarray, stop: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    chars, mask = _gather(a, first, stop, width)
    digits = _HEX[chars]
    if np.any(digits[mask] < 0):
        raise NotCanonical("a frame holds a character that is not a hex digit")
    return np.where(mask, digits, 0).astype(np.uint32), mask


def _ids(a: np.ndarray, first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    digits, _ = _hex(a, first, stop, 8)
    arb = np.zeros(len(first), dtype=np.uint32)
    for k in range(8):
        arb = (arb << np.uint32(4)) | digits[:, k]
    if np.any((arb & _CAN_ERR_FLAG) & (arb & _CAN_ERR_BUSERROR)):
        raise NotCanonical("the log holds an error frame")
    if np.any(stop - first == 0):
        raise NotCanonical("a frame has no id")
    return arb & np.uint32(0x1FFFFFFF), (stop - first) > 3


def _data(a: np.ndarray, first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    length = stop - first
    if np.any(length % 2) or np.any(length > 16):
        raise NotCanonical("a frame's data is not 0 … 8 bytes in hex digits")
    cols = np.arange(16)
    mask = cols[None, :] < length[:, None]
    digits = _HEX[a[np.where(mask, first[:, None] + cols[None, :], 0)]]
    if np.any(digits[mask] < 0):
        raise NotCanonical("a frame's data holds a character that is not a hex digit")
    digits = np.where(mask, digits, 0).astype(np.uint8)
    return (length // 2).astype(np.uint8), (digits[:, 0::2] << 4) | digits[:, 1::2]


def _labels(a: np.ndarray, first: np.ndarray, stop: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    chars, mask = _gather(a, first, stop, MAX_LABEL)
    if np.any(stop - first == 0):
        raise NotCanonical("a line has no bus label")
    del mask
    words = np.ascontiguousarray(chars.astype(np.uint8)).view(np.uint64)  # (n, 2): one label a row
    index = np.full(len(words), -1, dtype=np.int64)
    labels: list[str] = []
    while (left := np.flatnonzero(index < 0)).size:  # a few labels: one vectorised pass each
        row = words[left[0]]
        index[np.all(words == row, axis=1)] = len(labels)
        labels.append(row.tobytes().lstrip(b"\0").decode("ascii", errors="replace"))
        if len(labels) > MAX_LABELS:
            raise NotCanonical(f"more than {MAX_LABELS} bus labels in one chunk")
    if any(label.isdigit() for label in labels):
        raise NotCanonical("a bus label is a number")
    return index, tuple(labels)


def _timestamps(a: np.ndarray, first: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """``(int.6digits)`` as float64: the whole number of µs divided by 10⁶, which is the
    correctly rounded value of the decimal text (below 2⁵³ µs), as ``float()`` gives."""
    if not np.all(a[stop - 7] == ord(".")):
        raise NotCanonical("a timestamp has not six decimals")
    whole, wmask = _gather(a, first, stop - 7, 10)
    frac, _ = _gather(a, stop - 6, stop, 6)
    digits = np.concatenate((whole.astype(np.int64) - 48 * wmask, frac.astype(np.int64) - 48), axis=1)
    if np.any((digits < 0) | (digits > 9)) or np.any(stop - 7 - first == 0):
        raise NotCanonical("a timestamp is not a decimal number")
    micros = digits @ (10 ** np.arange(15, -1, -1, dtype=np.int64))
    return micros / 1e6


class AscOut:
    """Vector ASC from columns, line for line what :class:`dcmg.runtime.log_formats._AscWriter`
    writes for the same frames (python-can's ASC writer with the start on a whole ms)."""

    def __init__(self, path: Path, numbers, writer_cls) -> None:
        self.numbers = numbers
        self.writer = writer_cls(str(path))  # header lines, the start block, the end
        self._prefix: dict[tuple, str] = {}

    def add(self, c: FrameColumns) -> None:
        if not len(c):
            return
        w, start = self.writer, 0
        if not w.header_written:  # the header and the first frame as the writer itself makes them
            msg = message(c, 0)
            msg.channel = self.numbers(msg.channel)
            w.on_message_received(msg)
            start = 1
        channel = _channel_numbers(c, self.numbers)
        stamp = c.timestamp
        rel = np.where(stamp >= w.started, stamp - w.started, stamp)[start:].tolist()
        columns = (channel[c.label], c.arbitration_id, c.extended, c.rx, c.dlc)
        keys = zip(*(col[start:].tolist() for col in columns), strict=True)
        rows = c.data[start:].tobytes()
        lines = []
        for k, (t, key) in enumerate(zip(rel, keys, strict=True)):
            prefix = self._prefix.get(key) or self._make(key)
            lines.append(f"{t: 9.6f} {prefix}{rows[8 * k : 8 * k + key[4]].hex(' ').upper()}\n")
        w.file.write("".join(lines))

    def _make(self, key: tuple) -> str:
        channel, arb, extended, rx, dlc = key
        arb_id = f"{arb:X}" + ("x" if extended else "")
        self._prefix[key] = text = f"{channel + 1}  {arb_id:<15} {'Rx' if rx else 'Tx':<4} d {dlc:x} "
        return text

    def close(self) -> None:
        self.writer.stop()


def message(c: FrameColumns, k: int):
    """Frame ``k`` of ``c`` as the ``can.Message`` python-can's reader makes of its line."""
    import can

    return can.Message(
        timestamp=float(c.timestamp[k]),
        arbitration_id=int(c.arbitration_id[k]),
        is_extended_id=bool(c.extended[k]),
        is_rx=bool(c.rx[k]),
        dlc=int(c.dlc[k]),
        data=bytearray(c.data[k, : c.dlc[k]].tobytes()),
        channel=c.labels[c.label[k]],
    )


def _channel_numbers(c: FrameColumns, numbers) -> np.ndarray:
    """Chunk label index → channel number, the labels asked in the order they first occur."""
    _, first = np.unique(c.label, return_index=True)
    out = np.zeros(len(c.labels), dtype=np.int64)
    for k in sorted(first):
        out[c.label[k]] = numbers(c.labels[c.label[k]])
    return out


_BLF_CAN_MESSAGE = np.dtype(
    [
        ("signature", "S4"),
        ("header_size", "<u2"),
        ("header_version", "<u2"),
        ("object_size", "<u4"),
        ("object_type", "<u4"),
        ("flags", "<u4"),
        ("client_index", "<u2"),
        ("object_version", "<u2"),
        ("timestamp_ns", "<u8"),
        ("channel", "<u2"),
        ("msg_flags", "u1"),
        ("dlc", "u1"),
        ("arbitration_id", "<u4"),
        ("data", "u1", (8,)),
    ]
)
"""One BLF CAN_MESSAGE object: base header, header v1, CAN_MSG (48 bytes, no padding)."""


class BlfOut:
    """Vector BLF from columns, byte for byte what python-can's ``BLFWriter`` (default
    arguments) writes for the same frames: the objects packed by numpy, the stream cut into
    the writer's 128 KiB containers and each deflated alike."""

    def __init__(self, path: Path, numbers) -> None:
        from can.io import blf

        self.blf, self.numbers = blf, numbers
        self.file = Path(path).open("wb")  # noqa: SIM115 - closed by close()
        self.pending = bytearray()
        self.count, self.uncompressed = 0, blf.FILE_HEADER_SIZE
        self.start: float | None = None
        self.stop_ts: float | None = None
        self._header(blf.FILE_HEADER_SIZE)

    def _header(self, filesize: int) -> None:
        blf = self.blf
        head = [b"LOGG", blf.FILE_HEADER_SIZE, blf.BLFWriter.application_id, 0, 0, 0, 2, 6, 8, 1]
        head += [filesize, self.uncompressed, self.count, 0]
        head += [*blf.timestamp_to_systemtime(self.start), *blf.timestamp_to_systemtime(self.stop_ts)]
        self.file.write(blf.FILE_HEADER_STRUCT.pack(*head))
        self.file.write(b"\x00" * (blf.FILE_HEADER_SIZE - blf.FILE_HEADER_STRUCT.size))

    def add(self, c: FrameColumns) -> None:
        if not len(c):
            return
        blf = self.blf
        if self.start is None:
            self.start = int(float(c.timestamp[0]) * 1000) / 1000
        self.stop_ts = float(c.timestamp[-1])
        obj = np.zeros(len(c), dtype=_BLF_CAN_MESSAGE)
        obj["signature"], obj["header_size"], obj["header_version"] = b"LOBJ", 32, 1
        obj["object_size"], obj["object_type"], obj["flags"] = 48, blf.CAN_MESSAGE, blf.TIME_ONE_NANS
        obj["timestamp_ns"] = np.maximum(((c.timestamp - self.start) * 1e9).astype(np.int64), 0)
        obj["channel"] = (_channel_numbers(c, self.numbers) + 1)[c.label]
        obj["msg_flags"] = np.where(c.rx, 0, blf.DIR)
        obj["dlc"] = c.dlc
        obj["arbitration_id"] = c.arbitration_id | np.where(c.extended, blf.CAN_MSG_EXT, 0).astype(np.uint32)
        obj["data"] = c.data
        self.count += len(c)
        self.pending += obj.tobytes()
        size = blf.BLFWriter.max_container_size
        done = 0
        while len(self.pending) - done >= size:
            self._container(memoryview(self.pending)[done : done + size])
            done += size
        del self.pending[:done]

    def _container(self, raw) -> None:
        import zlib

        blf = self.blf
        data = zlib.compress(raw, -1)
        size = blf.OBJ_HEADER_BASE_STRUCT.size + blf.LOG_CONTAINER_STRUCT.size + len(data)
        self.file.write(
            blf.OBJ_HEADER_BASE_STRUCT.pack(
                b"LOBJ", blf.OBJ_HEADER_BASE_STRUCT.size, 1, size, blf.LOG_CONTAINER
            )
        )
        self.file.write(blf.LOG_CONTAINER_STRUCT.pack(blf.ZLIB_DEFLATE, len(raw)))
        self.file.write(data)
        self.file.write(b"\x00" * (size % 4))
        self.uncompressed += blf.OBJ_HEADER_BASE_STRUCT.size + blf.LOG_CONTAINER_STRUCT.size + len(raw)

    def close(self) -> None:
        if self.pending:
            self._container(memoryview(bytes(self.pending)))
            self.pending.clear()
        filesize = self.file.tell()
        self.file.seek(0)
        self._header(filesize)
        self.file.close()
