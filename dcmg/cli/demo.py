"""``dcmg demo``: the main job on the built-in default microgrid.

Today it validates the grid, designs and certifies the controllers and writes the gain
files and the design report; the virtual microgrid over CAN joins it with the runtime.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dcmg.cli import design as design_cmd
from dcmg.cli.grid import GRID_HELP, check_summary
from dcmg.grid import resolve_grid


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("demo", help="run the main job on the built-in default microgrid")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--out", default="out/demo", help="run folder (default out/demo)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    out = Path(args.out)
    print(check_summary(grid))
    design_args = argparse.Namespace(
        grid=args.grid,
        out=str(out / "design"),
        method="dissipative",
        graph=None,
        solver="CLARABEL",
        samples=100_000,
        quiet=True,
    )
    design_cmd.run(design_args)
    report = json.loads((out / "design" / "report.json").read_text(encoding="utf-8"))
    print()
    print("stage times: " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in report["stage_seconds"].items()))
    print(f"gain files:  {out / 'design'}/node<N>.json")
    print(f"report:      {out / 'design' / 'report.md'} (and report.json, topology.png)")
    return 0
