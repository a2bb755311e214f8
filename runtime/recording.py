"""rerun traces of a run: one stream per process, merged into one ``run.rrd``.

Every process (plant, each node, the launcher's bus statistics) records through its own
explicit ``rr.RecordingStream`` with the run's shared application and recording id, at the
edge of the process — never inside a control law — and sends its traces column-wise at
the end of the run (row-by-row logging is far too slow at 1 kHz). The launcher merges the
per-process files and adds a blueprint.

Entity paths (grouped so a blueprint can pick them up):

    /voltage/dg{i}  /per_unit/dg{i}  /current/dg{i}  /command/dg{i}  /applied/dg{i}
    /limits/vsc_min  /limits/vsc_max  /line_current/line{k}  /events
    /node/dg{i}/integrator  u_L  u_G  u_unlimited  saturated  state  rejected  neighbour_age/dg{j}
    /bus/{channel}/frames_per_s  /bus/{channel}/load  /bus/{channel}/load_by_message/{name}
    /topology/physical  /topology/communication
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dcmg.contract.gainfile import GainSet
from dcmg.physics.grid import Grid

if TYPE_CHECKING:
    from dcmg.runtime.run_result import RunResult

APPLICATION_ID = "dcmg-hil"
# rerun is imported where it is used: a node, the hub and `dcmg --help` never need it.


class ProcessRecorder:
    """One process's recording stream, saved to ``path``."""

    def __init__(self, path: str | Path, recording_id: str, period_s: float) -> None:
        import rerun as rr

        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.stream.save(str(path))
        self.period_s = period_s

    def _indexes(self, ticks: np.ndarray):
        import rerun as rr

        return [
            rr.TimeColumn("tick", sequence=ticks),
            rr.TimeColumn("sim_time", duration=ticks * self.period_s),
        ]

    def scalars(self, entity: str, ticks: np.ndarray, values: np.ndarray) -> None:
        """A scalar series, sent as one column batch."""
        ticks = np.asarray(ticks, dtype=np.int64)
        values = np.asarray(values, dtype=float)
        keep = np.isfinite(values)
        if not keep.any():
            return
        import rerun as rr

        rr.send_columns(
            entity,
            indexes=self._indexes(ticks[keep]),
            columns=rr.Scalars.columns(scalars=values[keep]),
            recording=self.stream,
        )

    def texts(self, entity: str, ticks: np.ndarray, texts: Sequence[str]) -> None:
        if len(texts) == 0:
            return
        import rerun as rr

        rr.send_columns(
            entity,
            indexes=self._indexes(np.asarray(ticks, dtype=np.int64)),
            columns=rr.TextLog.columns(text=list(texts)),
            recording=self.stream,
        )

    def static(self, entity: str, archetype) -> None:
        import rerun as rr

        rr.log(entity, archetype, static=True, recording=self.stream)

    def close(self) -> None:
        """Flush and finish the file (its footer written), so it can be read back at once."""
        self.stream.flush()
        self.stream.disconnect()


@contextlib.contextmanager
def whole_recording(path: str | Path, recording_id: str, period_s: float) -> Iterator[ProcessRecorder]:
    """A process's recording, written as ``path.partial`` and renamed to ``path`` only when
    the block ends: a failure (a damaged spool) removes the partial file and leaves no
    recording that looks whole."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    rec = ProcessRecorder(partial, recording_id, period_s)
    try:
        yield rec
    except BaseException:
        rec.close()
        partial.unlink(missing_ok=True)
        raise
    rec.close()
    os.replace(partial, path)


def record_topology(
    rec: ProcessRecorder,
    names: Sequence[str],
    positions,
    lines: Iterable[tuple[int, int]],
    links: Iterable[tuple[int, int]],
) -> None:
    """Physical (lines) and communication (links, directed) graphs as rerun graphs."""
    import rerun as rr

    pos = np.asarray(positions, dtype=float) * 300.0
    for entity, edges, kind in (
        ("/topology/physical", lines, "undirected"),
        ("/topology/communication", links, "directed"),
    ):
        rec.static(entity, rr.GraphNodes(list(names), positions=pos, labels=list(names), show_labels=True))
        pairs = [(names[a], names[b]) for a, b in edges]
        if pairs:
            rec.static(entity, rr.GraphEdges(pairs, graph_type=kind))


def communication_links(grid: Grid, gains: Sequence[GainSet]) -> list[tuple[int, int]]:
    """Directed (speaker, listener) DG index pairs: every consensus in-neighbour and every
    sharing-layer neighbour a node's gain file tells it to listen to."""
    links = []
    for g in gains:
        me = grid.index_of(g.node_id)
        for other in (*g.in_neighbours, *g.secondary_neighbours):
            links.append((grid.index_of(other.node_id), me))
    return sorted(set(links))


def record_bus_and_topology(
    path: Path, recording_id: str, result: RunResult, can_log: Path, bitrate_bps: int, windows=None
) -> None:
    """Bus load per 100 ms of simulated time in the CAN log (per bus and per message kind) and
    the two topologies, as the launcher's own recording. ``windows``: the log's
    :func:`~dcmg.runtime.can_log.bus_windows` if already counted (default: counted here)."""
    from dcmg.runtime.can_log import bus_windows
    from dcmg.runtime.progress import step

    if windows is None:
        with step("bus load per 100 ms (simulated) for the recording"):
            windows = bus_windows(can_log, result.control_period_s, bitrate_bps)
    grid = result.grid
    rec = ProcessRecorder(path, recording_id, result.control_period_s)
    names = [d.name for d in grid.dg]
    positions = [d.position or (np.cos(k), np.sin(k)) for k, d in enumerate(grid.dg)]
    lines = [(grid.index_of(ln.from_dg), grid.index_of(ln.to_dg)) for ln in grid.line]
    record_topology(rec, names, positions, lines, communication_links(grid, result.gains))
    for w in windows:
        rec.scalars(f"/bus/{w.label}/frames_per_s", w.ticks, w.frames_per_s)
        rec.scalars(f"/bus/{w.label}/load", w.ticks, w.load)
        for kind, share in w.load_by_message.items():
            rec.scalars(f"/bus/{w.label}/load_by_message/{kind}", w.ticks, share)
    rec.close()


BLUEPRINT_ORIGINS = (
    ("/voltage", "PCC voltages [V]"),
    ("/per_unit", "per-unit converter currents"),
    ("/applied", "applied VSC voltage [V]"),
    ("/node", "node internals"),
    ("/bus", "bus load"),
    ("/topology/physical", "physical topology"),
    ("/topology/communication", "communication topology"),
)


def blueprint():
    """Time series of voltages, per-unit currents and commands (with the VSC limits), node
    internals and bus load, next to the two topology graphs (a ``rerun.blueprint.Blueprint``)."""
    import rerun.blueprint as rrb

    series = [
        rrb.TimeSeriesView(origin="/", contents=["/voltage/**"], name=BLUEPRINT_ORIGINS[0][1]),
        rrb.TimeSeriesView(origin="/per_unit", name=BLUEPRINT_ORIGINS[1][1]),
        rrb.TimeSeriesView(origin="/", contents=["/applied/**", "/limits/**"], name=BLUEPRINT_ORIGINS[2][1]),
        rrb.TimeSeriesView(origin="/node", name=BLUEPRINT_ORIGINS[3][1]),
        rrb.TimeSeriesView(origin="/bus", name=BLUEPRINT_ORIGINS[4][1]),
    ]
    graphs = [
        rrb.GraphView(origin="/topology/physical", name=BLUEPRINT_ORIGINS[5][1]),
        rrb.GraphView(origin="/topology/communication", name=BLUEPRINT_ORIGINS[6][1]),
        rrb.TextLogView(origin="/events", name="scenario events"),
    ]
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*series), rrb.Vertical(*graphs), column_shares=[3, 1]))


def merge(parts: Sequence[Path], out: Path, recording_id: str) -> None:
    """Merge per-process recordings into one file and attach the blueprint."""
    from rerun.chunk import LazyChunkStream, RrdReader

    from dcmg.runtime.progress import step

    with step(f"rerun recording {out.name} from {len(parts)} parts"):
        streams = [RrdReader(str(p)).stream() for p in parts if p.exists()]
        LazyChunkStream.merge(*streams).write_rrd(
            str(out), application_id=APPLICATION_ID, recording_id=recording_id
        )
    bp_path = out.with_suffix(".rbl")
    blueprint().save(APPLICATION_ID, str(bp_path))


def entity_rows(path: Path) -> dict[str, int]:
    """Entity path → number of rows, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for line in RrdReader(str(path)).store().summary().splitlines():
        parts = line.split()
        if parts and parts[0].startswith("/") and parts[1].startswith("rows="):
            rows[parts[0]] = rows.get(parts[0], 0) + int(parts[1].removeprefix("rows="))
    return rows


def _batches(path: Path, entity: str):
    from rerun.chunk import RrdReader

    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path == entity:
            yield chunk.to_record_batch()


def scalar_series(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, values) of one scalar entity of a recording, in tick order (empty if absent)."""
    ticks, values = [], []
    for batch in _batches(path, entity):
        if "Scalars:scalars" not in batch.schema.names:
            continue
        ticks.append(batch.column("tick").to_numpy())
        values.append(batch.column("Scalars:scalars").flatten().to_numpy())
    if not ticks:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    t, v = np.concatenate(ticks), np.concatenate(values)
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def graph_edges(path: Path, entity: str) -> set[tuple[str, str]]:
    """The (first, second) node names of every edge a graph entity of a recording holds."""
    edges: set[tuple[str, str]] = set()
    for batch in _batches(path, entity):
        if "GraphEdges:edges" in batch.schema.names:
            for row in batch.column("GraphEdges:edges").to_pylist():
                edges |= {(e["first"], e["second"]) for e in row or ()}
    return edges
