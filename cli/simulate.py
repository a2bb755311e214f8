"""``dcmg simulate`` and ``dcmg compare``: the reference simulation of a scenario."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP, SCENARIO_HELP
from dcmg.cli.options import GAINS_HELP
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.gain_files import load_gain_dir
from dcmg.simulation.comparison import COMPARED_RUNS, comparison_row, comparison_table
from dcmg.simulation.metrics import compute_metrics, metrics_table
from dcmg.simulation.plots import run_figure
from dcmg.simulation.reference import CONTROLLERS, SHARING, SimOptions, hard_graph_gains, simulate

CONTROLLER_HELP = (
    "proposed: the designed gains; no-aw: the same without anti-windup; hard-graph: redesigned "
    "with links between physical neighbours only; droop: the droop + secondary baseline"
)


def register(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("simulate", help="reference simulation of a scenario with the designed gains")
    sim.add_argument("grid", nargs="?", help=GRID_HELP)
    sim.add_argument("--gains", required=True, help=GAINS_HELP)
    sim.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    sim.add_argument("--controller", choices=CONTROLLERS, default="proposed", help=CONTROLLER_HELP)
    sim.add_argument(
        "--sharing",
        choices=SHARING,
        default="design",
        help="sharing after load changes (design: the designed secondary layer in the gain files, default; none: off; redispatch: re-solve the operating point centrally; hand-set: integral layer on physical neighbours)",
    )
    sim.add_argument("--out", default="out/sim", help="output folder (metrics, plot); default out/sim")
    sim.set_defaults(func=run_simulate)
    cmp_ = sub.add_parser("compare", help="run every controller on a scenario and compare")
    cmp_.add_argument("grid", nargs="?", help=GRID_HELP)
    cmp_.add_argument("--gains", required=True, help=GAINS_HELP)
    cmp_.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    cmp_.add_argument(
        "--out", default="out/compare", help="output folder (one metrics file and plot per controller)"
    )
    cmp_.set_defaults(func=run_compare)


def _run_one(grid, gains, scenario, controller, out: Path, sharing: str = "design", label: str = "") -> dict:
    if controller == "hard-graph":
        print("  hard-graph: designing with links between physical neighbours only", file=sys.stderr)
        gains = hard_graph_gains(grid)
    name = label or controller
    t0 = time.perf_counter()

    def progress(k, total):
        print(f"\r  {name}: {100 * k // total:3d} %", end="", file=sys.stderr, flush=True)

    result = simulate(
        grid, gains, scenario, SimOptions(controller=controller, sharing=sharing), progress=progress
    )
    wall = time.perf_counter() - t0
    print(
        f"\r  {name}: done in {wall:.2f} s ({scenario.duration_s / wall:.0f}× real time)",
        file=sys.stderr,
    )
    metrics = compute_metrics(result)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "controller": controller,
        "sharing": sharing,
        "scenario": scenario.name,
        "integrator": result.integrator,
        "wall_s": wall,
        "metrics": dataclasses.asdict(metrics),
    }
    write_atomic(out / f"metrics_{name}.json", (json.dumps(data, indent=2) + "\n").encode())
    write_atomic(out / f"metrics_{name}.md", metrics_table(metrics, f"{scenario.name} — {name}").encode())
    write_atomic(out / f"{name}.png", run_figure(result, f"{grid.name}: {scenario.name} — {name}"))
    return {"metrics": metrics, "wall": wall}


def run_simulate(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    gains = load_gain_dir(grid, args.gains)
    scenario = load_scenario(args.scenario)
    res = _run_one(grid, gains, scenario, args.controller, Path(args.out), args.sharing)
    m = res["metrics"]
    print(
        f"{scenario.name} / {args.controller}: worst steady-state voltage error {m.worst_steady_error_V():.4f} V, "
        f"final sharing spread {m.final_sharing_spread():.4f} pu, "
        + (
            "stayed in the certified band"
            if m.region.stayed_inside
            else f"left the certified band at {m.region.first_exit_s:.3f} s ({m.region.first_exit_dg})"
            + (
                f" (forced by the plant after the steps at {', '.join(f'{t:g}' for t in m.region.forced_by_plant_s)} s)"
                if m.region.forced_by_plant_s
                else ""
            )
        )
        + f"; results in {args.out}/"
    )
    return 0


def run_compare(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    gains = load_gain_dir(grid, args.gains)
    scenario = load_scenario(args.scenario)
    out = Path(args.out)
    rows = []
    for controller, sharing, label in COMPARED_RUNS:
        rows.append(
            comparison_row(label, _run_one(grid, gains, scenario, controller, out, sharing, label)["metrics"])
        )
    table = comparison_table(rows)
    write_atomic(out / "comparison.md", table.encode())
    print(table)
    return 0
