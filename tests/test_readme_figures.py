"""The README's figures that a command prints deterministically are that command's output.

The README copies the table of ``dcmg compare --gains examples/paper_4dg`` (the default
grid and scenario, on the reference design kept in the repository) between two markers; this
test recomputes every row from those gain files and compares each cell within two units of
its last printed digit. The reference design, not a fresh one, because a design's discrete
choices (the anti-windup gain of each DG) can fall differently on another CPU's rounding,
and the rows move with them (measured: up to 30 %); the simulation of given gain files is
the same everywhere. The hard-graph row needs a second design and is left to
``dcmg compare`` itself.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from dcmg.physics.grid import builtin_grid, grid_hash
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.gain_files import load_gain_dir
from dcmg.simulation.comparison import COMPARED_RUNS, comparison_row
from dcmg.simulation.metrics import compute_metrics
from dcmg.simulation.reference import SimOptions, simulate

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
REFERENCE_GAINS = ROOT / "examples" / "paper_4dg"
"""The reference design of the built-in grid (``dcmg design --out examples/paper_4dg``)."""
BLOCK = re.compile(
    r"<!-- figures: dcmg compare --gains examples/paper_4dg[^>]*-->\n(.*?)<!-- end figures -->", re.S
)


def _cells(row: str) -> tuple[str, list[str]]:
    label, *numbers = (c.strip() for c in row.strip().strip("|").split("|"))
    return label, numbers


def readme_rows() -> dict[str, list[str]]:
    """label → the printed cells of each data row of the README's comparison table."""
    found = BLOCK.search(README.read_text(encoding="utf-8"))
    assert found, f"{README}: expected a '<!-- figures: dcmg compare … -->' block, found none"
    rows = [line for line in found.group(1).splitlines() if line.startswith("| ") and "---" not in line]
    return dict(_cells(r) for r in rows[1:])  # rows[0]: the header


def _close(printed: str, computed: str) -> bool:
    digits = len(printed.split(".")[1]) if "." in printed else 0
    return abs(float(printed) - float(computed)) <= 2 * 10.0**-digits


@pytest.fixture(scope="module")
def reference_gains():
    return load_gain_dir(builtin_grid(), REFERENCE_GAINS)


def test_the_reference_design_is_for_the_built_in_grid_and_certified(reference_gains):
    grid = builtin_grid()
    assert [g.node_id for g in reference_gains] == list(grid.dg_ids)
    assert {g.grid_hash for g in reference_gains} == {grid_hash(grid)}
    report = json.loads((REFERENCE_GAINS / "report.json").read_text(encoding="utf-8"))
    assert report["certificate"]["passed"] is True


@pytest.mark.parametrize(
    ("controller", "sharing", "label"), [r for r in COMPARED_RUNS if r[0] != "hard-graph"]
)
def test_readme_comparison_row_is_what_dcmg_compare_prints(reference_gains, controller, sharing, label):
    printed = readme_rows()
    assert label in printed, f"README comparison table: expected a row '{label}', found {sorted(printed)}"
    result = simulate(
        builtin_grid(),
        reference_gains,
        load_scenario("builtin:paper_10s"),
        SimOptions(controller=controller, sharing=sharing),
    )
    _, computed = _cells(comparison_row(label, compute_metrics(result)))
    assert all(_close(p, c) for p, c in zip(printed[label], computed, strict=True)), (
        f"README row '{label}': printed {printed[label]}, dcmg compare gives {computed}"
    )
