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
from dcmg.cli.grid import GRID_HELP
from dcmg.cli.node import add_bus_options, open_buses
from dcmg.grid import resolve_grid
from dcmg.runtime.plant_process import PlantConfig, PlantProcess
from dcmg.scenario import load_scenario
from dcmg.wire import Wire


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plant", help="run the plant process of the virtual microgrid")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--scenario", default="builtin:paper_10s")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--time-scale", type=float, default=1.0, help="real time: simulated s per wall s")
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument(
        "--missing", choices=("hold", "zero"), default="hold", help="policy for a missing command"
    )
    parser.add_argument("--out", default="out/run", help="folder for plant_trace.npz and plant.json")
    add_bus_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    scenario = load_scenario(args.scenario)
    wire = Wire()
    hil, net = open_buses(args)
    config = PlantConfig(
        mode=args.mode,
        time_scale=args.time_scale,
        control_period_s=grid.design.control_period_s,
        missing_policy=args.missing,
    )
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        plant = PlantProcess(grid, scenario, wire, hil, net, config)
        plant.wait_for_nodes()
        print(f"plant: {grid.n_dg} nodes reported; running {scenario.name} in {args.mode}", flush=True)
        record = plant.run(args.duration)
    finally:
        for bus in {id(hil): hil, id(net): net}.values():
            bus.shutdown()
    out = Path(args.out)
    buf = io.BytesIO()
    np.savez(buf, t_s=np.arange(len(record.V_V)) * config.control_period_s, **record.arrays())
    write_atomic(out / "plant_trace.npz", buf.getvalue())
    info = {
        "ticks": len(record.V_V),
        "wall_s": record.wall_s,
        "missed_commands": record.missed,
        "late_commands": record.late,
    }
    write_atomic(out / "plant.json", (json.dumps(info, indent=2) + "\n").encode())
    print(
        f"plant: {info['ticks']} ticks in {record.wall_s:.2f} s, {record.missed} missed and {record.late} late commands",
        file=sys.stderr,
    )
    return 0
