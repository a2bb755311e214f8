"""``dcmg design``: design, certify and write one gain file per node plus a report."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP
from dcmg.contract.gainfile import encode
from dcmg.physics.grid import Grid, resolve_grid, with_design

# The designer (cvxpy) is imported by run(): `dcmg --help` and every node process skip it.

METHODS = ("dissipative", "paper")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "design", help="design and certify controller gains and the communication topology"
    )
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument("--out", default="out/design", help="output folder for gain files and report")
    parser.add_argument(
        "--method", choices=METHODS, default="dissipative", help="design method (default: dissipative)"
    )
    parser.add_argument(
        "--graph", choices=("hard", "soft"), help="override the grid's communication graph mode"
    )
    parser.add_argument(
        "--solver", default="CLARABEL", help="cvxpy solver (results are re-checked numerically)"
    )
    parser.add_argument("--samples", type=int, default=100_000, help="sampled dissipation checks per DG")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--tradeoff",
        action="store_true",
        help="also write the sharing layer's topology trade-off (cost weights × hard/soft, simulated on the paper scenario)",
    )
    parser.set_defaults(func=run)


def with_graph(grid: Grid, graph: str | None) -> Grid:
    return grid if graph is None else with_design(grid, graph=graph)


def run(args: argparse.Namespace) -> int:
    from dcmg.design.certificate import certify, require
    from dcmg.design.export import gain_sets, report_data, report_markdown, topology_png
    from dcmg.design.pipeline import run_design

    grid = with_graph(resolve_grid(args.grid), args.graph)
    out = Path(args.out)

    def progress(stage: str, done: int, total: int) -> None:
        if not args.quiet:
            print(f"  {stage}: {done}/{total}", file=sys.stderr, flush=True)

    if args.method == "paper":
        from dcmg.cli.paper_report import run_paper

        return run_paper(grid, out, args.solver, progress)

    from dcmg.simulation.oracle import oracle_checks

    result = run_design(grid, solver=args.solver.upper(), progress=progress)
    certificate = certify(result, samples=args.samples, oracle=oracle_checks)
    require(certificate)  # never write uncertified gains
    gains = gain_sets(result, certificate)
    data = report_data(result, certificate, gains)
    out.mkdir(parents=True, exist_ok=True)
    for gs in gains:
        write_atomic(out / f"node{gs.node_id}.json", encode(gs))
    write_atomic(out / "report.json", (json.dumps(data, indent=2) + "\n").encode())
    write_atomic(out / "report.md", report_markdown(data).encode())
    write_atomic(out / "topology.png", topology_png(result))
    if getattr(args, "tradeoff", False):
        write_tradeoff(result, out)
    print(summary_line(data, out))
    return 0


def summary_line(data: dict, out: Path) -> str:
    total = sum(data["stage_seconds"].values())
    cert = data["certificate"]
    return (
        f"design {data['method']} for grid {data['grid']['name']!r}: certified "
        f"(γ = {data['network']['gamma']:.4g}, slowest pole {cert['slowest_pole_per_s']:.3g} 1/s, "
        f"{len(data['sharing_layer']['links']) if data.get('sharing_layer') else 0} sharing links); design stages {total:.2f} s; "
        f"{data['grid']['dgs']} gain files and report in {out}/"
    )


def write_tradeoff(result, out: Path) -> None:
    from dcmg.physics.scenario import load_scenario
    from dcmg.simulation.plots import tradeoff_figure
    from dcmg.simulation.tradeoff import tradeoff, tradeoff_markdown

    scenario = load_scenario("builtin:paper_10s")
    points, none = tradeoff(result, scenario)
    rows = [dataclasses.asdict(p) for p in points]
    write_atomic(
        out / "tradeoff.json",
        (json.dumps({"points": rows, "no_links_spread": none}, indent=2) + "\n").encode(),
    )
    write_atomic(out / "tradeoff.md", tradeoff_markdown(points, none, scenario.name).encode())
    write_atomic(out / "tradeoff.png", tradeoff_figure(points, none))
    print(f"topology trade-off: {out}/tradeoff.md, {out}/tradeoff.png")
