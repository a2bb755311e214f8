"""``dcmg up``: bring a virtual microgrid up — hub, plant and one process per DG — run a
scenario over CAN, and write the CAN log, the metrics and a summary."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys
import uuid
from collections import Counter
from pathlib import Path

import can
import numpy as np

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP
from dcmg.cli.simulate import load_gain_dir
from dcmg.contract.busload import bus_load, frame_bits
from dcmg.contract.wire import Wire
from dcmg.physics.grid import Grid, resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.launcher import BusSetup, run_microgrid
from dcmg.runtime.recording import ProcessRecorder, merge, record_topology
from dcmg.simulation.metrics import compute_metrics, metrics_table
from dcmg.simulation.plots import run_figure
from dcmg.simulation.reference import SimOptions, SimResult, Traces


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("up", help="run a virtual microgrid over CAN (plant + one process per DG)")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--gains", required=True, help="folder with node<N>.json")
    parser.add_argument("--scenario", default="builtin:paper_10s")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--time-scale", type=float, default=1.0, help="real time: simulated s per wall s")
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument("--out", default="out/run", help="run folder")
    parser.add_argument(
        "--interface", default="dcmg-loopback", help="python-can interface (default: the loopback hub)"
    )
    parser.add_argument("--channel", help="microgrid bus channel (default: a loopback socket)")
    parser.add_argument("--hil-channel", help="HIL I/O bus channel (default: a second loopback socket)")
    parser.add_argument(
        "--bitrate", type=int, default=500_000, help="nominal bitrate for the bus-load figures [bit/s]"
    )
    parser.add_argument("--viewer", action="store_true", help="open the rerun viewer on the run's recording")
    parser.set_defaults(func=run)


def plant_result(grid: Grid, gains, scenario, run_dir: Path) -> SimResult:
    """The plant's recorded traces as a result the metrics understand."""
    data = np.load(run_dir / "plant_trace.npz")
    V, I = data["V_V"], data["I_t_A"]
    Pn = np.array([g.operating_point.rated_current_A for g in gains])
    nan = np.full_like(V, np.nan)
    traces = Traces(
        t_s=data["t_s"],
        V_V=V,
        I_t_A=I,
        I_line_A=data["I_line_A"],
        command_V=data["command_V"],
        unlimited_V=nan,
        applied_V=data["applied_V"],
        saturated=data["saturated"],
        integrator_Vs=np.zeros_like(V),
        u_L_V=nan,
        u_G_V=nan,
        per_unit=I / Pn,
        event_ticks=tuple(tuple(int(x) for x in row) for row in data["events"]),
    )
    return SimResult(grid, scenario, SimOptions(), tuple(gains), traces, "plant process (exponential Euler)")


def log_statistics(run_dir: Path, duration_s: float, bitrate: int) -> dict:
    wire = Wire()
    frames: dict[str, Counter] = {}
    dlc: dict[str, int] = {}
    total = 0
    for msg in can.LogReader(str(run_dir / "can.log")):
        total += 1
        try:
            name = wire.db.get_message_by_frame_id(msg.arbitration_id).name
        except KeyError:
            name = f"0x{msg.arbitration_id:X}"
        frames.setdefault(msg.channel or "?", Counter())[name] += 1
        dlc[name] = msg.dlc
    out = {"frames": total}
    for channel, counts in frames.items():
        load = bus_load(counts, dlc, duration_s, bitrate)
        out[channel] = {"frames_per_s": load.frames_per_s, "load": load.load}
    return out


def process_counters(run_dir: Path) -> dict:
    """Rejected frames counted by the nodes and frames dropped by the hub (from their logs)."""
    rejected = 0
    for log in sorted(run_dir.glob("node*.log")):
        m = re.search(r"(\d+) rejected frames", log.read_text(errors="replace"))
        rejected += int(m.group(1)) if m else 0
    hub = run_dir / "hub.log"
    m = re.search(r"(\d+) dropped", hub.read_text(errors="replace")) if hub.exists() else None
    return {"rejected_frames": rejected, "hub_dropped_frames": int(m.group(1)) if m else 0}


def export_vector_logs(run_dir: Path) -> None:
    """The candump log again as Vector ASC and BLF (python-can's writers)."""
    for ext in (".asc", ".blf"):
        with can.Logger(str(run_dir / f"can{ext}")) as writer:
            for msg in can.LogReader(str(run_dir / "can.log")):
                writer.on_message_received(msg)


def record_bus_and_topology(
    run_dir: Path, recording_id: str, grid: Grid, gains, bitrate: int, window_s: float = 0.1
) -> None:
    """Bus load per 100 ms window of the CAN log (per channel and per message kind) and
    the two topologies, as the launcher's own rerun stream."""
    wire = Wire()
    rec = ProcessRecorder(run_dir / "rrd_parts" / "bus.rrd", recording_id, grid.design.control_period_s)
    names = [d.name for d in grid.dg]
    positions = [d.position or (np.cos(k), np.sin(k)) for k, d in enumerate(grid.dg)]
    lines = [(grid.index_of(ln.from_dg), grid.index_of(ln.to_dg)) for ln in grid.line]
    links = [(grid.index_of(n.node_id), grid.index_of(g.node_id)) for g in gains for n in g.in_neighbours]
    record_topology(rec, names, positions, lines, links)
    windows: dict[str, dict[int, Counter]] = {}
    t0 = None
    for msg in can.LogReader(str(run_dir / "can.log")):
        t0 = msg.timestamp if t0 is None else t0
        w = int((msg.timestamp - t0) / window_s)
        try:
            kind = wire.db.get_message_by_frame_id(msg.arbitration_id).name.split("_")[-1]
        except KeyError:
            kind = "unknown"
        windows.setdefault(msg.channel or "bus", {}).setdefault(w, Counter())[(kind, msg.dlc)] += 1
    ticks_per_window = round(window_s / grid.design.control_period_s)
    for channel, per in windows.items():
        idx = np.array(sorted(per))
        ticks = idx * ticks_per_window
        frames = np.array([sum(per[w].values()) for w in idx]) / window_s
        load = (
            np.array([sum(c * frame_bits(dlc) for (_, dlc), c in per[w].items()) for w in idx])
            / window_s
            / bitrate
        )
        rec.scalars(f"/bus/{channel}/frames_per_s", ticks, frames)
        rec.scalars(f"/bus/{channel}/load", ticks, load)
        kinds = sorted({k for w in idx for (k, _) in per[w]})
        for kind in kinds:
            share = (
                np.array(
                    [sum(c * frame_bits(dlc) for (k, dlc), c in per[w].items() if k == kind) for w in idx]
                )
                / window_s
                / bitrate
            )
            rec.scalars(f"/bus/{channel}/load_by_message/{kind}", ticks, share)
    rec.close()


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    gains = load_gain_dir(grid, args.gains)
    scenario = load_scenario(args.scenario)
    run_dir = Path(args.out)
    buses = None
    if args.channel or args.interface != "dcmg-loopback":
        buses = BusSetup(args.interface, args.channel, args.hil_channel or args.channel)
    recording_id = f"{grid.name}-{scenario.name}-{uuid.uuid4().hex[:8]}"
    info = run_microgrid(
        recording_id=recording_id,
        grid_spec=args.grid,
        gains_dir=Path(args.gains),
        scenario=args.scenario,
        run_dir=run_dir,
        node_ids=list(grid.dg_ids),
        buses=buses,
        mode=args.mode,
        time_scale=args.time_scale,
        duration_s=args.duration,
    )
    result = plant_result(grid, gains, scenario, run_dir)
    metrics = compute_metrics(result)
    plant = json.loads((run_dir / "plant.json").read_text())
    duration = plant["ticks"] * grid.design.control_period_s
    stats = log_statistics(run_dir, duration, args.bitrate)
    export_vector_logs(run_dir)
    record_bus_and_topology(run_dir, recording_id, grid, gains, args.bitrate)
    rrd = run_dir / "run.rrd"
    merge(sorted((run_dir / "rrd_parts").glob("*.rrd")), rrd, recording_id)
    if args.viewer and not os.environ.get("DCMG_NO_VIEWER"):
        subprocess.Popen(
            [str(Path(sys.executable).with_name("rerun")), str(rrd), str(rrd.with_suffix(".rbl"))]
        )
    summary = {
        "grid": grid.name,
        "scenario": scenario.name,
        "mode": args.mode,
        "ticks": plant["ticks"],
        "run_wall_s": plant["wall_s"],
        "node_steps_per_s": plant["ticks"] * grid.n_dg / plant["wall_s"],
        "missed_commands": plant["missed_commands"],
        "late_commands": plant["late_commands"],
        **process_counters(run_dir),
        "worst_steady_voltage_error_V": metrics.worst_steady_error_V(),
        "final_sharing_spread_pu": metrics.final_sharing_spread(),
        "stayed_in_certified_band": metrics.region.stayed_inside,
        "band_exits_forced_by_plant_s": list(metrics.region.forced_by_plant_s),
        "bus": stats,
        "metrics": dataclasses.asdict(metrics),
    }
    write_atomic(run_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    write_atomic(
        run_dir / "metrics.md", metrics_table(metrics, f"{scenario.name} over CAN ({args.mode})").encode()
    )
    write_atomic(
        run_dir / "run.png", run_figure(result, f"{grid.name}: {scenario.name} over CAN ({args.mode})")
    )
    print(render_summary(summary, run_dir, info))
    return 0


def render_summary(s: dict, run_dir: Path, info: dict) -> str:
    bus_lines = []
    for ch, st in s["bus"].items():
        if not isinstance(st, dict):
            continue
        if ch == "hil":
            bus_lines.append(
                f"  HIL I/O link: {st['frames_per_s']:.0f} frames/s (sensor/PWM link, not a shared CAN bus)"
            )
        else:
            bus_lines.append(
                f"  microgrid bus {ch}: {st['frames_per_s']:.0f} frames/s, {100 * st['load']:.1f} % of 500 kbit/s"
            )
    region = (
        "stayed inside the certified band"
        if s["stayed_in_certified_band"]
        else "left the certified band during transients" + _forced(s.get("band_exits_forced_by_plant_s", []))
    )
    return "\n".join(
        [
            f"virtual microgrid {s['grid']!r}, scenario {s['scenario']!r}, {s['mode']}:",
            f"  {s['ticks']} ticks in {s['run_wall_s']:.2f} s wall ({s['node_steps_per_s']:.0f} node-steps/s), "
            f"{s['missed_commands']} missed and {s['late_commands']} late commands, "
            f"{s['rejected_frames']} frames rejected by nodes, {s['hub_dropped_frames']} dropped by the hub",
            f"  worst steady-state voltage error {s['worst_steady_voltage_error_V'] * 1e3:.1f} mV; "
            f"final sharing spread {100 * s['final_sharing_spread_pu']:.2f} %; {region}",
            *bus_lines,
            f"  CAN log {run_dir / 'can.log'} (also can.asc, can.blf; {s['bus']['frames']} frames; decode with: "
            f"cantools decode dbc/microgrid.dbc < {run_dir / 'can.log'})",
            f"  metrics {run_dir / 'metrics.md'}, plot {run_dir / 'run.png'}, summary {run_dir / 'summary.json'}",
            f"  rerun recording {run_dir / 'run.rrd'} with blueprint {run_dir / 'run.rbl'} (rerun {run_dir / 'run.rrd'} {run_dir / 'run.rbl'})",
        ]
    )


def _forced(times: list[float]) -> str:
    if not times:
        return ""
    return (
        " (after the steps at "
        + ", ".join(f"{t:g}" for t in times)
        + " s no controller could hold it: theory §6.3)"
    )
