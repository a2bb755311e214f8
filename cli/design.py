"""``dcmg design``: design, certify and write one gain file per node plus a report."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP
from dcmg.contract.gainfile import encode
from dcmg.contract.signing import ENV_SIGNING_KEY, load_signing_key, public_pem
from dcmg.physics.grid import Grid, resolve_grid, with_design

# The designer (cvxpy) is imported by run(): `dcmg --help` and every node process skip it.

METHODS = ("dissipative", "paper")
TRUST_FILE = "trust.pub"
"""The public key of the gain files' signer, beside them (``dcmg up`` gives it to the nodes)."""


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
    parser.add_argument(
        "--objective",
        choices=("printed", "scripts"),
        default="printed",
        help="operating-point objective: the paper's α_I·I_s (printed) or the authors' scripts' 0.1·I_s²",
    )
    parser.add_argument("--samples", type=int, default=100_000, help="sampled dissipation checks per DG")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--signing-key",
        metavar="PATH",
        help=f"sign every gain file with this Ed25519 key (from `dcmg secret signing-key`; default: "
        f"${ENV_SIGNING_KEY}) and write its public key to {TRUST_FILE} beside them; neither: unsigned",
    )
    parser.add_argument(
        "--sampled-margins",
        action="store_true",
        help="also certify the sampled loop in discrete time over a range of control and consensus "
        "periods and lost consensus frames, and report the margins (slow: about a minute for 4 DGs)",
    )
    parser.add_argument(
        "--tradeoff",
        action="store_true",
        help="also write the sharing layer's topology trade-off (cost weights × hard/soft, simulated on the paper scenario)",
    )
    parser.set_defaults(func=run)


def with_graph(grid: Grid, graph: str | None) -> Grid:
    return grid if graph is None else with_design(grid, graph=graph)


def run(args: argparse.Namespace) -> int:
    from dcmg.design.certificate import require
    from dcmg.design.export import gain_sets, report_data, report_markdown, topology_png
    from dcmg.design.pipeline import run_design
    from dcmg.simulation.certificate import certify

    grid = with_graph(resolve_grid(args.grid), args.graph)
    out = Path(args.out)
    key_path = getattr(args, "signing_key", None) or os.environ.get(ENV_SIGNING_KEY)
    signing_key = load_signing_key(key_path) if key_path else None  # a bad key fails before the design

    def progress(stage: str, done: int, total: int) -> None:
        if not args.quiet:
            print(f"  {stage}: {done}/{total}", file=sys.stderr, flush=True)

    if args.method == "paper":
        from dcmg.cli.paper_report import run_paper

        return run_paper(grid, out, args.solver, progress)

    from dcmg.design.self_check import self_check

    result = run_design(
        grid, solver=args.solver.upper(), progress=progress, objective=getattr(args, "objective", "printed")
    )
    own = self_check(result)  # the designer's builders against its solver (not independent)
    certificate = certify(result, samples=args.samples)
    require(certificate)  # never write uncertified gains
    gains = gain_sets(result, certificate)
    data = report_data(result, certificate, gains)
    data["designer_self_check"] = [dataclasses.asdict(c) for c in own]
    data["network_certificate"] = result.network_certificate
    data["warnings"] = list(result.warnings)
    data["sampled_certificate"] = sampled_margins(result) if getattr(args, "sampled_margins", False) else None
    out.mkdir(parents=True, exist_ok=True)
    write_gain_files(out, gains, signing_key)
    write_atomic(out / "report.json", (json.dumps(data, indent=2) + "\n").encode())
    write_atomic(out / "report.md", with_warnings(report_markdown(data), result.warnings).encode())
    write_atomic(out / "topology.png", topology_png(result))
    if getattr(args, "tradeoff", False):
        write_tradeoff(result, out)
    for note in result.warnings:
        print(f"warning: weaker design than asked: {note}", file=sys.stderr)
    print(summary_line(data, out))
    return 0


def write_gain_files(out: Path, gains, signing_key) -> None:
    """``node<N>.json`` per gain set, signed when a key is given, and ``trust.pub`` with
    its public key (removed when unsigned, so no stale key vouches for new files)."""
    for gs in gains:
        write_atomic(out / f"node{gs.node_id}.json", encode(gs, signing_key))
    if signing_key is not None:
        write_atomic(out / TRUST_FILE, public_pem(signing_key.public_key()))
    else:
        (out / TRUST_FILE).unlink(missing_ok=True)


def sampled_margins(result) -> dict | None:
    """The discrete-time certificate of the sampled loop with the layer and its margins
    (:mod:`dcmg.design.sampled`), for the report; None without the layer."""
    if result.secondary is None:
        return None
    from dcmg.design.designer_loop import rebuilt_network
    from dcmg.design.sampled import sampled_certificate, stale_link_timeout_s

    d = result.grid.design
    sec = result.secondary
    cert = sampled_certificate(
        rebuilt_network(result), sec.weights, sec.gains, d.control_period_s, d.consensus_period_s
    )
    return {
        "passed": cert.passed,
        "T_s_range_s": list(cert.T_s_range_s),
        "T_c_range_s": list(cert.T_c_range_s),
        "lost_frames": cert.lost_frames,
        "worst_decay_per_s": cert.worst_decay_per_s,
        "stale_link_s": stale_link_timeout_s(cert.lost_frames, d.consensus_period_s),
        "cases": [dataclasses.asdict(c) for c in cert.cases],
    }


def with_warnings(markdown: str, warnings: tuple[str, ...]) -> str:
    """The report with a warnings section right under its title when the designer backed off."""
    if not warnings:
        return markdown
    title, _, rest = markdown.partition("\n")
    notes = "\n".join(f"- **{w}**" for w in warnings)
    return f"{title}\n\n## Warnings: a weaker design than asked\n\n{notes}\n{rest}"


def summary_line(data: dict, out: Path) -> str:
    total = sum(data["stage_seconds"].values())
    cert = data["certificate"]
    return (
        f"design {data['method']} for grid {data['grid']['name']!r}: certified "
        f"({data.get('network_certificate', 'compositional')} certificate, "
        f"{len(data.get('warnings', []))} back-off warnings; γ = {data['network']['gamma']:.4g}, slowest pole {cert['slowest_pole_per_s']:.3g} 1/s, "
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
