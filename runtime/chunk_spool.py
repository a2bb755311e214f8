"""Per-tick rows spooled to disk in fixed-size chunks while a process runs: one file format
for every spool of the run (a node's telemetry, :mod:`dcmg.runtime.telemetry_spool`; the
plant's trace, :mod:`dcmg.runtime.plant_trace`).

A writer holds one chunk in RAM (:data:`CHUNK_TICKS` rows in preallocated numpy blocks, one
per column) and appends it to the file when full, so its memory is flat in run length. At
exit :func:`read_chunks` gives the spool back in bounded batches. No rerun or numpy I/O in
the tick loop: a chunk is written with plain ``write`` calls.

File layout (all little-endian)::

    magic (8 bytes, per kind)  u32 header length  header (UTF-8 JSON:
        {"format": 1, "keys": [name, ...], "layout": [[dtype, shape], ...], "chunk_ticks": N})
    chunk*:  chunk magic (4 bytes)  u32 rows n  u32 keyed columns m  u32 CRC-32 of the payload
             u32 ids[m]
             payload: i8 ticks[n]  column 1 … column K  f8 keyed[m][n]

Column k holds n rows of ``layout[k]`` in C order: a scalar column (shape ``[]``) is n
values, a vector column of shape ``[w]`` is n × w. Keyed columns are float64 series named by
an id that a chunk holds only if they had a value in it (a node's neighbour ages), NaN on
its ticks without one. A header without "layout" (a node's spool before the plant's trace
used this format) has float64 scalar columns only.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.errors import DcmgError

FORMAT = 1
CHUNK_TICKS = 1024
"""Rows a writer holds in RAM before it appends them to the spool (≈ 1 s at 1 kHz)."""
BATCH_TICKS = 65536
"""Rows :func:`read_chunks` joins into one batch by default."""
MAX_CHUNK_TICKS = 1 << 20
"""Most rows a chunk may declare: a bound for a corrupt header."""
MAX_HEADER_BYTES = 65_536
"""Largest JSON header read."""

_CHUNK_HEAD = struct.Struct("<4sIII")
_U32 = struct.Struct("<I")
_TICK = np.dtype("<i8")
_KEYED = np.dtype("<f8")
_ID = np.dtype("<u4")


class SpoolError(DcmgError, ValueError):
    """A spool file is missing, truncated, corrupt, or written for other columns."""


@dataclass(frozen=True)
class SpoolColumn:
    """One quantity a row holds: ``width`` values of ``dtype`` (None: a single value)."""

    name: str
    dtype: str = "<f8"
    width: int | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        return () if self.width is None else (self.width,)

    @property
    def row_bytes(self) -> int:
        return np.dtype(self.dtype).itemsize * (1 if self.width is None else self.width)

    def header(self) -> list:
        return [np.dtype(self.dtype).str, list(self.shape)]


@dataclass(frozen=True)
class SpoolLayout:
    """What a kind of spool holds and how its damage is reported."""

    what: str
    """How messages name the file's kind (``"telemetry spool"``)."""
    magic: bytes
    """The file's first 8 bytes."""
    chunk_magic: bytes
    """Each chunk's first 4 bytes."""
    columns: tuple[SpoolColumn, ...]
    error: type[SpoolError] = SpoolError
    max_keyed: int = 0
    """Most keyed columns a chunk may hold (0: none): a bound for a corrupt chunk header."""
    keyed_name: str = "keyed columns"

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def header(self, chunk_ticks: int) -> bytes:
        layout = [c.header() for c in self.columns]
        text = json.dumps(
            {"format": FORMAT, "keys": list(self.keys), "layout": layout, "chunk_ticks": chunk_ticks}
        )
        return self.magic + _U32.pack(len(text.encode())) + text.encode()

    def fail(self, path: Path, message: str) -> SpoolError:
        return self.error(f"{self.what} {path}: {message}")


class ChunkSpool:
    """The writer: fill row :attr:`n` of every block (and of any :meth:`keyed` column), then
    :meth:`commit` it. A row is in the spool only once committed, so a stop mid-row leaves
    the spool at its last whole row. Call :meth:`close` at exit: it writes the last, partial
    chunk. A spool already at ``path`` (an earlier process's that died before its exit
    converted it) is not overwritten: it is renamed ``NAME.K`` and named in ``kept``.
    """

    def __init__(self, path: str | Path, layout: SpoolLayout, chunk_ticks: int = CHUNK_TICKS) -> None:
        self.path, self.layout = Path(path), layout
        self.ticks = np.empty(chunk_ticks, dtype=_TICK)
        self.blocks = {c.name: np.empty((chunk_ticks, *c.shape), dtype=c.dtype) for c in layout.columns}
        self._keyed: dict[int, np.ndarray] = {}
        self.n = 0
        self.ticks_written = 0
        self._torn: tuple[int, bytes] | None = None
        self.kept = set_aside(self.path)
        try:
            self._file = self.path.open("wb", buffering=0)
        except OSError as exc:
            raise layout.fail(self.path, f"cannot create it ({exc})") from exc
        self._write_all(layout.header(chunk_ticks))

    def keyed(self, key: int) -> np.ndarray:
        """Keyed column ``key`` of the chunk being filled (NaN where no value was put)."""
        column = self._keyed.get(key)
        if column is None:
            column = self._keyed[key] = np.full(len(self.ticks), math.nan, dtype=_KEYED)
        return column

    def commit(self, tick: int) -> None:
        """Row :attr:`n` is whole: it is tick ``tick``."""
        self.ticks[self.n] = tick
        self.n += 1
        if self.n == len(self.ticks):
            self._write_chunk()

    def __len__(self) -> int:
        """Rows committed so far (on disk and in the chunk being filled)."""
        return self.ticks_written + self.n

    def _chunk_bytes(self, n: int) -> bytes:
        ids = sorted(self._keyed)
        payload = [self.ticks[:n].tobytes()]
        payload += [self.blocks[key][:n].tobytes() for key in self.layout.keys]
        payload += [self._keyed[j][:n].tobytes() for j in ids]
        crc = 0
        for part in payload:
            crc = zlib.crc32(part, crc)
        head = _CHUNK_HEAD.pack(self.layout.chunk_magic, n, len(ids), crc)
        return head + np.asarray(ids, dtype=_ID).tobytes() + b"".join(payload)

    def _write_chunk(self) -> None:
        n, data = self.n, self._chunk_bytes(self.n)
        # no call between these three stores, so no signal handler runs between them: a stop
        # (KeyboardInterrupt) from here on leaves the chunk in _torn, which close rewrites
        self._torn = (self._file.tell(), data)
        self.n = 0
        self.ticks_written += n
        self._write_all(data)
        self._torn = None
        for column in self._keyed.values():
            column.fill(math.nan)

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[self._file.write(view) :]

    def close(self) -> None:
        """Write the rows still held (a partial chunk) and close the file; idempotent. A chunk
        whose write a stop cut short is written again from its start."""
        if self._file.closed:
            return
        if self._torn is not None:
            start, data = self._torn
            self._file.seek(start)
            self._file.truncate()
            self._write_all(data)
            self._torn = None
        if self.n:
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
class ChunkBatch:
    """Consecutive rows of a spool: ``values[key]`` and ``keyed[id]`` align with ``ticks``."""

    ticks: np.ndarray
    values: dict[str, np.ndarray]
    """Column name → its rows (n values, or n × width)."""
    keyed: dict[int, np.ndarray]
    """Id → its values, for every keyed column present in this batch (NaN where absent)."""


def read_chunks(
    path: str | Path, layout: SpoolLayout, batch_ticks: int | None = None, keys: Sequence[str] | None = None
) -> Iterator[ChunkBatch]:
    """The spool's rows in order, in batches of whole chunks of at least ``batch_ticks``
    rows (default :data:`BATCH_TICKS`; the last batch may be shorter), so a reader's memory
    is bounded by the batch, not the run. ``keys``: the columns to join (default: all; every
    chunk is read and checked anyway). Raises ``layout.error`` naming the file and the byte
    offset of what is wrong, before reading more than the file holds."""
    path = Path(path)
    batch_ticks = BATCH_TICKS if batch_ticks is None else batch_ticks
    keys = layout.keys if keys is None else tuple(keys)
    try:
        f = path.open("rb")
    except OSError as exc:
        raise layout.fail(path, f"cannot read it ({exc})") from exc
    with f:
        reader = _Reader(f, path, layout)
        pending: list[tuple[np.ndarray, dict, dict]] = []
        rows = 0
        for chunk in reader.chunks(keys):
            pending.append(chunk)
            rows += len(chunk[0])
            if rows >= batch_ticks:
                yield _join(pending, keys)
                pending, rows = [], 0
        if pending:
            yield _join(pending, keys)


class _Reader:
    """Checks a spool's header, then its chunks one at a time against the layout."""

    def __init__(self, f, path: Path, layout: SpoolLayout) -> None:
        self.f, self.path, self.layout = f, path, layout
        self.size = os.fstat(f.fileno()).st_size
        self.chunk_ticks = self._header()

    def _fail(self, message: str) -> SpoolError:
        return self.layout.fail(self.path, message)

    def _header(self) -> int:
        """Checks the header; returns the spool's rows per chunk."""
        magic = self.layout.magic
        head = self.f.read(len(magic) + _U32.size)
        if len(head) < len(magic) + _U32.size or head[: len(magic)] != magic:
            raise self._fail(f"expected it to start with {magic!r}, found {head[:8]!r}")
        (size,) = _U32.unpack(head[len(magic) :])
        text = self.f.read(min(size, MAX_HEADER_BYTES))
        try:
            header = json.loads(text.decode())
            keys = tuple(header["keys"])
            layout = header.get("layout", [["<f8", []]] * len(keys))
            found = (header["format"], keys, [[d, list(s)] for d, s in layout])
            chunk_ticks = int(header["chunk_ticks"])
        except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            raise self._fail(f"expected a JSON header of {size} bytes, found {text[:60]!r} ({exc})") from exc
        self._check_layout(found)
        if not 0 < chunk_ticks <= MAX_CHUNK_TICKS:
            raise self._fail(
                f"expected 1 … {MAX_CHUNK_TICKS} ticks per chunk, found {chunk_ticks} (corrupt header)"
            )
        return chunk_ticks

    def _check_layout(self, found: tuple) -> None:
        keys = self.layout.keys
        expected = (FORMAT, keys, [c.header() for c in self.layout.columns])
        if found[:2] != expected[:2]:
            raise self._fail(
                f"expected format {FORMAT} with columns {list(keys)}, "
                f"found format {found[0]} with columns {list(found[1])}"
            )
        if found[2] != expected[2]:
            raise self._fail(f"expected columns of [dtype, shape] {expected[2]}, found {found[2]}")

    def _exact(self, size: int, what: str, offset: int) -> bytes:
        left = self.size - self.f.tell()
        data = self.f.read(size) if size <= left else b""
        if len(data) != size:
            raise self._fail(
                f"truncated at byte {offset}: expected {size} bytes of {what}, found {min(left, size)}"
            )
        return data

    def chunks(self, keys: tuple[str, ...]):
        """(ticks, {key: rows}, {id: values}) of each chunk, checked against its CRC."""
        while True:
            offset = self.f.tell()
            head = self.f.read(_CHUNK_HEAD.size)
            if not head:
                return
            if len(head) < _CHUNK_HEAD.size:
                raise self._fail(
                    f"truncated at byte {offset}: expected {_CHUNK_HEAD.size} bytes of a chunk header, "
                    f"found {len(head)}"
                )
            yield self._chunk(offset, *_CHUNK_HEAD.unpack(head), keys)

    def _chunk(self, offset: int, magic: bytes, n: int, m: int, crc: int, keys: tuple[str, ...]):
        layout = self.layout
        if magic != layout.chunk_magic:
            raise self._fail(f"expected a chunk ({layout.chunk_magic!r}) at byte {offset}, found {magic!r}")
        if not (0 < n <= self.chunk_ticks and 0 <= m <= layout.max_keyed):
            raise self._fail(
                f"chunk at byte {offset}: expected 1 … {self.chunk_ticks} ticks and 0 … {layout.max_keyed} "
                f"{layout.keyed_name}, found {n} and {m} (corrupt header)"
            )
        ids = np.frombuffer(self._exact(m * _ID.itemsize, f"{layout.keyed_name} ids", offset), dtype=_ID)
        row_bytes = _TICK.itemsize + sum(c.row_bytes for c in layout.columns) + m * _KEYED.itemsize
        payload = self._exact(n * row_bytes, f"a chunk of {n} ticks", offset)
        if zlib.crc32(payload) != crc:
            raise self._fail(
                f"chunk at byte {offset}: expected CRC-32 {crc:08x}, found {zlib.crc32(payload):08x} (corrupt)"
            )
        return _split(payload, layout, n, ids, keys)


def _split(payload: bytes, layout: SpoolLayout, n: int, ids: np.ndarray, keys: tuple[str, ...]):
    ticks = np.frombuffer(payload, dtype=_TICK, count=n)
    at, values = n * _TICK.itemsize, {}
    for c in layout.columns:
        if c.name in keys:
            count = n * (1 if c.width is None else c.width)
            values[c.name] = np.frombuffer(payload, dtype=c.dtype, count=count, offset=at).reshape(
                n, *c.shape
            )
        at += n * c.row_bytes
    keyed = np.frombuffer(payload, dtype=_KEYED, offset=at).reshape(len(ids), n)
    return ticks, values, {int(j): keyed[k] for k, j in enumerate(ids)}


def _join(chunks, keys: Sequence[str]) -> ChunkBatch:
    ticks = np.concatenate([t for t, _, _ in chunks])
    values = {key: np.concatenate([v[key] for _, v, _ in chunks]) for key in keys}
    ids = sorted({j for _, _, keyed in chunks for j in keyed})
    keyed = {}
    for j in ids:
        parts = [k[j] if j in k else np.full(len(t), math.nan) for t, _, k in chunks]
        keyed[j] = np.concatenate(parts)
    return ChunkBatch(ticks, values, keyed)
