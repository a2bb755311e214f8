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

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID = "dcmg-hil"


class ProcessRecorder:
    """One process's recording stream, saved to ``path``."""

    def __init__(self, path: str | Path, recording_id: str, period_s: float) -> None:
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.stream.save(str(path))
        self.period_s = period_s

    def _indexes(self, ticks: np.ndarray):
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
        rr.send_columns(
            entity,
            indexes=self._indexes(ticks[keep]),
            columns=rr.Scalars.columns(scalars=values[keep]),
            recording=self.stream,
        )

    def texts(self, entity: str, ticks: np.ndarray, texts: Sequence[str]) -> None:
        if len(texts) == 0:
            return
        rr.send_columns(
            entity,
            indexes=self._indexes(np.asarray(ticks, dtype=np.int64)),
            columns=rr.TextLog.columns(text=list(texts)),
            recording=self.stream,
        )

    def static(self, entity: str, archetype) -> None:
        rr.log(entity, archetype, static=True, recording=self.stream)

    def close(self) -> None:
        self.stream.flush()


def record_topology(
    rec: ProcessRecorder,
    names: Sequence[str],
    positions,
    lines: Iterable[tuple[int, int]],
    links: Iterable[tuple[int, int]],
) -> None:
    """Physical (lines) and communication (links, directed) graphs as rerun graphs."""
    pos = np.asarray(positions, dtype=float) * 300.0
    for entity, edges, kind in (
        ("/topology/physical", lines, "undirected"),
        ("/topology/communication", links, "directed"),
    ):
        rec.static(entity, rr.GraphNodes(list(names), positions=pos, labels=list(names), show_labels=True))
        pairs = [(names[a], names[b]) for a, b in edges]
        if pairs:
            rec.static(entity, rr.GraphEdges(pairs, graph_type=kind))


BLUEPRINT_ORIGINS = (
    ("/voltage", "PCC voltages [V]"),
    ("/per_unit", "per-unit converter currents"),
    ("/applied", "applied VSC voltage [V]"),
    ("/node", "node internals"),
    ("/bus", "bus load"),
    ("/topology/physical", "physical topology"),
    ("/topology/communication", "communication topology"),
)


def blueprint() -> rrb.Blueprint:
    """Time series of voltages, per-unit currents and commands (with the VSC limits), node
    internals and bus load, next to the two topology graphs."""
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

    streams = [RrdReader(str(p)).stream() for p in parts if p.exists()]
    LazyChunkStream.merge(*streams).write_rrd(
        str(out), application_id=APPLICATION_ID, recording_id=recording_id
    )
    bp_path = out.with_suffix(".rbl")
    blueprint().save(APPLICATION_ID, str(bp_path))


def entity_rows(path: Path) -> dict[str, int]:
    """Entity path → number of rows, read back with rerun's own reader."""
    from rerun.chunk import RrdReader

    rows = {}
    for line in RrdReader(str(path)).store().summary().splitlines():
        parts = line.split()
        if parts and parts[0].startswith("/") and parts[1].startswith("rows="):
            rows[parts[0]] = int(parts[1].removeprefix("rows="))
    return rows
