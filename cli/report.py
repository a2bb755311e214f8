"""``dcmg report``: the metrics, plot, summary, ASC/BLF logs and merged recording of a run
whose processes ran apart (the docker compose stack), from what they wrote to its folder.

``dcmg up`` does the same in one go for the processes it starts; here the folder holds the
plant's trace and report, the nodes' reports and recordings (written when they stop) and
one candump log per bus from the loggers, which are joined into ``can.log`` first.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dcmg.cli.grid import GRID_HELP
from dcmg.errors import DcmgError

SCENARIO_HELP = "scenario the plant ran: a TOML file or builtin:NAME (default builtin:paper_10s)"


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "report", help="metrics, plot and recording of a run folder written by separate processes"
    )
    parser.add_argument("run_dir", help="the run folder the plant, the nodes and the loggers wrote to")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--gains", required=True, help="folder of the node<N>.json gain files the run used")
    parser.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    parser.add_argument(
        "--duration", type=float, help="run length [s] the plant was given (default: the scenario's)"
    )
    parser.add_argument(
        "--log", action="append", default=[], help="a CAN log of one bus to join into can.log (repeatable)"
    )
    parser.add_argument("--interface", default="socketcan", help="python-can interface the run used")
    parser.add_argument("--channel", required=True, help="microgrid bus channel the run used, e.g. vcan1")
    parser.add_argument("--hil-channel", help="HIL I/O link channel, e.g. vcan0 (default: --channel)")
    parser.add_argument(
        "--bitrate", type=int, default=500_000, help="nominal bitrate for the bus-load figures [bit/s]"
    )
    parser.add_argument("--recording-id", default="dcmg-run", help="rerun recording id the processes shared")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dcmg.cli.up import render_summary
    from dcmg.physics.grid import resolve_grid
    from dcmg.physics.scenario import load_scenario
    from dcmg.runtime.gain_files import control_period_s, load_gain_dir
    from dcmg.runtime.launcher import BusSetup
    from dcmg.runtime.log_formats import merge_logs
    from dcmg.runtime.run_result import RunFolder, read_run

    folder = RunFolder(Path(args.run_dir))
    if not folder.path.is_dir():
        raise DcmgError(f"report: run folder {folder.path} not found")
    grid = resolve_grid(args.grid)
    scenario = load_scenario(args.scenario)
    gains = load_gain_dir(grid, args.gains)
    buses = BusSetup(args.interface, args.channel, args.hil_channel or args.channel)
    if args.log:
        merge_logs(args.log, folder.can_log)
    result = read_run(
        folder,
        grid=grid,
        scenario=scenario.truncated(args.duration) if args.duration is not None else scenario,
        gains=gains,
        control_period_s=control_period_s(grid, gains),
        roles=buses.roles(),
        bitrate_bps=args.bitrate,
        hub=args.interface == "dcmg-loopback",
    )
    metrics = _write(folder, result, buses, args)
    print(render_summary(result, metrics, "lockstep"))
    return 0


def _write(folder, result, buses, args: argparse.Namespace):
    """Everything ``dcmg up`` writes after a run; returns the metrics."""
    from dcmg.atomic import write_atomic
    from dcmg.cli.up import summary_data
    from dcmg.runtime.can_log import export_and_window, vector_channels
    from dcmg.runtime.progress import step
    from dcmg.runtime.recording import merge, record_bus_and_topology
    from dcmg.simulation.metrics import compute_metrics, metrics_table
    from dcmg.simulation.plots import run_figure

    windows = export_and_window(
        folder.can_log, vector_channels(buses.roles()), result.control_period_s, args.bitrate
    )
    folder.rrd_parts.mkdir(exist_ok=True)
    record_bus_and_topology(
        folder.rrd_parts / "bus.rrd", args.recording_id, result, folder.can_log, args.bitrate, windows
    )
    merge(sorted(folder.rrd_parts.glob("*.rrd")), folder.run_rrd, args.recording_id)
    with step("metrics"):
        metrics = compute_metrics(result)
    title = f"{result.scenario.name} over CAN (compose)"
    summary = summary_data(result, metrics, "lockstep")
    write_atomic(folder.path / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    write_atomic(folder.path / "metrics.md", metrics_table(metrics, title).encode())
    with step("plot run.png"):
        write_atomic(folder.path / "run.png", run_figure(result, f"{result.grid.name}: {title}"))
    return metrics
