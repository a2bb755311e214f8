"""``dcmg plant``: run the plant process (VSCs, lines, loads) for a scenario."""

from __future__ import annotations

import argparse
import io
import json
import signal
import sys
from pathlib import Path

import numpy as np

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP, SCENARIO_HELP
from dcmg.cli.node import add_bus_options, open_buses
from dcmg.cli.secret import add_secret_option
from dcmg.contract.secoc import INSECURE_HELP, frame_secret
from dcmg.contract.secrets import installation_secret
from dcmg.contract.wire import Wire
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.gain_files import control_period_s, load_gain_dir
from dcmg.runtime.plant_process import PlantConfig, PlantProcess, PlantRecord
from dcmg.runtime.timer_slack import REALTIME_SLACK_NS, set_timer_slack

MODES = ("lockstep", "realtime")
MODE_HELP = (
    "lockstep: every tick waits for every node's command (reproducible bit for bit); "
    "realtime: paced by the wall clock, late commands are counted and the last one held"
)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plant", help="run the plant process of the virtual microgrid")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument(
        "--gains",
        required=True,
        help="folder with the nodes' node<N>.json: the plant ticks with their control period",
    )
    parser.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    parser.add_argument("--mode", choices=MODES, default="lockstep", help=MODE_HELP)
    parser.add_argument("--time-scale", type=float, default=1.0, help="real time: simulated s per wall s")
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument(
        "--missing", choices=("hold", "zero"), default="hold", help="policy for a missing command"
    )
    parser.add_argument("--out", default="out/run", help="folder for plant_trace.npz and plant.json")
    parser.add_argument("--rrd", help="write this process's rerun recording here")
    add_secret_option(parser)
    parser.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    parser.add_argument(
        "--recording-id", default="dcmg-run", help="rerun recording id shared by the run's processes"
    )
    add_bus_options(parser)
    parser.set_defaults(func=run)


def record_plant(path, recording_id, grid, scenario, period_s, record) -> None:
    """The plant's traces as rerun columns (see :mod:`dcmg.runtime.recording`)."""
    from dcmg.runtime.recording import ProcessRecorder

    rec = ProcessRecorder(path, recording_id, period_s)
    a = record.arrays()
    ticks = np.arange(a["V_V"].shape[0])
    Pn = np.array(grid.rated_current_A())
    for i, dg in enumerate(grid.dg):
        name = f"dg{dg.id}"
        rec.scalars(f"/voltage/{name}", ticks, a["V_V"][:, i])
        rec.scalars(f"/current/{name}", ticks, a["I_t_A"][:, i])
        rec.scalars(f"/per_unit/{name}", ticks, a["I_t_A"][:, i] / Pn[i])
        rec.scalars(f"/command/{name}", ticks, a["command_V"][:, i])
        rec.scalars(f"/applied/{name}", ticks, a["applied_V"][:, i])
    ends = np.array([0, ticks[-1]]) if ticks.size else np.array([0])
    rec.scalars("/limits/vsc_min", ends, np.full(ends.size, min(d.vsc_min_V for d in grid.dg)))
    rec.scalars("/limits/vsc_max", ends, np.full(ends.size, max(d.vsc_max_V for d in grid.dg)))
    for k in range(a["I_line_A"].shape[1] if a["I_line_A"].ndim == 2 else 0):
        rec.scalars(f"/line_current/line{k + 1}", ticks, a["I_line_A"][:, k])
    ev = a["events"]
    if ev.size:
        texts = []
        for _tick, idx in ev:
            e = scenario.event[int(idx)]
            parts = [f"{c}×{getattr(e, c):g}" for c in ("Z", "I", "P") if getattr(e, c) is not None]
            texts.append(f"t = {e.t_s:g} s: " + (" ".join(parts) or "event"))
        rec.texts("/events", ev[:, 0], texts)
    rec.close()


TIGHT_SPIN_S = 5e-5
"""The real-time plant's spin before each tick with a 1 µs timer slack [s]."""


def realtime_spin_s() -> float:
    """How long the real-time plant spins before each tick [s]: 50 µs once its timer slack
    is 1 µs (its sleeps then end on time), else the 200 µs that cover the default 50 µs
    slack. A spin is CPU the nodes need on a small machine."""
    slack_ns = set_timer_slack()
    return TIGHT_SPIN_S if slack_ns is not None and slack_ns <= REALTIME_SLACK_NS else PlantConfig.spin_s


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    period_s = control_period_s(grid, load_gain_dir(grid, args.gains))
    scenario = load_scenario(args.scenario)
    wire = Wire()
    config = PlantConfig(
        control_period_s=period_s,
        mode=args.mode,
        time_scale=args.time_scale,
        missing_policy=args.missing,
        secret=frame_secret(installation_secret(args.secret_file), args.insecure, "plant"),
        **({"spin_s": realtime_spin_s()} if args.mode == "realtime" else {}),
    )
    hil, net = open_buses(args)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    plant = None
    interrupted = False
    try:
        plant = PlantProcess(grid, scenario, wire, hil, net, config)
        plant.wait_for_nodes()
        print(f"plant: {grid.n_dg} nodes reported; running {scenario.name} in {args.mode}", flush=True)
        record = plant.run(args.duration)
    except KeyboardInterrupt:  # SIGTERM/SIGINT mid-run: report the ticks that were whole
        if plant is None:
            raise
        interrupted, record = True, whole_ticks(plant.record)
    finally:
        # the outputs below are written whole: a SIGTERM now would lose the run, and the
        # launcher's grace, then SIGKILL, bounds how long writing them may take
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for bus in {id(hil): hil, id(net): net}.values():
            bus.shutdown()
    if interrupted and not record.V_V:
        print("plant: stopped before its first tick; nothing to report", file=sys.stderr)
        return 128 + signal.SIGTERM
    out = Path(args.out)
    buf = io.BytesIO()
    np.savez(buf, t_s=np.arange(len(record.V_V)) * config.control_period_s, **record.arrays())
    write_atomic(out / "plant_trace.npz", buf.getvalue())
    info = {
        "ticks": len(record.V_V),
        "wall_s": record.wall_s,
        "loop_cpu_s": record.loop_cpu_s,
        "missed_commands": record.missed,
        "late_commands": record.late,
        "duplicate_commands": record.duplicate,
        "stale_commands": record.stale,
        "skipped_ticks": record.skipped_ticks,
        "command_latency_s": record.latency_s,
        "interrupted": interrupted,
        **plant.presence.report(),
        "refused_frames": record.refused,
    }
    write_atomic(out / "plant.json", (json.dumps(info, indent=2) + "\n").encode())
    if args.rrd:  # last: the slowest output, and the only one the run folder can do without
        record_plant(args.rrd, args.recording_id, grid, scenario, config.control_period_s, record)
    print(
        f"plant: {info['ticks']} ticks in {record.wall_s:.2f} s, {record.missed} missed and {record.late} late commands, "
        f"{record.duplicate} duplicate, {record.skipped_ticks} skipped ticks",
        file=sys.stderr,
    )
    return 128 + signal.SIGTERM if interrupted else 0


def whole_ticks(record: PlantRecord) -> PlantRecord:
    """The record cut to the ticks every column holds (a stop may land mid-tick)."""
    columns = ("V_V", "I_t_A", "I_line_A", "command_V", "saturated", "applied_V")
    n = min(len(getattr(record, c)) for c in columns)
    for c in columns:
        del getattr(record, c)[n:]
    record.events = [(k, e) for k, e in record.events if k < n]
    return record
