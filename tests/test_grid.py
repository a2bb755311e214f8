"""The microgrid description: the built-in grids load, and every invalid case is named."""

from __future__ import annotations

import math

import pytest

from dcmg.errors import DcmgError, GridConfigError
from dcmg.physics.grid import (
    builtin_grid,
    builtin_grid_names,
    grid_hash,
    load_grid,
    parse_grid,
    parse_grid_text,
    resolve_grid,
)


def test_builtin_default_matches_the_reference_table():
    grid = builtin_grid()
    assert grid.name == "paper_4dg"
    assert (grid.n_dg, grid.n_line) == (4, 4)
    dg1 = grid.dg[0]
    assert (dg1.R_t_ohm, dg1.L_t_H, dg1.C_t_F, dg1.rating_W) == (0.0499977, 0.0107169, 0.00246729, 800.0)
    assert dg1.load.conductance_S == pytest.approx(1 / 4.76188)
    assert (dg1.load.I_A, dg1.load.P_W) == (2.47912, 95.7629)
    assert [(ln.from_dg, ln.to_dg) for ln in grid.line] == [(1, 3), (2, 3), (2, 4), (3, 4)]
    # Grid-level defaults fill every DG.
    assert all((d.reference_V, d.vsc_min_V, d.vsc_max_V) == (48.0, 0.0, 60.0) for d in grid.dg)
    assert grid.rated_current_A() == pytest.approx((800 / 48, 1000 / 48, 800 / 48, 800 / 48))
    assert (grid.voltage.min_V, grid.voltage.max_V) == (45.6, 50.4)


def test_every_builtin_grid_is_valid():
    names = builtin_grid_names()
    assert {"paper_4dg", "meshed_6dg"} <= set(names)
    for name in names:
        assert resolve_grid(f"builtin:{name}").n_dg >= 2


def test_grid_is_frozen_and_hash_is_stable(default_grid_data):
    grid = builtin_grid()
    with pytest.raises(Exception, match="frozen"):
        grid.name = "other"
    assert grid_hash(grid) == grid_hash(parse_grid(default_grid_data))
    default_grid_data["design"]["graph"] = "hard"  # design options do not change the plant
    assert grid_hash(grid) == grid_hash(parse_grid(default_grid_data))
    default_grid_data["dg"][0]["R_t_ohm"] = 0.05
    assert grid_hash(grid) != grid_hash(parse_grid(default_grid_data))


def _expect(data: dict, *patterns: str) -> GridConfigError:
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "test.toml")
    text = str(info.value)
    assert "invalid microgrid description test.toml" in text
    for pattern in patterns:
        assert pattern in text, f"{pattern!r} not in:\n{text}"
    return info.value


@pytest.mark.parametrize(
    ("field", "allowed"),
    [
        ("R_t_ohm", "[1e-06, 1000] Ω"),
        ("L_t_H", "[1e-09, 10] H"),
        ("C_t_F", "[1e-09, 10] F"),
        ("rating_W", "[1, 1e+08] W"),
    ],
)
@pytest.mark.parametrize("value", [0.0, -0.5])
def test_non_positive_dg_parameter(default_grid_data, field, allowed, value):
    default_grid_data["dg"][1][field] = value
    unit = allowed.split()[-1]
    _expect(
        default_grid_data, f"[[dg]] #2 (id 2) {field}: expected a value in {allowed}, found {value} {unit}"
    )


@pytest.mark.parametrize(("field", "allowed"), [("R_ohm", "[1e-06, 1000] Ω"), ("L_H", "[1e-09, 10] H")])
def test_non_positive_line_parameter(default_grid_data, field, allowed):
    default_grid_data["line"][2][field] = -1.0
    unit = allowed.split()[-1]
    _expect(default_grid_data, f"[[line]] #3 (2→4) {field}: expected a value in {allowed}, found -1.0 {unit}")


def test_negative_load(default_grid_data):
    default_grid_data["dg"][0]["load"]["P_W"] = -10.0
    _expect(default_grid_data, "[[dg]] #1 (id 1) load.P_W: expected a value in [0, 1e+08] W, found -10.0 W")


def test_impedance_given_twice(default_grid_data):
    default_grid_data["dg"][0]["load"]["Y_S"] = 0.2
    _expect(default_grid_data, "give the impedance load as R_ohm or Y_S, not both")


def test_unknown_dg_in_line(default_grid_data):
    default_grid_data["line"][0]["to"] = 7
    _expect(default_grid_data, "[[line]] #1 (1→7): unknown DG id 7; expected one of [1, 2, 3, 4]")


def test_self_line(default_grid_data):
    default_grid_data["line"][1]["to"] = 2
    _expect(default_grid_data, "[[line]] #2 (2→2): a line must join two different DGs, found from = to = 2")


def test_duplicate_line_in_either_orientation(default_grid_data):
    default_grid_data["line"].append({"from": 3, "to": 1, "R_ohm": 0.02, "L_H": 0.01})
    _expect(
        default_grid_data, "[[line]] #5 (3→1): duplicate line, DGs 3 and 1 are already joined by [[line]] #1"
    )


def test_duplicate_dg_id(default_grid_data):
    default_grid_data["dg"][3]["id"] = 2
    _expect(default_grid_data, "[[dg]] #4 (id 2): id 2 is already used by [[dg]] #2")


def test_disconnected_physical_graph(default_grid_data):
    # Remove 1→3: DG1 is an island.
    del default_grid_data["line"][0]
    _expect(
        default_grid_data,
        "physical graph: expected all DGs connected by lines, found 2 separate parts: {1}; {2, 3, 4}",
    )


def test_vsc_limits_inverted(default_grid_data):
    default_grid_data["dg"][2]["vsc_min_V"] = 70.0
    _expect(
        default_grid_data,
        "[[dg]] #3 (id 3): VSC limits inverted: expected vsc_min_V < vsc_max_V, found vsc_min_V=70.0 V, vsc_max_V=60.0 V",
    )


def test_reference_outside_vsc_range(default_grid_data):
    default_grid_data["dg"][2]["vsc_max_V"] = 40.0
    _expect(
        default_grid_data, "expected reference_V inside the VSC command range (0.0, 40.0) V, found 48.0 V"
    )


def test_band_not_containing_reference(default_grid_data):
    default_grid_data["voltage"]["min_V"] = 48.5
    _expect(default_grid_data, "voltage band: expected reference_V inside [48.5, 50.4] V, found 48.0 V")


def test_band_inverted(default_grid_data):
    default_grid_data["voltage"]["max_V"] = 40.0
    _expect(default_grid_data, "voltage band: expected min_V < max_V, found min_V=45.6 V, max_V=40.0 V")


def test_dg_reference_outside_band(default_grid_data):
    default_grid_data["dg"][0]["reference_V"] = 52.0
    _expect(
        default_grid_data,
        "[[dg]] #1 (id 1): expected reference_V inside the voltage band [45.6, 50.4] V, found 52.0 V",
    )


@pytest.mark.parametrize(
    ("path", "expected"),
    [
        (("dg", 0, "C_t_F"), "[[dg]] #1 (id 1) C_t_F: missing required field"),
        (("line", 3, "L_H"), "[[line]] #4 (3→4) L_H: missing required field"),
        (("voltage",), "voltage: missing required field"),
        (("name",), "name: missing required field"),
    ],
)
def test_missing_fields(default_grid_data, path, expected):
    target = default_grid_data
    for key in path[:-1]:
        target = target[key]
    del target[path[-1]]
    _expect(default_grid_data, expected)


def test_wrong_types(default_grid_data):
    default_grid_data["dg"][0]["L_t_H"] = "ten millihenry"
    default_grid_data["design"]["graph"] = "medium"
    default_grid_data["line"][0]["from"] = [1]
    err = _expect(
        default_grid_data,
        "[[dg]] #1 (id 1) L_t_H: expected a number in [1e-09, 10] H, found 'ten millihenry' (str)",
        "design.graph: expected 'hard' or 'soft', found 'medium' (str)",
        "[[line]] #1 ([1]→3) from: expected an integer in [1, 64], found [1] (list)",
    )
    assert len(err.problems) == 3  # every problem at once, not one per run


def test_unknown_keys(default_grid_data):
    default_grid_data["dg"][0]["capacitance"] = 1e-3
    default_grid_data["colour"] = "blue"
    _expect(default_grid_data, "[[dg]] #1 (id 1): unknown key 'capacitance'", "file: unknown key 'colour'")


def test_consensus_period_must_be_a_multiple(default_grid_data):
    default_grid_data["design"]["consensus_period_s"] = 0.0025
    _expect(
        default_grid_data, "design: expected consensus_period_s to be a whole multiple of control_period_s"
    )


def test_not_toml():
    with pytest.raises(GridConfigError, match=r"invalid microgrid description x\.toml: not valid TOML"):
        parse_grid_text("name = \n", "x.toml")


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(GridConfigError, match=r"nope\.toml: file not found"):
        load_grid(missing)


def test_unknown_builtin():
    with pytest.raises(GridConfigError, match=r"no built-in grid of that name; expected one of \["):
        resolve_grid("builtin:mars")


def test_errors_are_project_errors_and_value_errors():
    assert issubclass(GridConfigError, DcmgError)
    assert issubclass(GridConfigError, ValueError)


def test_load_round_trip_from_file(tmp_path):
    src = tmp_path / "g.toml"
    src.write_text(
        """
name = "two"
[voltage]
reference_V = 24.0
min_V = 22.8
max_V = 25.2
[[dg]]
id = 1
R_t_ohm = 0.1
L_t_H = 0.002
C_t_F = 0.001
rating_W = 240
load = { Y_S = 0.1, P_W = 10 }
[[dg]]
id = 2
R_t_ohm = 0.1
L_t_H = 0.002
C_t_F = 0.001
rating_W = 120
vsc_max_V = 30
[[line]]
from = 2
to = 1
R_ohm = 0.2
L_H = 0.001
""",
        encoding="utf-8",
    )
    grid = load_grid(src)
    assert grid.dg[1].vsc_max_V == 30.0 and grid.dg[0].vsc_max_V == 60.0
    assert grid.dg[1].load.conductance_S == 0.0
    assert grid.line[0].name == "DG2-DG1"
    assert math.isclose(grid.rated_current_A()[0], 10.0)


def test_load_envelope_below_the_nominal_power_is_refused(default_grid_data):
    default_grid_data.setdefault("design", {})["load_envelope"] = {"power_max": 0.5}
    _expect(default_grid_data, "power_max", "0.5")


def test_numpy_numbers_are_plain_numbers(default_grid_data):
    import numpy as np

    default_grid_data["dg"][0]["id"] = np.int64(1)
    default_grid_data["dg"][0]["C_t_F"] = np.float32(0.0025)
    default_grid_data["line"][0]["from"] = np.int64(1)
    grid = parse_grid(default_grid_data)
    assert type(grid.dg[0].id) is int and type(grid.dg[0].C_t_F) is float
    default_grid_data["dg"][0]["C_t_F"] = np.float64("nan")
    _expect(
        default_grid_data,
        "[[dg]] #1 (id 1) C_t_F: expected a value in [1e-09, 10] F, found np.float64(nan) F",
    )


def test_booleans_and_strings_are_not_numbers(default_grid_data):
    default_grid_data["dg"][0]["rating_W"] = True
    default_grid_data["dg"][1]["rating_W"] = "800"
    _expect(
        default_grid_data,
        "[[dg]] #1 (id 1) rating_W: expected a number in [1, 1e+08] W, found True (bool)",
        "[[dg]] #2 (id 2) rating_W: expected a number in [1, 1e+08] W, found '800' (str)",
    )


def test_with_design_validates_the_changed_grid():
    from dcmg.physics.grid import with_design

    grid = builtin_grid()
    hard = with_design(grid, graph="hard")
    assert hard.design.graph == "hard" and grid_hash(hard) == grid_hash(grid)
    with pytest.raises(GridConfigError, match="whole multiple of control_period_s"):
        with_design(grid, consensus_period_s=0.0025)
    with pytest.raises(
        GridConfigError, match=r"design\.gamma_bar: expected a value in \[1e-06, 1e\+09\], found inf"
    ):
        with_design(grid, gamma_bar=math.inf)


def test_ranges_print_and_state_their_bounds(capsys):
    from dcmg.cli import main
    from dcmg.physics.grid import GRID_RANGES, Range
    from dcmg.physics.scenario import SCENARIO_RANGES

    assert main(["grid", "ranges"]) == 0
    out = capsys.readouterr().out
    for key, rng in [*GRID_RANGES.items(), *SCENARIO_RANGES.items()]:
        assert any(key in line and line.rstrip().endswith(str(rng)) for line in out.splitlines()), key
    volts = Range(0.0, 1500.0, "V", low_open=True)
    assert str(volts) == "(0, 1500] V" and volts.expected() == "a value in (0, 1500] V"
    assert [volts.contains(v) for v in (0.0, 1e-9, 1500.0, 1500.1, math.nan, math.inf, True, "1")] == [
        False,
        True,
        True,
        False,
        False,
        False,
        False,
        False,
    ]
    ids = Range(1, 64, integer=True)
    assert str(ids) == "[1, 64]" and [ids.contains(v) for v in (1, 64, 65, 2.0)] == [True, True, False, False]
