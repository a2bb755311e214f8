"""The plant's per-tick trace, spooled to disk while it runs, and its exit outputs made from
the spool a batch at a time, so the plant's memory is flat in run length.

While it runs the plant holds one chunk of :data:`~dcmg.runtime.chunk_spool.CHUNK_TICKS`
ticks (≈ 240 KiB with 4 DGs and 4 lines) and appends it to ``plant_trace.spool`` in the run
folder (a :mod:`dcmg.runtime.chunk_spool` spool, magic ``b"DCMGPLT1"``, chunks ``b"PLTC"``):
per tick V, I, line currents, command and applied voltage (float64), the saturation flags,
and the latency of the command of each DG that arrived in the tick's window, on time and
late (float64, NaN where none): 236 B a tick, 850 MB an hour at 1 kHz on disk. At exit
:func:`write_npz` writes ``plant_trace.npz`` as ``np.savez`` wrote it from the old in-RAM
columns (same members, order, dtypes and bytes), an array at a time and each from the
spool in batches; :func:`latency_percentiles_s` gives the exact p50, p99 and max of every
command's latency (:mod:`dcmg.runtime.order_statistics`).
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dcmg.atomic import open_atomic
from dcmg.runtime import chunk_spool, order_statistics
from dcmg.runtime.chunk_spool import (
    CHUNK_TICKS,
    ChunkSpool,
    SpoolColumn,
    SpoolError,
    SpoolLayout,
    read_chunks,
)

SPOOL_NAME = "plant_trace.spool"
"""The spool's file name in the run folder (beside plant.json)."""
ARRAYS = ("V_V", "I_t_A", "I_line_A", "command_V", "applied_V", "saturated")
"""The per-tick arrays of plant_trace.npz, in its order (after t_s; events last)."""
LATENCIES = ("latency_on_time_s", "latency_late_s")
"""Per tick and DG: the latency of its command for this tick, and of its late command for
the previous tick that arrived in this tick's window [s, wall clock]; NaN where none."""


class PlantSpoolError(SpoolError):
    """The plant's trace spool is missing, truncated, corrupt, or for another grid."""


def layout(n_dg: int, n_line: int) -> SpoolLayout:
    """The plant's spool for ``n_dg`` DGs and ``n_line`` lines."""
    width = {"I_line_A": n_line}
    columns = [
        SpoolColumn(name, "|b1" if name == "saturated" else "<f8", width.get(name, n_dg)) for name in ARRAYS
    ]
    columns += [SpoolColumn(name, "<f8", n_dg) for name in LATENCIES]
    return SpoolLayout("plant trace spool", b"DCMGPLT1", b"PLTC", tuple(columns), PlantSpoolError)


class PlantTrace:
    """The trace while the plant runs: :meth:`put` the tick's quantities as they are known,
    then :meth:`commit` the tick. Only whole ticks reach the spool, so a stop mid-tick leaves
    a trace that ends at the last whole tick. ``kept``: an earlier plant's spool found at
    ``path`` and set aside (``NAME.K``)."""

    def __init__(self, path: str | Path, n_dg: int, n_line: int, chunk_ticks: int = CHUNK_TICKS) -> None:
        self.layout = layout(n_dg, n_line)
        self._spool = ChunkSpool(path, self.layout, chunk_ticks)
        self.path, self.kept = self._spool.path, self._spool.kept
        self._blocks = self._spool.blocks

    def put(self, name: str, values) -> None:
        """The tick's ``name`` (one of :data:`ARRAYS` or :data:`LATENCIES`)."""
        self._blocks[name][self._spool.n] = values

    def commit(self, tick: int) -> None:
        """Every quantity of tick ``tick`` is in: it is whole."""
        self._spool.commit(tick)

    def last(self, name: str) -> np.ndarray:
        """``name`` of the last whole tick (a copy)."""
        if not len(self._spool):
            raise IndexError(f"plant trace {self.path}: no whole tick yet")
        return self._blocks[name][(self._spool.n - 1) % len(self._spool.ticks)].copy()

    def __len__(self) -> int:
        """Whole ticks so far."""
        return len(self._spool)

    def close(self) -> None:
        """Write the ticks still held and close the spool; idempotent."""
        self._spool.close()


def _member(
    zf: zipfile.ZipFile, name: str, dtype: np.dtype, shape: tuple, batches: Iterator[np.ndarray]
) -> int:
    """One ``.npy`` member as ``np.savez`` writes it, its rows from ``batches``; returns the rows."""
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    rows = 0
    with zf.open(f"{name}.npy", "w", force_zip64=True) as fid:
        np.lib.format.write_array_header_1_0(fid, header)
        for batch in batches:
            fid.write(np.ascontiguousarray(batch, dtype=dtype).tobytes())
            rows += len(batch)
    return rows


def write_npz(
    path: Path, spool: Path, spool_layout: SpoolLayout, ticks: int, period_s: float, events
) -> None:
    """``plant_trace.npz`` of the spool's ``ticks`` ticks (checked): t_s [s], the
    :data:`ARRAYS` and the events ((tick, event index) pairs), each member written from the
    spool in batches; the file appears whole (atomically) or not at all."""
    columns = {c.name: c for c in spool_layout.columns}
    with open_atomic(path) as f, zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED) as zf:
        step = chunk_spool.BATCH_TICKS
        t_s = (np.arange(k, min(k + step, ticks)) * period_s for k in range(0, ticks, step))
        _member(zf, "t_s", np.dtype(float), (ticks,), t_s)
        for name in ARRAYS:
            c = columns[name]
            shape = (ticks, *c.shape) if ticks else (0,)
            batches = (b.values[name] for b in read_chunks(spool, spool_layout, keys=(name,)))
            rows = _member(zf, name, np.dtype(c.dtype), shape, batches)
            if rows != ticks:
                raise spool_layout.fail(spool, f"expected {ticks} whole ticks, found {rows}")
        ev = np.array(events, dtype=int).reshape(-1, 2)
        _member(zf, "events", ev.dtype, ev.shape, iter([ev]))


def _latencies(spool: Path, spool_layout: SpoolLayout) -> Iterator[np.ndarray]:
    for batch in read_chunks(spool, spool_layout, keys=LATENCIES):
        values = np.concatenate([batch.values[name].ravel() for name in LATENCIES])
        yield values[~np.isnan(values)]


def latency_percentiles_s(spool: Path, spool_layout: SpoolLayout) -> dict[str, float]:
    """p50, p99 and max of every command's latency in the spool [s] (NaN without commands),
    exactly as ``np.percentile`` of all of them, a batch in memory at a time."""
    p50, p99, top = order_statistics.percentiles(lambda: _latencies(spool, spool_layout), (50, 99, 100))
    return {"p50": p50, "p99": p99, "max": top}
