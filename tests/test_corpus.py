"""The generated grid corpus: families, spreads, option checks, and one design per family."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.cli import main
from dcmg.design.pipeline import operating_point, run_design, within_command_range
from dcmg.errors import GridConfigError
from dcmg.physics.generate import LINE_CLASSES, GenerateOptions, admits_operating_point, random_grid
from dcmg.physics.grid import load_grid
from dcmg.physics.model import grid_arrays
from dcmg.simulation.certificate import certify

WIDE = GenerateOptions(
    family="meshed", lines="wide", rating_spread=10.0, reference_spread=0.03, vsc_floor=0.2, vsc_headroom=0.4
)


@pytest.mark.parametrize(("family", "lines_of"), [("radial", lambda n: n - 1), ("ring", lambda n: n)])
def test_trees_and_rings_have_their_line_count(family, lines_of) -> None:
    for n in (4, 9, 33):
        grid = random_grid(n, seed=n, options=GenerateOptions(family=family))
        assert grid.n_line == lines_of(n)


def test_a_mesh_is_a_ring_with_chords() -> None:
    grid = random_grid(16, seed=2, options=GenerateOptions(family="mesh"))
    assert grid.n_line == 16 + 4
    ring = {frozenset((k, k % 16 + 1)) for k in range(1, 17)}
    assert ring <= {frozenset((ln.from_dg, ln.to_dg)) for ln in grid.line}


@pytest.mark.parametrize("lines", sorted(LINE_CLASSES))
def test_line_impedances_stay_in_their_class(lines: str) -> None:
    (r_lo, r_hi), (l_lo, l_hi) = LINE_CLASSES[lines]
    for n, scale in ((8, 1.0), (40, 0.2)):  # beyond 8 DGs the sections shrink ×8/N
        grid = random_grid(n, seed=5, options=GenerateOptions(family="mesh", lines=lines))
        R = np.array([ln.R_ohm for ln in grid.line]) / scale
        L = np.array([ln.L_H for ln in grid.line]) / scale
        assert r_lo * (1 - 1e-12) <= R.min() and R.max() <= r_hi * (1 + 1e-12)
        assert l_lo * (1 - 1e-12) <= L.min() and L.max() <= l_hi * (1 + 1e-12)


def test_the_wide_class_spans_milliohms_to_ohms() -> None:
    R = np.array([ln.R_ohm for s in range(8) for ln in random_grid(8, seed=s, options=WIDE).line])
    L = np.array([ln.L_H for s in range(8) for ln in random_grid(8, seed=s, options=WIDE).line])
    assert R.min() < 0.005 and R.max() > 0.5
    assert L.min() < 5e-6 and L.max() > 2e-3


def test_ratings_references_and_vsc_limits_follow_the_options() -> None:
    grid = random_grid(32, seed=7, options=WIDE)
    ratings = np.array([d.rating_W for d in grid.dg])
    refs = np.array([d.reference_V for d in grid.dg])
    assert 3.0 < ratings.max() / ratings.min() <= 10.0
    assert np.all(np.abs(refs / 48.0 - 1.0) <= 0.03) and np.ptp(refs) > 1.0
    assert all(d.vsc_min_V == pytest.approx(0.2 * d.reference_V) for d in grid.dg)
    assert all(1.3 * d.reference_V <= d.vsc_max_V <= 1.5 * d.reference_V for d in grid.dg)
    for d in grid.dg:  # every DG's own band (its reference ± 5 %) lies in the grid's band
        assert grid.voltage.min_V <= 0.95 * d.reference_V and 1.05 * d.reference_V <= grid.voltage.max_V


def test_the_default_family_is_the_old_generator() -> None:
    assert random_grid(8, seed=1) == random_grid(8, seed=1, options=GenerateOptions())


def test_every_bad_option_is_reported_at_once() -> None:
    bad = GenerateOptions(family="star", lines="copper", rating_spread=0.5, band=float("nan"), nominal_V=5.0)
    with pytest.raises(GridConfigError) as err:
        random_grid(4, seed=0, options=bad)
    text = str(err.value)
    for part in (
        "family: expected one of meshed, radial, ring, mesh, found 'star'",
        "lines: expected one of",
        "rating_spread: expected a value in [1, 100], found 0.5",
        "band: expected a value in [0.01, 0.2], found nan",
        "nominal_V: expected a value in [12, 1500] V, found 5.0",
    ):
        assert part in text


def test_grid_generate_writes_a_family(tmp_path, capsys) -> None:
    out = tmp_path / "g.toml"
    args = ["grid", "generate", "--dgs", "10", "--seed", "3", "--family", "radial", "--lines", "cable"]
    assert main([*args, "--nominal-V", "380", "--rating-spread", "10", "--out", str(out)]) == 0
    grid = load_grid(out)
    assert grid.n_line == 9 and grid.voltage.reference_V == 380.0
    assert main(["grid", "generate", "--dgs", "4", "--band", "0.5", "--vsc-floor", "2"]) == 2
    err = capsys.readouterr().err
    assert "band: expected a value in [0.01, 0.2], found 0.5" in err
    assert "vsc_floor: expected a value in [0, 0.9], found 2.0" in err


def test_a_grid_beyond_the_wire_s_voltage_range_is_refused_by_name() -> None:
    from dcmg.errors import InfeasibleDesign
    from dcmg.physics.generate import family_grid

    grid = family_grid(4, 3, GenerateOptions(nominal_V=380.0))
    with pytest.raises(InfeasibleDesign, match=r"voltage band 361 … 399 V; expected within the CAN command"):
        run_design(grid)


FAMILY_GRIDS = [
    # headroom 0.25 (±20 %): every VSC limit within the wire's 65 V command range, so the grid is
    # designed with its own limits (beyond the range the designer clips them, with a warning)
    pytest.param(
        GenerateOptions(family="ring", lines="lv", rating_spread=10.0, vsc_headroom=0.25), id="ring"
    ),
    pytest.param(GenerateOptions(family="radial", lines="cable", rating_spread=5.0), id="radial"),
    # mesh and meshed-wide were marked as a designer limit (global LMI infeasible) until the
    # whole-network certificate and the envelope corners (issue #16): they certify now
    pytest.param(GenerateOptions(family="mesh", lines="stiff", rating_spread=10.0), id="mesh"),
    pytest.param(WIDE, id="meshed-wide"),
]


@pytest.mark.parametrize("options", FAMILY_GRIDS)
def test_one_grid_of_each_family_designs_and_certifies(options: GenerateOptions) -> None:
    result = run_design(random_grid(4, seed=1, options=options))
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


def test_a_grid_without_a_stable_bandwidth_over_its_envelope_backs_off_to_a_smaller_one() -> None:
    """Found by benchmarks/corpus.py: on a 16-DG low-voltage ring no voltage-loop bandwidth
    keeps the sampled loop stable at the heavy end of the default envelope (Z loads off, CPLs
    ×2), and the design used to stop there. It now narrows the envelope (docs/theory.md, "Before
    the layer"), says so, and the narrower design certifies over what it claims."""
    from dcmg.design.pipeline import LOCAL_ENVELOPE_SHARES, narrowed

    grid = random_grid(
        16, seed=1, options=GenerateOptions(family="ring", lines="lv", rating_spread=10.0, vsc_headroom=0.6)
    )
    result = run_design(grid)
    env = result.certified_envelope
    assert env != grid.design.load_envelope
    assert env in [narrowed(grid.design.load_envelope, s) for s in LOCAL_ENVELOPE_SHARES]
    [note] = [w for w in result.warnings if w.startswith("load envelope:")]
    assert "no voltage-loop bandwidth" in note and str(env) in note
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


def test_a_draw_without_operating_point_gets_shorter_lines() -> None:
    # meshed/wide, 16 DGs, seed 2: as drawn, DG2's upper bound and DG9's lower bound are
    # 1.05 V apart at the smallest admissible sharing ratio (no controller can meet it)
    grid = random_grid(16, seed=2, options=WIDE)
    assert admits_operating_point(grid)
    assert "lines ×0.5 of the draw" in grid.description
    # its operating point sits on DG9's lower bound: inside it exactly, not picovolts below
    # (the root's rounding did that once, and the CPL sector refused the design)
    arrays, _ = within_command_range(grid, grid_arrays(grid))
    op = operating_point(grid, arrays, tuple(d.name for d in grid.dg), "printed")
    assert op.sharing_ratio == op.sharing_interval[0]
    assert grid.voltage.min_V <= op.V_ref_V.min() and op.V_ref_V.max() <= grid.voltage.max_V
    drawn = random_grid(16, seed=1, options=WIDE)  # a draw that admits one is left as it was
    assert admits_operating_point(drawn) and "of the draw" not in drawn.description


@pytest.mark.parametrize("family", ["radial", "ring", "mesh", "meshed"])
def test_every_generated_grid_admits_an_operating_point(family: str) -> None:
    for n in (4, 16, 64):
        for seed in (1, 2):
            options = GenerateOptions(family=family, lines="wide", rating_spread=10.0, reference_spread=0.03)
            assert admits_operating_point(random_grid(n, seed=seed, options=options)), (family, n, seed)
