"""A node's per-tick telemetry, spooled to disk in fixed-size chunks while it runs.

A node holds one chunk in RAM (:data:`CHUNK_TICKS` ticks in preallocated numpy blocks,
≈ 90 KiB with three neighbours) and appends it to the spool file when full, so its memory
is flat in run length; an hour at 1 kHz is ≈ 317 MB on disk instead of in the resident set.
At exit :func:`read_spool` gives the spool back in bounded batches for the recording. No
rerun in the tick loop: a chunk is written with plain ``write`` calls.

File layout (all little-endian)::

    b"DCMGTLM1"  u32 header length  header (UTF-8 JSON: {"format", "keys", "chunk_ticks"})
    chunk*:  b"TLMC"  u32 rows n  u32 neighbours m  u32 CRC-32 of the payload  u32 ids[m]
             payload: i8 ticks[n]  f8 values[len(keys)][n]  f8 ages[m][n]

``values`` are the row keys in header order; ``ages[j]`` is neighbour ``ids[j]``'s age of
its last value [s], NaN on a tick it was not reported (and on every tick before it was
first heard).
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.errors import DcmgError

SPOOL_MAGIC = b"DCMGTLM1"
CHUNK_MAGIC = b"TLMC"
FORMAT = 1
CHUNK_TICKS = 1024
MAX_NEIGHBOURS = 64
"""Most neighbour-age columns a chunk may hold (the DBC has 16 DGs): a bound for a corrupt header."""
MAX_HEADER_BYTES = 65_536
"""Largest JSON header read."""
"""Ticks a node holds in RAM before it appends them to the spool (≈ 1 s at 1 kHz)."""
BATCH_TICKS = 65536
"""Ticks :func:`read_spool` joins into one batch (≈ 6 MiB with three neighbours)."""
AGES_KEY = "neighbour_ages_s"
"""The row key of the neighbour id → age [s] mapping."""

_CHUNK_HEAD = struct.Struct("<4sIII")
_U32 = struct.Struct("<I")
_TICK = np.dtype("<i8")
_VALUE = np.dtype("<f8")
_ID = np.dtype("<u4")


class TelemetrySpoolError(DcmgError, ValueError):
    """A telemetry spool file is truncated, corrupt, or written for other columns."""


class TelemetrySpool:
    """The node's telemetry sink (``Telemetry``: called with ``(tick, row)`` once a tick).

    ``keys``: the row's numeric entries, each stored as float64; ``row[AGES_KEY]`` maps
    neighbour id → age [s]. Call :meth:`close` at exit: it writes the last, partial chunk.
    A spool already at ``path`` (an earlier process's that died before its exit converted
    it, as a restarted node finds it) is not overwritten: it is renamed ``NAME.spool.K``
    and named in ``kept``.
    """

    def __init__(self, path: str | Path, keys: Sequence[str], chunk_ticks: int = CHUNK_TICKS) -> None:
        self.path = Path(path)
        self.keys = tuple(keys)
        self._ticks = np.empty(chunk_ticks, dtype=_TICK)
        self._values = np.empty((len(self.keys), chunk_ticks), dtype=_VALUE)
        self._ages: dict[int, np.ndarray] = {}
        self._n = 0
        self.ticks_written = 0
        self.kept = set_aside(self.path)
        header = json.dumps({"format": FORMAT, "keys": list(self.keys), "chunk_ticks": chunk_ticks})
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise TelemetrySpoolError(f"telemetry spool {self.path}: cannot create it ({exc})") from exc
        self._file.write(SPOOL_MAGIC + _U32.pack(len(header.encode())) + header.encode())
        self._file.flush()

    def __call__(self, tick: int, row: dict) -> None:
        n = self._n
        self._ticks[n] = tick
        values = self._values
        for i, key in enumerate(self.keys):
            values[i, n] = row[key]
        for j, age in row[AGES_KEY].items():
            column = self._ages.get(j)
            if column is None:
                column = self._ages[j] = np.full(len(self._ticks), math.nan, dtype=_VALUE)
            column[n] = age
        self._n = n + 1
        if self._n == len(self._ticks):
            self._write_chunk()

    def _write_chunk(self) -> None:
        n = self._n
        ids = sorted(self._ages)
        payload = [self._ticks[:n].tobytes(), np.ascontiguousarray(self._values[:, :n]).tobytes()]
        payload += [self._ages[j][:n].tobytes() for j in ids]
        crc = 0
        for part in payload:
            crc = zlib.crc32(part, crc)
        head = _CHUNK_HEAD.pack(CHUNK_MAGIC, n, len(ids), crc) + np.asarray(ids, dtype=_ID).tobytes()
        self._file.write(head + b"".join(payload))
        self._file.flush()
        self.ticks_written += n
        self._n = 0
        for column in self._ages.values():
            column.fill(math.nan)

    def close(self) -> None:
        """Write the ticks still held (a partial chunk) and close the file; idempotent."""
        if self._file.closed:
            return
        if self._n:
            self._write_chunk()
        self._file.close()


def set_aside(path: Path) -> Path | None:
    """Rename the file at ``path`` to the first free ``path.K`` (K = 1, 2, …); None if none."""
    if not path.exists():
        return None
    k = 1
    while path.with_name(f"{path.name}.{k}").exists():
        k += 1
    kept = path.with_name(f"{path.name}.{k}")
    path.rename(kept)
    return kept


@dataclass(frozen=True)
class SpoolBatch:
    """Consecutive ticks of a spool: ``values[key]`` and ``ages[id]`` align with ``ticks``."""

    ticks: np.ndarray
    values: dict[str, np.ndarray]
    ages: dict[int, np.ndarray]
    """Neighbour id → age [s] for every neighbour heard in this batch (NaN where not reported)."""


def read_spool(path: str | Path, keys: Sequence[str], batch_ticks: int | None = None) -> Iterator[SpoolBatch]:
    """The spool's ticks in order, in batches of whole chunks of at least ``batch_ticks``
    ticks (default :data:`BATCH_TICKS`; the last batch may be shorter), so a reader's memory
    is bounded by the batch, not the run. Raises :class:`TelemetrySpoolError` naming the file
    and the byte offset of what is wrong."""
    path = Path(path)
    batch_ticks = BATCH_TICKS if batch_ticks is None else batch_ticks
    try:
        f = path.open("rb")
    except OSError as exc:
        raise TelemetrySpoolError(f"telemetry spool {path}: cannot read it ({exc})") from exc
    with f:
        chunk_ticks = _read_header(f, path, tuple(keys))
        pending: list[tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]] = []
        rows = 0
        for chunk in _chunks(f, path, len(keys), chunk_ticks):
            pending.append(chunk)
            rows += len(chunk[0])
            if rows >= batch_ticks:
                yield _join(pending, keys)
                pending, rows = [], 0
        if pending:
            yield _join(pending, keys)


def _read_header(f, path: Path, keys: tuple[str, ...]) -> int:
    """Checks the spool's header; returns its ticks per chunk."""
    head = f.read(len(SPOOL_MAGIC) + _U32.size)
    if len(head) < len(SPOOL_MAGIC) + _U32.size or head[: len(SPOOL_MAGIC)] != SPOOL_MAGIC:
        raise TelemetrySpoolError(
            f"telemetry spool {path}: expected it to start with {SPOOL_MAGIC!r}, found {head[:8]!r}"
        )
    (size,) = _U32.unpack(head[len(SPOOL_MAGIC) :])
    text = f.read(min(size, MAX_HEADER_BYTES))
    try:
        header = json.loads(text.decode())
        found = (header["format"], tuple(header["keys"]))
        chunk_ticks = int(header["chunk_ticks"])
    except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise TelemetrySpoolError(
            f"telemetry spool {path}: expected a JSON header of {size} bytes, found {text[:60]!r} ({exc})"
        ) from exc
    if found != (FORMAT, keys):
        raise TelemetrySpoolError(
            f"telemetry spool {path}: expected format {FORMAT} with columns {list(keys)}, "
            f"found format {found[0]} with columns {list(found[1])}"
        )
    return chunk_ticks


def _exact(f, size: int, path: Path, what: str, offset: int) -> bytes:
    data = f.read(size)
    if len(data) != size:
        raise TelemetrySpoolError(
            f"telemetry spool {path}: truncated at byte {offset}: expected {size} bytes of {what}, "
            f"found {len(data)}"
        )
    return data


def _chunks(f, path: Path, n_keys: int, chunk_ticks: int):
    """(ticks, values[n_keys, n], {id: ages}) of each chunk, checked against its CRC."""
    while True:
        offset = f.tell()
        head = f.read(_CHUNK_HEAD.size)
        if not head:
            return
        if len(head) < _CHUNK_HEAD.size:
            raise TelemetrySpoolError(
                f"telemetry spool {path}: truncated at byte {offset}: expected {_CHUNK_HEAD.size} bytes "
                f"of a chunk header, found {len(head)}"
            )
        magic, n, m, crc = _CHUNK_HEAD.unpack(head)
        if magic != CHUNK_MAGIC:
            raise TelemetrySpoolError(
                f"telemetry spool {path}: expected a chunk ({CHUNK_MAGIC!r}) at byte {offset}, found {magic!r}"
            )
        if not (0 < n <= chunk_ticks and 0 <= m <= MAX_NEIGHBOURS):
            raise TelemetrySpoolError(
                f"telemetry spool {path}: chunk at byte {offset}: expected 1 … {chunk_ticks} ticks and "
                f"0 … {MAX_NEIGHBOURS} neighbours, found {n} and {m} (corrupt header)"
            )
        ids = np.frombuffer(_exact(f, m * _ID.itemsize, path, "neighbour ids", offset), dtype=_ID)
        size = n * _TICK.itemsize + (n_keys + m) * n * _VALUE.itemsize
        payload = _exact(f, size, path, f"a chunk of {n} ticks", offset)
        if zlib.crc32(payload) != crc:
            raise TelemetrySpoolError(
                f"telemetry spool {path}: chunk at byte {offset}: expected CRC-32 {crc:08x}, "
                f"found {zlib.crc32(payload):08x} (corrupt)"
            )
        ticks = np.frombuffer(payload, dtype=_TICK, count=n)
        rest = np.frombuffer(payload, dtype=_VALUE, offset=n * _TICK.itemsize).reshape(n_keys + m, n)
        yield ticks, rest[:n_keys], {int(j): rest[n_keys + k] for k, j in enumerate(ids)}


def _join(chunks, keys: Sequence[str]) -> SpoolBatch:
    ticks = np.concatenate([t for t, _, _ in chunks])
    values = np.concatenate([v for _, v, _ in chunks], axis=1)
    ids = sorted({j for _, _, ages in chunks for j in ages})
    ages = {}
    for j in ids:
        parts = [a[j] if j in a else np.full(len(t), math.nan) for t, _, a in chunks]
        ages[j] = np.concatenate(parts)
    return SpoolBatch(ticks, {key: values[i] for i, key in enumerate(keys)}, ages)
