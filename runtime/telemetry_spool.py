"""A node's per-tick telemetry, spooled to disk in fixed-size chunks while it runs.

A node holds one chunk in RAM (:data:`CHUNK_TICKS` ticks in preallocated numpy blocks,
≈ 90 KiB with three neighbours) and appends it to the spool file when full, so its memory
is flat in run length; an hour at 1 kHz is ≈ 317 MB on disk instead of in the resident set.
At exit :func:`read_spool` gives the spool back in bounded batches for the recording. No
rerun in the tick loop: a chunk is written with plain ``write`` calls.

The file is a :mod:`dcmg.runtime.chunk_spool` spool (magic ``b"DCMGTLM1"``, chunks
``b"TLMC"``): one float64 scalar column per row key in header order, and one keyed column
per neighbour id: its age of its last value [s], NaN on a tick it was not reported (and on
every tick before it was first heard).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.runtime.chunk_spool import (
    CHUNK_TICKS,
    ChunkSpool,
    SpoolColumn,
    SpoolError,
    SpoolLayout,
    read_chunks,
)
from dcmg.runtime.chunk_spool import set_aside as set_aside

MAX_NEIGHBOURS = 64
"""Most neighbour-age columns a chunk may hold (the DBC has 16 DGs): a bound for a corrupt header."""
BATCH_TICKS = 65536
"""Ticks :func:`read_spool` joins into one batch (≈ 6 MiB with three neighbours)."""
AGES_KEY = "neighbour_ages_s"
"""The row key of the neighbour id → age [s] mapping."""


class TelemetrySpoolError(SpoolError):
    """A telemetry spool file is truncated, corrupt, or written for other columns."""


def layout(keys: Sequence[str]) -> SpoolLayout:
    """A node's spool: float64 ``keys``, neighbour ages keyed by the neighbour's id."""
    return SpoolLayout(
        what="telemetry spool",
        magic=b"DCMGTLM1",
        chunk_magic=b"TLMC",
        columns=tuple(SpoolColumn(key) for key in keys),
        error=TelemetrySpoolError,
        max_keyed=MAX_NEIGHBOURS,
        keyed_name="neighbours",
    )


class TelemetrySpool:
    """The node's telemetry sink (``Telemetry``: called with ``(tick, row)`` once a tick).

    ``keys``: the row's numeric entries, each stored as float64; ``row[AGES_KEY]`` maps
    neighbour id → age [s]. Call :meth:`close` at exit: it writes the last, partial chunk.
    A spool already at ``path`` (an earlier process's that died before its exit converted
    it, as a restarted node finds it) is not overwritten: it is renamed ``NAME.spool.K``
    and named in ``kept``.
    """

    def __init__(self, path: str | Path, keys: Sequence[str], chunk_ticks: int = CHUNK_TICKS) -> None:
        self.keys = tuple(keys)
        self._spool = ChunkSpool(path, layout(self.keys), chunk_ticks)
        self.path, self.kept = self._spool.path, self._spool.kept
        self._blocks = [self._spool.blocks[key] for key in self.keys]

    @property
    def ticks_written(self) -> int:
        """Ticks appended to the file so far."""
        return self._spool.ticks_written

    def __call__(self, tick: int, row: dict) -> None:
        spool = self._spool
        n = spool.n
        for block, key in zip(self._blocks, self.keys, strict=True):
            block[n] = row[key]
        for j, age in row[AGES_KEY].items():
            spool.keyed(j)[n] = age
        spool.commit(tick)

    def close(self) -> None:
        """Write the ticks still held (a partial chunk) and close the file; idempotent."""
        self._spool.close()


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
    batch_ticks = BATCH_TICKS if batch_ticks is None else batch_ticks
    for batch in read_chunks(path, layout(keys), batch_ticks):
        yield SpoolBatch(batch.ticks, batch.values, batch.keyed)
