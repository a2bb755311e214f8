"""Start fast: the entry point, the light subcommands and a node process import neither the
designer's solver (cvxpy), the viewer (rerun) nor matplotlib; every option says what it does."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

HEAVY = ("cvxpy", "rerun", "matplotlib")
#: What a node process has no use for: the designer, the simulator, the plant model, scipy,
#: and numba with LLVM (a node runs the control law as Python; numba alone would load
#: scipy.linalg for its LAPACK bindings as the first kernel runs).
NOT_IN_A_NODE = (
    *HEAVY,
    "numba",
    "llvmlite",
    "scipy",
    "dcmg.design",
    "dcmg.simulation",
    "dcmg.physics.plant",
    "dcmg.physics.operating_point",
    "dcmg.cli.up",
    "dcmg.cli.simulate",
)

PROBE = """
import json, sys
{body}
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


def _heavy_after(body: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", PROBE.format(body=body, heavy=heavy)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


LIGHT = """
import contextlib, io
import dcmg.cli
# what a `dcmg node` process imports before it runs
import dcmg.cli.node, dcmg.firmware_sim.node, dcmg.runtime.loopback
for argv in (["--help"], ["up", "--help"], ["log", "--help"], ["grid", "list"]):
    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):
        dcmg.cli.main(argv)
"""


def test_light_commands_leave_the_heavy_packages_out():
    # One process for all of them: each step only adds modules, so none of them took one.
    assert _heavy_after(LIGHT) == []


NODE = """
import sys
from dcmg.cli import build_parser
# everything `dcmg node …` imports and runs before it opens its buses
args = build_parser(["node", "--id", "1", "--gains", "g.json"]).parse_args(["node", "--id", "1", "--gains", "g.json"])
assert args.func.__module__ == "dcmg.cli.node", args.func
import dcmg.firmware_sim.node, dcmg.runtime.loopback
from dcmg.firmware_sim.control_law import LawParams, LawState, step
# one tick of the law, as a running node computes it
params = LawParams(48.0, 10.0, 48.5, 20.0, -0.5, -1.0, -40.0, 1.0, 0.0, 96.0, 1e-3, 2.4, ((2, 1.0),), ((2, 0.5, 3.0),), 1)
step(params, LawState(), 47.9, 12.0, {2: 0.4, 1: 0.5})
"""


def test_a_node_process_imports_only_what_a_node_needs():
    assert _heavy_after(NODE, NOT_IN_A_NODE) == []


PLANT = """
from dcmg.cli import build_parser
args = build_parser(["plant", "--gains", "g"]).parse_args(["plant", "--gains", "g"])
assert args.func.__module__ == "dcmg.cli.plant", args.func
import dcmg.runtime.plant_process, dcmg.runtime.loopback
"""


def test_a_plant_process_imports_no_simulator_and_no_designer():
    """The plant needs the grid's model (scipy, numba), not the reference simulation, its
    metrics and plots, nor the designer."""
    assert _heavy_after(PLANT, (*HEAVY, "dcmg.simulation", "dcmg.design", "dcmg.cli.simulate")) == []


def test_grid_list_imports_no_numerics():
    """Listing the shipped grids validates their descriptions, nothing more: numpy is
    imported where a grid is generated, numba where a kernel runs."""
    body = "from dcmg.cli import main; main(['grid', 'list'])"
    assert _heavy_after(body, ("numpy", "numba", "scipy")) == []


def test_a_node_loads_the_dbc_from_its_cache(tmp_path, monkeypatch):
    """The parsed DBC is kept in a cache keyed by the DBC's hash: a later process reads it
    instead of parsing, a damaged or foreign cache file is parsed anew, and both give the
    same database."""
    import pickle

    import cantools

    from dcmg.contract import wire

    def no_parse(*_args, **_kwargs):
        raise AssertionError("the DBC was parsed although the cache holds it")

    monkeypatch.setenv("DCMG_CACHE_DIR", str(tmp_path))
    wire._load.cache_clear()
    parsed = wire.Wire().db.as_dbc_string()
    (cached,) = tmp_path.glob("dbc-*.pickle")
    wire._load.cache_clear()
    with monkeypatch.context() as m:
        m.setattr(cantools.database, "load_file", no_parse)
        assert wire.Wire().db.as_dbc_string() == parsed
    cached.write_bytes(cached.read_bytes()[:100])  # cut short: parsed again and rewritten
    wire._load.cache_clear()
    assert wire.Wire().db.as_dbc_string() == parsed
    key = pickle.loads(cached.read_bytes())[0]
    assert wire._cached(cached, key) is not None and wire._cached(cached, "another DBC's key") is None
    wire._load.cache_clear()


def test_a_subcommand_parser_imports_only_its_own_module():
    assert (
        _heavy_after(
            "from dcmg.cli import build_parser; build_parser(['grid', 'list'])",
            ("dcmg.cli.up", "dcmg.cli.node", "numba"),
        )
        == []
    )


def test_the_listed_help_lines_are_the_ones_the_modules_register():
    from dcmg.cli import COMMANDS, build_parser

    full = build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    registered = {c.dest: c.help for c in sub._choices_actions}
    assert registered == {name: help_line for name, (_, help_line) in COMMANDS.items()}


def test_the_probe_sees_a_heavy_import():
    assert _heavy_after("import dcmg.design.local") == ["cvxpy"]


def _options(parser: argparse.ArgumentParser, path: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield path, action


MINE = ("up", "demo", "plant", "design", "simulate", "compare", "log", "deploy", "nodes", "report", "dbc")


def test_every_option_of_these_subcommands_has_help():
    from dcmg.cli import build_parser

    missing = [
        f"{path} {'/'.join(a.option_strings) or a.dest}"
        for path, a in _options(build_parser(), "dcmg")
        if path.split()[1:2] and path.split()[1] in MINE and not a.help
    ]
    assert missing == []


def test_deploy_offers_no_hil_options():
    from dcmg.cli import build_parser

    for name in ("deploy", "nodes"):
        options = {
            o
            for path, a in _options(build_parser(), "dcmg")
            if path == f"dcmg {name}"
            for o in a.option_strings
        }
        assert "--channel" in options and not {o for o in options if o.startswith("--hil")}, name


def test_the_launchers_metrics_of_a_small_grid_load_no_numba():
    """After a run the launcher computes the forced band exits (a few held periods of the
    plant): as Python up to PYTHON_UP_TO_DGS DGs, so `dcmg up` loads no compiler for them."""
    body = (
        "from dcmg.physics.grid import builtin_grid\n"
        "from dcmg.physics.scenario import load_scenario\n"
        "from dcmg.physics.reach import forced_band_exits\n"
        "from dcmg.physics.model import grid_arrays\n"
        "from dcmg.physics.operating_point import solve_operating_point\n"
        "grid = builtin_grid()\n"
        "op = solve_operating_point(grid_arrays(grid), grid.voltage.min_V, grid.voltage.max_V)\n"
        "exits = forced_band_exits(grid, load_scenario('builtin:paper_10s'), op.V_ref_V)\n"
        "assert exits == (1.0, 4.0, 7.0), exits"
    )
    assert _heavy_after(body, ("numba", "llvmlite")) == []
