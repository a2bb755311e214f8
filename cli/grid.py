"""``dcmg grid``: list, check and show microgrid description files, print the ranges their
numbers must lie in, and generate synthetic grids."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from dcmg.cli.table import format_table
from dcmg.errors import DcmgError
from dcmg.physics.generate import (
    BAND,
    DG_COUNT,
    FAMILIES,
    LINE_CLASSES,
    NOMINAL_V,
    RATING_SPREAD,
    REFERENCE_SPREAD,
    SEED,
    VSC_FLOOR,
    VSC_HEADROOM,
)
from dcmg.physics.grid import (
    BUILTIN_DEFAULT,
    GRID_RANGES,
    Grid,
    Range,
    builtin_grid_names,
    grid_hash,
    resolve_grid,
)

GRID_HELP = f"microgrid file (TOML) or builtin:NAME; default builtin:{BUILTIN_DEFAULT}"
SCENARIO_HELP = "scenario file (TOML of timed events) or builtin:NAME; default builtin:paper_10s"
"""Here, not in ``dcmg.cli.simulate``: the plant's parser takes it without the simulator."""


def integer_in(allowed: Range) -> Callable[[str], int]:
    """An argparse ``type`` accepting a whole number inside ``allowed``; anything else is a
    usage error (``error: argument --dgs: expected …, found …``, exit status 2)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {allowed.expected()}, found {text!r}") from None
        if not allowed.contains(value):
            raise argparse.ArgumentTypeError(f"expected {allowed.expected()}, found {value}")
        return value

    parse.__name__ = "integer"  # what argparse calls the type in its own messages
    return parse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("grid", help="check and show microgrid descriptions")
    actions = parser.add_subparsers(dest="grid_command", metavar="ACTION", required=True)

    check = actions.add_parser("check", help="validate a microgrid description")
    check.add_argument("file", nargs="?", help=GRID_HELP)
    check.set_defaults(func=run_check)

    show = actions.add_parser("show", help="print the DGs, loads, lines and topology of a grid")
    show.add_argument("file", nargs="?", help=GRID_HELP)
    show.set_defaults(func=run_show)

    listing = actions.add_parser("list", help="list the grids shipped with dcmg-hil")
    listing.set_defaults(func=run_list)

    ranges = actions.add_parser(
        "ranges", help="print the range every number of a grid or scenario file must lie in"
    )
    ranges.set_defaults(func=run_ranges)

    gen = actions.add_parser(
        "generate", help="write a reproducible synthetic grid (meshed, realistic values)"
    )
    gen.add_argument(
        "--dgs", type=integer_in(DG_COUNT), required=True, help=f"number of DGs, an integer in {DG_COUNT}"
    )
    gen.add_argument(
        "--seed", type=integer_in(SEED), default=0, help="random seed (the same seed gives the same grid)"
    )
    gen.add_argument("--out", help="file to write (default: standard output)")
    _family_options(gen)
    gen.set_defaults(func=run_generate)


def _family_options(gen: argparse.ArgumentParser) -> None:
    """The corpus options of ``grid generate`` (physics/generate.py checks every value)."""
    gen.add_argument("--family", choices=FAMILIES, default="meshed", help="topology family (default: meshed)")
    gen.add_argument(
        "--lines",
        choices=tuple(LINE_CLASSES),
        default="lv",
        help="line class: " + ", ".join(f"{k} {r[0]}–{r[1]} Ω" for k, (r, _) in LINE_CLASSES.items()),
    )
    numbers = (
        ("--rating-spread", 1.5, f"largest over smallest rating, in {RATING_SPREAD}"),
        (
            "--reference-spread",
            0.0,
            f"per-DG references within ± this fraction of nominal, in {REFERENCE_SPREAD}",
        ),
        ("--band", 0.05, f"each DG's band: its reference ± this fraction, in {BAND}"),
        ("--nominal-V", 48.0, f"nominal voltage [V], in {NOMINAL_V}"),
        ("--vsc-headroom", 0.25, f"highest VSC command: reference × (1 + this), in {VSC_HEADROOM}"),
        ("--vsc-floor", 0.0, f"lowest VSC command: reference × this, in {VSC_FLOOR}"),
    )
    for flag, default, text in numbers:
        gen.add_argument(flag, type=float, default=default, help=f"{text} (default {default:g})")


def run_check(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.file)
    print(check_summary(grid))
    return 0


def run_show(args: argparse.Namespace) -> int:
    print(render_grid(resolve_grid(args.file)))
    return 0


def run_list(args: argparse.Namespace) -> int:  # noqa: ARG001 - set_defaults callback signature
    for name in builtin_grid_names():
        grid = resolve_grid(f"builtin:{name}")
        print(f"builtin:{name:<14} {grid.n_dg:>2} DGs {grid.n_line:>2} lines  {grid.description}")
    return 0


def run_ranges(args: argparse.Namespace) -> int:  # noqa: ARG001 - set_defaults callback signature
    from dcmg.physics.scenario import SCENARIO_RANGES

    rows = [("grid", key, str(rng)) for key, rng in GRID_RANGES.items()]
    rows += [("scenario", key, str(rng)) for key, rng in SCENARIO_RANGES.items()]
    print(format_table(["file", "number", "allowed (finite)"], rows))
    return 0


def run_generate(args: argparse.Namespace) -> int:
    from dcmg.atomic import write_atomic
    from dcmg.physics.generate import GenerateOptions, random_grid
    from dcmg.physics.grid import grid_to_toml

    options = GenerateOptions(
        family=args.family,
        lines=args.lines,
        rating_spread=args.rating_spread,
        reference_spread=args.reference_spread,
        band=args.band,
        nominal_V=args.nominal_V,
        vsc_headroom=args.vsc_headroom,
        vsc_floor=args.vsc_floor,
    )
    text = grid_to_toml(random_grid(args.dgs, seed=args.seed, options=options))
    if args.out:
        try:
            write_atomic(args.out, text.encode())
        except OSError as exc:
            raise DcmgError(
                f"--out {args.out}: cannot write the generated grid: {exc.strerror or exc}"
            ) from exc
    else:
        print(text, end="")
    return 0


def check_summary(grid: Grid) -> str:
    return (
        f"ok: grid {grid.name!r}: {grid.n_dg} DGs, {grid.n_line} lines, physically connected, "
        f"band {grid.voltage.min_V:g}–{grid.voltage.max_V:g} V; grid hash {grid_hash(grid)[:16]}"
    )


def render_grid(grid: Grid) -> str:
    """A readable multi-section description of a grid."""
    return "\n".join(
        [
            *_grid_header(grid),
            "",
            "DGs",
            _dg_table(grid),
            "",
            "Loads (ZIP, at each PCC)",
            _load_table(grid),
            "",
            "Lines (orientation defines the incidence matrix)",
            _line_table(grid),
            "",
            "Physical topology (neighbours)",
            *_topology(grid),
            "",
            "Design options",
            *_design_options(grid),
        ]
    )


def _grid_header(grid: Grid) -> list[str]:
    band = grid.voltage
    return [
        f"Grid {grid.name!r}" + (f" — {grid.description}" if grid.description else ""),
        f"  voltage band {band.min_V:g}–{band.max_V:g} V around {band.reference_V:g} V nominal; "
        f"converter supply {grid.vsc.supply_V:g} V",
        f"  grid hash {grid_hash(grid)}",
    ]


def _dg_table(grid: Grid) -> str:
    pn = grid.rated_current_A()
    rows = [
        (
            d.id,
            d.name,
            f"{d.R_t_ohm:.4g}",
            f"{d.L_t_H * 1e3:.4g}",
            f"{d.C_t_F * 1e3:.4g}",
            f"{d.rating_W:g}",
            f"{pn[k]:.3f}",
            f"{d.reference_V:g}",
            f"{d.vsc_min_V:g}–{d.vsc_max_V:g}",
        )
        for k, d in enumerate(grid.dg)
    ]
    return format_table(
        [
            "id",
            "name",
            "R_t [Ω]",
            "L_t [mH]",
            "C_t [mF]",
            "rating [W]",
            "P_n [A]",
            "V_ref [V]",
            "VSC [V]",
        ],
        rows,
    )


def _load_table(grid: Grid) -> str:
    rows = [
        (
            d.id,
            d.name,
            f"{1 / d.load.conductance_S:.4g}" if d.load.conductance_S > 0 else "—",
            f"{d.load.I_A:.4g}",
            f"{d.load.P_W:.4g}",
            _load_at_ref(d),
        )
        for d in grid.dg
    ]
    return format_table(["id", "name", "Z: R [Ω]", "I [A]", "P [W]", "total at V_ref [A]"], rows)


def _line_table(grid: Grid) -> str:
    rows = [
        (k, ln.name, f"DG{ln.from_dg}→DG{ln.to_dg}", f"{ln.R_ohm:.4g}", f"{ln.L_H * 1e3:.4g}")
        for k, ln in enumerate(grid.line, start=1)
    ]
    return format_table(["#", "name", "from→to", "R [Ω]", "L [mH]"], rows)


def _topology(grid: Grid) -> list[str]:
    neighbours = {d.id: [] for d in grid.dg}
    for ln in grid.line:
        neighbours[ln.from_dg].append(ln.to_dg)
        neighbours[ln.to_dg].append(ln.from_dg)
    return [f"  DG{i}: " + ", ".join(f"DG{j}" for j in sorted(js)) for i, js in neighbours.items()]


def _design_options(grid: Grid) -> list[str]:
    opts = grid.design
    return [
        f"  p_i = {opts.p_dg:g}, p̄_l = {opts.p_line:g}, γ̄ = {opts.gamma_bar:g}, graph = {opts.graph}, "
        f"c_γ = {opts.cost_gamma:g}, cost/distance = {opts.cost_distance:g}, "
        f"physical-link factor = {opts.physical_link_factor:g}",
        f"  control period T_s = {opts.control_period_s * 1e3:g} ms, "
        f"consensus period T_c = {opts.consensus_period_s * 1e3:g} ms",
    ]


def _load_at_ref(d) -> str:
    v = d.reference_V
    return f"{d.load.conductance_S * v + d.load.I_A + d.load.P_W / v:.4g}"
