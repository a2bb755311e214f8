"""``dcmg up``: bring a virtual microgrid up — hub, plant and one process per DG — run a
scenario over CAN, and write the metrics, a plot and a summary of what the processes
reported (:func:`dcmg.runtime.launcher.run_microgrid` does the running and the reading)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP, SCENARIO_HELP
from dcmg.cli.options import GAINS_HELP, MODE_HELP, MODES, RT_PRIORITY_HELP
from dcmg.dbc import dbc_path
from dcmg.errors import DcmgError
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.can_log import HIL
from dcmg.runtime.launcher import BusSetup, run_microgrid
from dcmg.runtime.run_result import RunFolder, RunResult, Tolerances, tolerance_violations

LOOPBACK = "dcmg-loopback"
#: The most restarts per node ``--restart-nodes`` may ask for.
MAX_RESTARTS = 100


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("up", help="run a virtual microgrid over CAN (plant + one process per DG)")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--gains", required=True, help=GAINS_HELP)
    parser.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    parser.add_argument("--mode", choices=MODES, default="lockstep", help=MODE_HELP)
    parser.add_argument("--time-scale", type=float, default=1.0, help="real time: simulated s per wall s")
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument("--out", default="out/run", help="run folder (default out/run)")
    parser.add_argument(
        "--interface", default=LOOPBACK, help=f"python-can interface (default: {LOOPBACK}, the loopback hub)"
    )
    parser.add_argument("--channel", help="microgrid bus channel, e.g. vcan1 (default: a loopback socket)")
    parser.add_argument(
        "--hil-channel", help="HIL I/O link channel, e.g. vcan0 (default: a second loopback socket)"
    )
    parser.add_argument(
        "--bitrate", type=int, default=500_000, help="nominal bitrate for the bus-load figures [bit/s]"
    )
    parser.add_argument(
        "--restart-nodes",
        type=int,
        default=0,
        metavar="N",
        help="restart a node that dies up to N times (default 0: the run goes on without it)",
    )
    parser.add_argument(
        "--keep-rrd-parts",
        action="store_true",
        help="keep each process's recording in rrd_parts/ after they are merged into run.rrd "
        "(default: removed, run.rrd holds them all)",
    )
    parser.add_argument(
        "--max-missed-pct",
        type=float,
        default=1.0,
        help="tolerance: exit 1 when more than this share of commands was missed [%%] (default 1)",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help=RT_PRIORITY_HELP.replace("the tick loop", "the tick loops"),
    )
    parser.add_argument(
        "--cpu-latency-us",
        type=int,
        metavar="US",
        help="hold the kernel's CPU latency QoS request at US µs while the run goes (idle CPUs then "
        "poll instead of sleeping, so a wake-up is not late by an idle state's exit; needs root "
        "or write access to /dev/cpu_dma_latency; refused without it). Default: 0 in real time "
        "where the OS takes it, none in lockstep",
    )
    parser.add_argument(
        "--no-cpu-latency-request",
        action="store_true",
        help="hold no CPU latency request (not even real time's default)",
    )
    parser.add_argument("--viewer", action="store_true", help="open the rerun viewer on the run's recording")
    parser.add_argument(
        "--no-recording",
        action="store_true",
        help="write no rerun recording (run.rrd): no process imports rerun, and the run ends "
        "sooner on a small or emulated host (metrics, summary and CAN logs are written as usual)",
    )
    parser.add_argument(
        "--no-plot", action="store_true", help="write no run.png (matplotlib is not imported)"
    )
    parser.set_defaults(func=run)


def bus_setup(args: argparse.Namespace) -> BusSetup | None:
    """None: the launcher's own loopback hub with two temporary sockets."""
    if not args.channel and args.interface == LOOPBACK:
        return None
    return BusSetup(args.interface, args.channel, args.hil_channel or args.channel)


def announce_buses(buses: BusSetup) -> None:
    """Where a user can attach python-can's own tools while the run is going."""
    for label, role in buses.roles().items():
        channel = next(c for c in buses.channels() if buses.label(c) == label)
        print(f"{role} {label}: interface {buses.interface}, channel {channel}", file=sys.stderr, flush=True)
    if buses.interface == LOOPBACK:
        print(
            f"  watch with: python -m can.logger -i {LOOPBACK} -c {buses.can_channel}",
            file=sys.stderr,
            flush=True,
        )


def run(args: argparse.Namespace) -> int:
    from dcmg.runtime.progress import RunProgress, step
    from dcmg.simulation.metrics import compute_metrics, metrics_table

    # callers that build their own namespace (dcmg demo) get the options' defaults
    restart_nodes = getattr(args, "restart_nodes", 0)
    max_missed_pct = getattr(args, "max_missed_pct", 1.0)
    if not 0 <= restart_nodes <= MAX_RESTARTS:
        raise DcmgError(f"--restart-nodes: expected 0 … {MAX_RESTARTS}, found {restart_nodes}")
    if not 0.0 <= max_missed_pct <= 100.0:  # also refuses NaN
        raise DcmgError(f"--max-missed-pct: expected 0 … 100, found {max_missed_pct}")
    latency_us = getattr(args, "cpu_latency_us", None)
    if latency_us is not None and getattr(args, "no_cpu_latency_request", False):
        raise DcmgError(
            f"--cpu-latency-us {latency_us}: expected no --no-cpu-latency-request with it, found both"
        )
    no_recording = getattr(args, "no_recording", False)
    if no_recording and args.viewer:
        raise DcmgError("--viewer: expected a recording to show, found --no-recording")
    grid = resolve_grid(args.grid)
    recording_id = f"{grid.name}-{load_scenario(args.scenario).name}-{uuid.uuid4().hex[:8]}"
    with RunProgress(args.duration or load_scenario(args.scenario).duration_s) as progress:
        result = run_microgrid(
            restart_nodes=restart_nodes,
            recording_id=None if no_recording else recording_id,
            grid_spec=args.grid,
            gains_dir=Path(args.gains),
            scenario=args.scenario,
            run_dir=Path(args.out),
            buses=bus_setup(args),
            mode=args.mode,
            time_scale=args.time_scale,
            duration_s=args.duration,
            bitrate_bps=args.bitrate,
            on_buses=progress.after(announce_buses),
            keep_rrd_parts=args.keep_rrd_parts,
            rt_priority=getattr(args, "rt_priority", None),
            cpu_latency_us=getattr(args, "cpu_latency_us", None),
            cpu_latency_request=not getattr(args, "no_cpu_latency_request", False),
        )
    with step("metrics"):
        metrics = compute_metrics(result)
    folder = RunFolder(result.run_dir)
    if args.viewer and not os.environ.get("DCMG_NO_VIEWER"):
        rerun = Path(sys.executable).with_name("rerun")
        subprocess.Popen([str(rerun), str(folder.run_rrd), str(folder.run_rrd.with_suffix(".rbl"))])
    title = f"{result.scenario.name} over CAN ({args.mode})"
    violations = tolerance_violations(result, Tolerances(max_missed_share=max_missed_pct / 100))
    summary = summary_data(result, metrics, args.mode) | {"tolerance_violations": list(violations)}
    write_atomic(folder.path / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    write_atomic(folder.path / "metrics.md", metrics_table(metrics, title).encode())
    if not getattr(args, "no_plot", False):
        from dcmg.simulation.plots import run_figure

        with step("plot run.png"):
            write_atomic(folder.path / "run.png", run_figure(result, f"{grid.name}: {title}"))
    print(render_summary(result, metrics, args.mode))
    for v in violations:
        print(f"  out of tolerance: {v}")
    sup = result.supervision
    if sup is not None and sup.interrupted:
        return 128 + signal.Signals[sup.interrupted].value
    return 1 if violations else 0


def summary_data(result: RunResult, metrics, mode: str) -> dict:
    """summary.json: what the processes reported and the run's metrics."""
    plant = result.plant
    return {
        "grid": result.grid.name,
        "scenario": result.scenario.name,
        "mode": mode,
        "control_period_s": result.control_period_s,
        "ticks": plant.ticks,
        "run_wall_s": plant.wall_s,
        "node_steps_per_s": plant.ticks * result.grid.n_dg / plant.wall_s if plant.wall_s > 0 else None,
        "missed_commands": plant.missed_commands,
        "late_commands": plant.late_commands,
        "duplicate_commands": plant.duplicate_commands,
        "skipped_ticks": plant.skipped_ticks,
        "command_latency_s": dict(plant.command_latency_s or {}),
        "cpu_per_tick_us": cpu_per_tick_us(result),
        "scheduling": plant.scheduling,
        "cpu_latency_request": result.supervision.cpu_latency if result.supervision else "",
        "node_deadline_misses": sum(n.counters.get("deadline_misses", 0) for n in result.nodes),
        "nodes": [dataclasses.asdict(n) for n in result.nodes],
        "rejected_frames": sum(n.rejected_frames for n in result.nodes),
        "hub": None if result.hub is None else [dataclasses.asdict(h) for h in result.hub],
        "bus": {b.label: dataclasses.asdict(b) for b in result.buses},
        "not_reported": list(result.missing),
        "missed_by_node": {str(k): v for k, v in plant.missed_by_node.items()},
        "absences": [list(a) for a in plant.absences],
        "plant_interrupted": plant.interrupted,
        "supervision": None if result.supervision is None else dataclasses.asdict(result.supervision),
        "faults_in_flight": fault_counts(result),
        "worst_steady_voltage_error_V": metrics.worst_steady_error_V(),
        "final_sharing_spread_pu": metrics.final_sharing_spread(),
        "stayed_in_certified_band": metrics.region.stayed_inside,
        "band_exits_forced_by_plant_s": list(metrics.region.forced_by_plant_s),
        "metrics": dataclasses.asdict(metrics),
    }


def cpu_per_tick_us(result: RunResult) -> dict:
    """Each process's CPU time per plant tick [µs]: the plant's tick loop, every node while it
    served, each hub channel's thread (None where a process did not report it)."""
    ticks = max(result.plant.ticks, 1)

    def per_tick(cpu_s: float | None) -> float | None:
        return None if cpu_s is None else 1e6 * cpu_s / ticks

    return {
        "plant": per_tick(result.plant.loop_cpu_s),
        "launcher": per_tick(result.supervision.cpu_s if result.supervision else None),
        "nodes": {str(n.node_id): per_tick(n.cpu_s) for n in result.nodes},
        "hub": {h.label: per_tick(h.cpu_s) for h in result.hub or ()},
    }


def _cpu_line(result: RunResult) -> str:
    cpu = cpu_per_tick_us(result)
    nodes = [v for v in cpu["nodes"].values() if v is not None]
    parts = [f"plant {cpu['plant']:.0f}"] if cpu["plant"] is not None else []
    parts += [f"nodes {sum(nodes) / len(nodes):.0f} (max {max(nodes):.0f})"] if nodes else []
    parts += [f"hub {label} {v:.0f}" for label, v in cpu["hub"].items() if v is not None]
    parts += [f"launcher {cpu['launcher']:.0f}"] if cpu["launcher"] is not None else []
    line = f"CPU per tick [µs]: {', '.join(parts)}" if parts else "CPU per tick: not reported"
    line += f"; plant loop at {result.plant.scheduling}" if "FIFO" in result.plant.scheduling else ""
    held = result.supervision.cpu_latency if result.supervision else ""
    return line + (f"; CPU latency request {held}" if held and held != "not requested" else "")


def fault_counts(result: RunResult) -> list[dict]:
    """Per bus fault rule (summed over the hub's channels): frames matched and acted on."""
    out: dict[str, dict] = {}
    for h in result.hub or ():
        for f in h.faults:
            row = out.setdefault(
                str(f["label"]), {"label": f["label"], "kind": f["kind"], "matched": 0, "acted": 0}
            )
            row["matched"] += int(f["matched"])
            row["acted"] += int(f["acted"])
    return list(out.values())


def _supervision_lines(result: RunResult) -> list[str]:
    sup = result.supervision
    lines = [
        f"fault {f['label']}: acted on {f['acted']} of {f['matched']} frames" for f in fault_counts(result)
    ]
    if sup is None:
        return lines
    lines += [f"{d.process} died (code {d.code}) at tick {d.tick}" for d in sup.deaths]
    lines += [f"{r.process} restarted at tick {r.tick}" for r in sup.restarts]
    lines += [f"{a.kind} {a.process} at tick {a.tick}" for a in sup.actions if a.kind == "stop"]
    lines += [f"{i.label}: {i.frames} frames at tick {i.tick}" for i in sup.injections]
    lines += [
        f"node {i} absent from tick {a} to {b if b is not None else 'the end'}"
        for i, a, b in result.plant.absences
    ]
    lines += [f"interrupted by {sup.interrupted}"] if sup.interrupted else []
    return lines


def render_summary(result: RunResult, metrics, mode: str) -> str:
    plant, folder = result.plant, RunFolder(result.run_dir)
    steps = f" ({plant.ticks * result.grid.n_dg / plant.wall_s:.0f} node-steps/s)" if plant.wall_s > 0 else ""
    region = (
        "stayed inside the certified band"
        if metrics.region.stayed_inside
        else "left the certified band during transients" + _forced(metrics.region.forced_by_plant_s)
    )
    log = folder.can_log
    return "\n".join(
        [
            f"virtual microgrid {result.grid.name!r}, scenario {result.scenario.name!r}, {mode}:",
            f"  {plant.ticks} ticks in {plant.wall_s:.2f} s wall{steps}, "
            f"{plant.missed_commands} missed, {plant.late_commands} late and "
            f"{plant.duplicate_commands} duplicate commands, {plant.skipped_ticks} skipped ticks"
            f"{_latency(plant.command_latency_s)}",
            f"  {_node_line(result)}; {_hub_line(result)}",
            f"  {_cpu_line(result)}",
            *(f"  not reported: {m}" for m in result.missing),
            *(f"  {line}" for line in _supervision_lines(result)),
            f"  worst steady-state voltage error {metrics.worst_steady_error_V() * 1e3:.1f} mV; "
            f"final sharing spread {100 * metrics.final_sharing_spread():.2f} %; {region}",
            *(f"  {_bus_line(b)}" for b in result.buses),
            f"  CAN log {log} (also can.asc, can.blf; {sum(b.frames_in_log for b in result.buses)} frames; "
            f"decode with: cantools decode {dbc_path()} < {log})",
            f"  metrics {folder.path / 'metrics.md'}, "
            + (f"plot {folder.path / 'run.png'}, " if (folder.path / "run.png").exists() else "no plot, ")
            + f"summary {folder.path / 'summary.json'}",
            f"  rerun recording {folder.run_rrd} with blueprint {folder.run_rrd.with_suffix('.rbl')} "
            f"(rerun {folder.run_rrd} {folder.run_rrd.with_suffix('.rbl')})"
            if folder.run_rrd.exists()
            else "  no rerun recording",
        ]
    )


def _latency(lat) -> str:
    if not lat or lat.get("p99") != lat.get("p99"):
        return ""
    return f"; command latency p50 {lat['p50'] * 1e3:.3f} ms, p99 {lat['p99'] * 1e3:.3f} ms, max {lat['max'] * 1e3:.3f} ms"


def _node_line(result: RunResult) -> str:
    if not result.nodes:
        return "no node reported"
    states = ", ".join(
        f"node {n.node_id} {n.state}" + (f" [{' '.join(n.faults)}]" if n.faults else "") for n in result.nodes
    )
    rejected = sum(n.rejected_frames for n in result.nodes)
    return f"{states}; {rejected} frames rejected by the {len(result.nodes)} reporting nodes"


def _hub_line(result: RunResult) -> str:
    if result.hub is None:
        return "no loopback hub"
    return "loopback hub dropped " + ", ".join(
        f"{h.dropped} of {h.frames} frames on {h.label}" for h in result.hub
    )


def _bus_line(b) -> str:
    load = f"{100 * b.load:.1f} % of {b.bitrate_bps / 1000:g} kbit/s"
    what = " (measurements and commands)" if b.role == HIL else ""
    return f"{b.role} {b.label}{what}: {b.frames_per_s:.0f} frames/s, {load}"


def _forced(times) -> str:
    if not times:
        return ""
    return (
        " (after the steps at "
        + ", ".join(f"{t:g}" for t in times)
        + " s no controller could hold it: theory §6.3)"
    )
