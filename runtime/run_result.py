"""What a virtual-microgrid run produced, read from its run folder into one frozen result.

Every process reports as data, never as log text: the plant writes ``plant_trace.npz`` and
``plant.json``, each node ``node<N>.report.json`` (state, faults, counters, gain version)
and its rerun recording (its integrator among its internals), the loopback hub
``hub.json``; the launcher's candump log gives the bus statistics. What a process did not
report is named in :attr:`RunResult.missing`, never filled in.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dcmg.contract.gainfile import GainSet
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid
from dcmg.physics.scenario import Scenario
from dcmg.runtime.can_log import BusStatistics, bus_statistics
from dcmg.runtime.supervision import SupervisionReport
from dcmg.runtime.tick_counter import TICK_FILE


class RunFolderError(DcmgError, ValueError):
    """A run folder lacks the plant's results or holds a malformed report."""


@dataclass(frozen=True)
class RunFolder:
    """Where each process of a run writes what it reports."""

    path: Path

    @property
    def plant_trace(self) -> Path:
        return self.path / "plant_trace.npz"

    @property
    def plant_report(self) -> Path:
        return self.path / "plant.json"

    @property
    def can_log(self) -> Path:
        return self.path / "can.log"

    @property
    def secret(self) -> Path:
        """The run's own installation secret (mode 0600), made fresh for every run."""
        return self.path / "secret"

    @property
    def supervision(self) -> Path:
        """The launcher's account: deaths, restarts, executed faults, an interruption."""
        return self.path / "supervision.json"

    @property
    def fault_rules(self) -> Path:
        """The bus fault rules the loopback hub applies (when the scenario has any)."""
        return self.path / "faults.json"

    @property
    def tick_counter(self) -> Path:
        """The plant's current tick (:mod:`dcmg.runtime.tick_counter`), read by the launcher."""
        return self.path / TICK_FILE

    @property
    def hub_stats(self) -> Path:
        return self.path / "hub.json"

    @property
    def capture_dir(self) -> Path:
        """Where the loopback hub writes each bus's frames while the run lasts (turned into
        ``can.log`` when the hub has stopped, then removed)."""
        return self.path / "capture"

    @property
    def run_rrd(self) -> Path:
        """The merged recording of every process; its blueprint is ``run.rbl`` beside it."""
        return self.path / "run.rrd"

    @property
    def rrd_parts(self) -> Path:
        return self.path / "rrd_parts"

    def node_report(self, node_id: int) -> Path:
        return self.path / f"node{node_id}.report.json"

    def node_rrd(self, node_id: int) -> Path:
        return self.rrd_parts / f"node{node_id}.rrd"


@dataclass(frozen=True)
class PlantReport:
    ticks: int
    wall_s: float
    """Wall time of the tick loop [s]."""
    missed_commands: int
    late_commands: int
    duplicate_commands: int = 0
    skipped_ticks: int = 0
    """Real time: ticks the plant skipped (their slot had passed)."""
    command_latency_s: Mapping[str, float] | None = None
    """p50, p99, max from a tick's measurements to each command [s, wall clock]."""
    interrupted: bool = False
    """The plant was stopped (SIGTERM/SIGINT) before the scenario's end."""
    missed_by_node: Mapping[int, int] = field(default_factory=dict)
    absences: tuple[tuple[int, int, int | None], ...] = ()
    """(node id, from tick, to tick or None): spans in which the plant did not wait for it."""
    loop_cpu_s: float | None = None
    """The plant process's CPU time during the tick loop [s] (None: not reported)."""
    scheduling: str = ""
    """The OS's scheduling policy of the plant's tick loop (``"SCHED_FIFO 10"``; "": not reported)."""

    @property
    def deadline_misses(self) -> int:
        """Commands that did not reach the plant within their tick: missed and late."""
        return self.missed_commands + self.late_commands


@dataclass(frozen=True)
class NodeReport:
    """A node's own account at exit (``dcmg node --report``)."""

    node_id: int
    state: str
    faults: tuple[str, ...]
    counters: Mapping[str, int]
    gain_version: int
    cpu_s: float | None = None
    """The node process's CPU time while it served the buses [s] (None: not reported)."""

    @property
    def rejected_frames(self) -> int:
        """Frames the node refused (every ``*rejected*`` counter)."""
        return sum(v for k, v in self.counters.items() if "rejected" in k)


@dataclass(frozen=True)
class HubChannel:
    """What the loopback hub forwarded and dropped on one channel."""

    label: str
    frames: int
    dropped: int
    faults: tuple[Mapping[str, object], ...] = ()
    """Per fault rule: label, kind, frames matched and acted on."""
    cpu_s: float | None = None
    """CPU time of the hub thread that served this channel [s] (None: not reported)."""


@dataclass(frozen=True)
class RunTraces:
    """Per tick k (rows) and DG / line (columns), as the plant and the nodes recorded them."""

    t_s: np.ndarray
    V_V: np.ndarray
    I_t_A: np.ndarray
    I_line_A: np.ndarray
    command_V: np.ndarray
    applied_V: np.ndarray
    saturated: np.ndarray
    integrator_Vs: np.ndarray
    """From each node's recording; a column of NaN where a node's recording is missing."""
    per_unit: np.ndarray
    event_ticks: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class RunResult:
    run_dir: Path
    grid: Grid
    scenario: Scenario
    gains: tuple[GainSet, ...]
    control_period_s: float
    traces: RunTraces
    plant: PlantReport
    nodes: tuple[NodeReport, ...]
    """The reports that were written, in node order."""
    hub: tuple[HubChannel, ...] | None
    """None when the run used no loopback hub."""
    buses: tuple[BusStatistics, ...]
    missing: tuple[str, ...]
    """One line per thing a process did not report (a node report, a recording, …)."""
    supervision: SupervisionReport | None = None
    """What the launcher did (deaths, restarts, faults); None outside ``dcmg up``."""


@dataclass(frozen=True)
class Tolerances:
    """What a run may leave and still pass."""

    max_missed_share: float = 0.01
    """Commands missed, as a share of ticks × nodes."""
    fault_at_end: bool = False
    """Whether a node may end in Fault."""


def tolerance_violations(result: RunResult, tol: Tolerances = Tolerances()) -> tuple[str, ...]:
    """Where the run left its tolerances (empty: it held them)."""
    out = []
    expected = result.plant.ticks * result.grid.n_dg
    missed = result.plant.missed_commands
    if expected and missed > tol.max_missed_share * expected:
        out.append(
            f"{missed} of {expected} commands missed ({100 * missed / expected:.2f} %); "
            f"expected at most {100 * tol.max_missed_share:g} %"
        )
    if not tol.fault_at_end:
        out += [
            f"node {n.node_id} ended in {n.state} [{' '.join(n.faults)}]"
            for n in result.nodes
            if n.state == "Fault"
        ]
    sup = result.supervision
    if sup is not None:
        out += [f"{g} died and was not restarted" for g in sup.gone]
        out += [f"interrupted by {sup.interrupted}"] if sup.interrupted else []
    return tuple(out)


def read_plant_report(folder: RunFolder) -> PlantReport:
    try:
        data = json.loads(folder.plant_report.read_text(encoding="utf-8"))
        return PlantReport(
            ticks=int(data["ticks"]),
            wall_s=float(data["wall_s"]),
            missed_commands=int(data["missed_commands"]),
            late_commands=int(data["late_commands"]),
            duplicate_commands=int(data.get("duplicate_commands", 0)),
            skipped_ticks=int(data.get("skipped_ticks", 0)),
            command_latency_s={
                str(k): float(v) for k, v in dict(data.get("command_latency_s") or {}).items()
            },
            interrupted=bool(data.get("interrupted", False)),
            missed_by_node={int(k): int(v) for k, v in dict(data.get("missed_by_node", {})).items()},
            absences=tuple(
                (int(i), int(a), None if b is None else int(b)) for i, a, b in data.get("absences", [])
            ),
            loop_cpu_s=None if data.get("loop_cpu_s") is None else float(data["loop_cpu_s"]),
            scheduling=str(data.get("scheduling", "")),
        )
    except FileNotFoundError as exc:
        raise RunFolderError(f"run folder {folder.path}: the plant wrote no plant.json") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise RunFolderError(
            f"{folder.plant_report}: expected ticks, wall_s, missed_commands, late_commands; found {exc!r}"
        ) from exc


def read_node_report(path: Path, node_id: int) -> NodeReport:
    """One node's report; raises :class:`RunFolderError` if missing or malformed."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise RunFolderError(f"node {node_id} wrote no report ({path.name})") from exc
    except ValueError as exc:
        raise RunFolderError(f"node {node_id}'s report {path.name} is not JSON: {exc}") from exc
    try:
        report = NodeReport(
            node_id=int(data["node_id"]),
            state=str(data["state"]),
            faults=tuple(str(f) for f in data["faults"]),
            counters={str(k): int(v) for k, v in dict(data["counters"]).items()},
            gain_version=int(data["gain_version"]),
            cpu_s=None if data.get("cpu_s") is None else float(data["cpu_s"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise RunFolderError(
            f"node {node_id}'s report {path.name}: expected node_id, state, faults, counters, "
            f"gain_version; found {sorted(data) if isinstance(data, dict) else type(data).__name__}"
        ) from exc
    if report.node_id != node_id:
        raise RunFolderError(
            f"{path.name}: expected the report of node {node_id}, found node {report.node_id}"
        )
    return report


def read_hub_stats(path: Path) -> tuple[HubChannel, ...]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return tuple(
            HubChannel(
                label=str(c["label"]),
                frames=int(c["frames"]),
                dropped=int(c["dropped"]),
                faults=tuple(dict(f) for f in c.get("faults", [])),
                cpu_s=None if c.get("cpu_s") is None else float(c["cpu_s"]),
            )
            for c in data["channels"]
        )
    except FileNotFoundError as exc:
        raise RunFolderError(f"the loopback hub wrote no statistics ({path.name})") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise RunFolderError(f"{path.name}: expected channels with label, frames, dropped; {exc!r}") from exc


def read_traces(
    folder: RunFolder, gains: tuple[GainSet, ...], recorded: bool = True
) -> tuple[RunTraces, tuple[str, ...]]:
    """The plant's trace with the integrator column of each node's recording (NaN where a
    node recorded nothing; a node whose recording is short is named, unless the run was
    made without recordings: ``recorded`` False)."""
    from dcmg.runtime.recording import scalar_series

    try:
        data = np.load(folder.plant_trace)
    except FileNotFoundError as exc:
        raise RunFolderError(f"run folder {folder.path}: the plant wrote no plant_trace.npz") from exc
    V, I = data["V_V"], data["I_t_A"]
    K = V.shape[0]
    integrator = np.full_like(V, np.nan)
    missing = []
    for col, g in enumerate(gains):
        path = folder.node_rrd(g.node_id)
        if path.exists():
            ticks, values = scalar_series(path, f"/node/dg{g.node_id}/integrator")
            keep = (ticks >= 0) & (ticks < K)
            integrator[ticks[keep], col] = values[keep]
        if recorded and not np.isfinite(integrator[:, col]).all():
            missing.append(
                f"node {g.node_id}'s integrator trace: {int(np.isfinite(integrator[:, col]).sum())} of {K} ticks recorded"
            )
    Pn = np.array([g.operating_point.rated_current_A for g in gains])
    traces = RunTraces(
        t_s=data["t_s"],
        V_V=V,
        I_t_A=I,
        I_line_A=data["I_line_A"],
        command_V=data["command_V"],
        applied_V=data["applied_V"],
        saturated=data["saturated"],
        integrator_Vs=integrator,
        per_unit=I / Pn,
        event_ticks=tuple((int(k), int(e)) for k, e in data["events"]),
    )
    return traces, tuple(missing)


def read_run(
    folder: RunFolder,
    *,
    grid: Grid,
    scenario: Scenario,
    gains: tuple[GainSet, ...],
    control_period_s: float,
    roles: Mapping[str, str],
    bitrate_bps: int,
    hub: bool,
    recorded: bool = True,
) -> RunResult:
    """Everything the run's processes reported, from ``folder``.

    ``roles`` maps each bus label of the CAN log to its role; ``hub`` says whether a loopback
    hub ran (and so should have written its statistics); ``recorded`` whether the processes
    wrote rerun recordings (``dcmg up --no-recording``: no integrator traces to miss).
    """
    plant = read_plant_report(folder)
    traces, missing = read_traces(folder, gains, recorded)
    nodes, lost = [], list(missing)
    for g in gains:
        try:
            nodes.append(read_node_report(folder.node_report(g.node_id), g.node_id))
        except RunFolderError as exc:
            lost.append(str(exc))
    hub_stats = None
    if hub:
        try:
            hub_stats = read_hub_stats(folder.hub_stats)
        except RunFolderError as exc:
            lost.append(str(exc))
    buses = bus_statistics(folder.can_log, roles, plant.ticks * control_period_s, bitrate_bps)
    supervision = None
    if folder.supervision.exists():
        try:
            supervision = SupervisionReport.from_dict(
                json.loads(folder.supervision.read_text(encoding="utf-8"))
            )
        except (ValueError, KeyError, TypeError) as exc:
            lost.append(f"{folder.supervision.name}: expected the launcher's account, found {exc!r}")
    return RunResult(
        run_dir=folder.path,
        grid=grid,
        scenario=scenario,
        gains=gains,
        control_period_s=control_period_s,
        traces=traces,
        plant=plant,
        nodes=tuple(nodes),
        hub=hub_stats,
        buses=buses,
        missing=tuple(lost),
        supervision=supervision,
    )
