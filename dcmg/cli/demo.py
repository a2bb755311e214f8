"""``dcmg demo``: the main job on the built-in default microgrid."""

from __future__ import annotations

import argparse

from dcmg.cli.grid import GRID_HELP, check_summary, render_grid
from dcmg.grid import resolve_grid


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("demo", help="run the main job on the built-in default microgrid")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    print(render_grid(grid))
    print()
    print(check_summary(grid))
    return 0
