"""``dcmg demo``: the main job on the built-in default microgrid.

Validates the grid, designs and certifies the controllers (gain files and report), then
brings the virtual microgrid up over CAN — one plant process and one process per DG — in
lockstep with the paper's scenario, and prints the summary and where everything is.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from dcmg.cli import design as design_cmd
from dcmg.cli import up as up_cmd
from dcmg.cli.grid import GRID_HELP, check_summary
from dcmg.cli.simulate import SCENARIO_HELP
from dcmg.physics.grid import resolve_grid
from dcmg.runtime.progress import step


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "demo", help="design the built-in grid and run it over CAN with the paper's scenario"
    )
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument("--out", default="out/demo", help="run folder (default out/demo)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    out = Path(args.out)
    print(check_summary(grid))
    t0 = time.perf_counter()
    with step("design and certify"):
        design_cmd.run(
            argparse.Namespace(
                grid=args.grid,
                out=str(out / "design"),
                method="dissipative",
                graph=None,
                solver="CLARABEL",
                samples=100_000,
                quiet=True,
            )
        )
    design_s = time.perf_counter() - t0
    report = json.loads((out / "design" / "report.json").read_text(encoding="utf-8"))
    stages_s = sum(report["stage_seconds"].values())
    print(
        f"design time: {design_s:.2f} s wall in all = design stages {stages_s:.2f} s"
        f" + certificate and files {design_s - stages_s:.2f} s"
    )
    print(f"design report: {out / 'design' / 'report.md'}")
    print()
    up_cmd.run(
        argparse.Namespace(
            grid=args.grid,
            gains=str(out / "design"),
            scenario=args.scenario,
            mode="lockstep",
            time_scale=1.0,
            duration=args.duration,
            out=str(out / "run"),
            interface="dcmg-loopback",
            channel=None,
            hil_channel=None,
            bitrate=500_000,
            viewer=False,
            keep_rrd_parts=False,
        )
    )
    return 0
