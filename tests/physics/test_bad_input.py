"""Bad input to the grid, scenario and generator: a clean, complete error every time.

Every number of :data:`GRID_RANGES` and :data:`SCENARIO_RANGES` is tried with NaN, ±inf and
values just outside its range, through ``dcmg grid check`` in-process (status 2, one
``error:`` line naming the item, the range and what was found, no traceback) or through the
scenario parser; hypothesis searches further. The probes that once crashed or passed are
pinned one by one, and grids from the literature's whole range must still load.
"""

from __future__ import annotations

import contextlib
import io
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dcmg.cli import main
from dcmg.errors import GridConfigError, ScenarioError
from dcmg.physics.generate import DG_COUNT, random_grid
from dcmg.physics.grid import (
    GRID_RANGES,
    MAX_DG_ID,
    MAX_TOML_BYTES,
    MAX_TOML_DEPTH,
    Range,
    builtin_grid,
    builtin_grid_names,
    grid_to_toml,
    load_grid,
    parse_grid,
    parse_grid_text,
    shown,
)
from dcmg.physics.scenario import SCENARIO_RANGES, check_against, load_scenario, parse_scenario

HYPOTHESIS = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])


def default_data() -> dict:
    text = resources.files("dcmg.physics.grids").joinpath("paper_4dg.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """``dcmg ARGV`` in-process: (exit status, stdout, stderr); argparse's exit is a status too."""
    try:
        status = main(list(argv))
    except SystemExit as exc:
        status = exc.code
    out, err = capsys.readouterr()
    return status, out, err


def grid_check(capsys: pytest.CaptureFixture[str], path: Path) -> tuple[int, str]:
    """``dcmg grid check PATH``: (exit status, stderr)."""
    status, _, err = run_cli(capsys, "grid", "check", str(path))
    return status, err


def assert_clean_error(status: int, err: str, *patterns: str) -> None:
    assert status == 2, err
    assert "error: " in err and "Traceback" not in err, err
    for pattern in patterns:
        assert pattern in err, f"{pattern!r} not in:\n{err}"


# Where each range's quantity sits in the default grid and in a base scenario ------------------


def grid_site(key: str) -> list[Any]:
    """A concrete location of the quantity ``key`` (DG #2, line #3, or the section)."""
    parts = key.split(".")
    if parts[0] == "dg":
        return ["dg", 1, *parts[1:], *([0] if key == "dg.position" else [])]
    if parts[0] == "line":
        return ["line", 2, *parts[1:]]
    return parts


def put(data: dict, path: list[Any], value: Any) -> dict:
    node = data
    for key in path[:-1]:
        node = node.setdefault(key, {}) if isinstance(key, str) else node[key]
    node[path[-1]] = value
    if path[-2:] == ["load", "Y_S"]:
        del node["R_ohm"]  # one impedance form at a time
    return data


def grid_with(key: str, value: Any) -> dict:
    return put(default_data(), grid_site(key), value)


def outside(rng: Range) -> list[Any]:
    """Values every range must refuse: just below, far above, and what is not a number."""
    if rng.integer:
        return [int(rng.low) - 1, int(rng.high) + 1, 10**30, 1.5, True]
    below = rng.low if rng.low_open else (rng.low / 10 if rng.low > 0 else rng.low - 1.0)
    if rng.low < 0:
        below = rng.low * 10
    return [math.nan, math.inf, -math.inf, below, rng.high * 10 + 1, 1e300]


def location_text(path: list[Any]) -> str:
    """How the message names the quantity after its item label: ``load.P_W``, ``position[0]``."""
    if path[0] in ("dg", "line"):
        path = path[2:]
    text = ""
    for key in path:
        text += f"[{key}]" if isinstance(key, int) else (("." if text else "") + key)
    return text


GRID_CASES = [(key, value) for key, rng in GRID_RANGES.items() for value in outside(rng)]


@pytest.mark.parametrize(("key", "value"), GRID_CASES, ids=[f"{k}={v!r}" for k, v in GRID_CASES])
def test_every_grid_number_outside_its_range_is_named(tmp_path, capsys, key, value):
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(grid_with(key, value)), encoding="utf-8")
    status, out, err = run_cli(capsys, "grid", "check", str(path))
    assert_clean_error(
        status,
        err,
        f"error: invalid microgrid description {path}",
        f"{location_text(grid_site(key))}: expected {GRID_RANGES[key].expected()}, found {shown(value)}",
    )
    assert out == ""
    if key.startswith(("dg.", "line.")):
        assert ("[[dg]] #2" if key.startswith("dg.") else "[[line]] #3") in err


def scenario_base() -> dict:
    event = {"t_s": 1.0, "dgs": [1], "I": 1.0, "line": 1, "line_action": "trip"}
    event |= {"disturbance_A": 1.0, "disturbance_s": 0.1}
    return {"name": "base", "duration_s": 2.0, "initial": {"Z": 1.0, "I": 0.0, "P": 0.0}, "event": [event]}


def scenario_site(key: str) -> list[Any]:
    parts = key.split(".")
    if parts[0] == "event":
        return ["event", 0, *parts[1:], *([0] if key == "event.dgs" else [])]
    return parts


SCENARIO_CASES = [(key, value) for key, rng in SCENARIO_RANGES.items() for value in outside(rng)]


@pytest.mark.parametrize(("key", "value"), SCENARIO_CASES, ids=[f"{k}={v!r}" for k, v in SCENARIO_CASES])
def test_every_scenario_number_outside_its_range_is_named(tmp_path, key, value):
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(put(scenario_base(), scenario_site(key), value)), encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, builtin_grid())
    text = str(info.value)
    assert text.startswith(f"invalid scenario {path}:"), text
    rng = SCENARIO_RANGES[key]
    if key == "event.dgs":
        assert f'event.0.dgs: expected "all" or a non-empty list of DG ids, each {rng.expected()}' in text
    else:
        dotted = ".".join(str(p) for p in scenario_site(key))
        assert f"{dotted}: " in text and f"(found {shown(value)}); expected {rng.expected()}" in text, text


def test_the_corpus_is_large():
    assert len(GRID_CASES) + len(SCENARIO_CASES) >= 150


# Hypothesis: anything outside a range, anywhere; anything inside an independent one ----------


def _refused_by(rng: Range) -> st.SearchStrategy[Any]:
    numbers = st.integers() if rng.integer else st.floats(allow_nan=True, allow_infinity=True)
    return st.one_of(numbers.filter(lambda v: not rng.contains(v)), st.text(max_size=8), st.booleans())


@HYPOTHESIS
@given(st.data())
def test_hypothesis_any_refused_grid_value_is_named(data):
    key = data.draw(st.sampled_from(sorted(GRID_RANGES)))
    value = data.draw(_refused_by(GRID_RANGES[key]))
    with pytest.raises(GridConfigError) as info:
        parse_grid(grid_with(key, value), "h.toml")
    assert any(location_text(grid_site(key)) + ": expected" in p for p in info.value.problems)
    assert any(f"found {shown(value)}" in p for p in info.value.problems)


#: Quantities no cross-field rule ties to another: any value inside the range must load.
INDEPENDENT = sorted(
    k
    for k in GRID_RANGES
    if not k.startswith(("voltage.", "vsc.m", "dg.reference", "dg.vsc", "dg.id", "line.from", "line.to"))
    and not k.endswith("period_s")
)


@HYPOTHESIS
@given(st.data())
def test_hypothesis_any_value_inside_an_independent_range_loads(data):
    key = data.draw(st.sampled_from(INDEPENDENT))
    rng = GRID_RANGES[key]
    value = data.draw(st.floats(rng.low, rng.high, exclude_min=rng.low_open))
    grid = parse_grid(grid_with(key, value), "h.toml")
    dumped = grid.model_dump(by_alias=True)
    node: Any = dumped
    for part in grid_site(key):
        node = node[part]
    assert node == value


@HYPOTHESIS
@given(st.text(max_size=300))
def test_hypothesis_any_text_is_a_grid_or_a_grid_error(text):
    try:
        parse_grid_text(text, "fuzz.toml")
    except GridConfigError as exc:
        assert str(exc).startswith("invalid microgrid description fuzz.toml")


_JUNK = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=12,
)


@HYPOTHESIS
@given(st.sampled_from(sorted(GRID_RANGES)), _JUNK)
def test_hypothesis_junk_in_place_of_a_number_is_a_grid_error_or_valid(key, junk):
    try:
        parse_grid(grid_with(key, junk), "junk.toml")
    except GridConfigError as exc:
        assert exc.problems


@HYPOTHESIS
@given(st.integers().filter(lambda n: not DG_COUNT.contains(n)))
def test_hypothesis_generate_refuses_any_count_outside_its_range(n):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as info:
        main(["grid", "generate", f"--dgs={n}"])
    assert info.value.code == 2
    assert f"error: argument --dgs: expected an integer in [2, {MAX_DG_ID}], found {n}" in err.getvalue()


@HYPOTHESIS
@given(st.data())
def test_hypothesis_any_refused_scenario_value_is_reported(data):
    key = data.draw(st.sampled_from(sorted(SCENARIO_RANGES)))
    value = data.draw(_refused_by(SCENARIO_RANGES[key]))
    with pytest.raises(ScenarioError, match=r"invalid scenario h\.toml:"):
        parse_scenario(put(scenario_base(), scenario_site(key), value), "h.toml")


# The probes that once crashed or passed ------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "probe.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    "tail",
    [
        pytest.param("x = " + "[" * 5000 + "]" * 5000, id="arrays"),
        pytest.param("x = " + "{a = " * 3000 + "1" + "}" * 3000, id="inline tables"),
        pytest.param("[" + ".".join(["a"] * 500) + "]\nb = 1", id="a table header"),
        pytest.param(".".join(["d"] * 500) + " = 1", id="dotted keys"),
    ],
)
def test_deep_nesting_names_the_limit(tmp_path, capsys, tail):
    path = write(tmp_path, tomli_w.dumps(default_data()) + "\n" + tail + "\n")
    status, _, err = run_cli(capsys, "grid", "check", str(path))
    assert_clean_error(status, err, f"nested too deeply: expected at most {MAX_TOML_DEPTH} levels")


BRACKETS = "[" * 50 + "{" * 50


@pytest.mark.parametrize(
    "line",
    [
        f'description = "{BRACKETS}\\"{BRACKETS}"',
        f"description = '{BRACKETS}'",
        f'description = """\n{BRACKETS}\\"""{BRACKETS}\n"""',
        f"description = '''{BRACKETS}'''",
        f'description = "" # {BRACKETS}',
    ],
)
def test_brackets_inside_strings_and_comments_do_not_count(line):
    text = default_toml().replace(
        'description = "Islanded 4-DG / 4-line DC microgrid of the dissipativity co-design paper"', line
    )
    assert parse_grid_text(text).description == tomllib.loads(line)["description"]


def test_too_large_file_names_the_limit(tmp_path, capsys):
    path = write(tmp_path, tomli_w.dumps(default_data()) + "#" * MAX_TOML_BYTES + "\n")
    status, _, err = run_cli(capsys, "grid", "check", str(path))
    assert_clean_error(status, err, f"too large: expected at most {MAX_TOML_BYTES} bytes")
    with pytest.raises(GridConfigError, match=f"too large: expected at most {MAX_TOML_BYTES} bytes, found"):
        parse_grid_text("#" * (MAX_TOML_BYTES + 1))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"design": {"consensus_period_s": math.inf}}, "design.consensus_period_s: expected a value in"),
        (
            {"design": {"gamma_bar": math.inf}},
            "design.gamma_bar: expected a value in [1e-06, 1e+09], found inf",
        ),
        ({"vsc": {"max_V": math.inf}}, "vsc.max_V: expected a value in [0, 3000] V, found inf V"),
        ({"voltage": {"min_V": math.nan}}, "voltage.min_V: expected a value in (0, 1500] V, found nan V"),
    ],
)
def test_probe_infinite_options(tmp_path, capsys, edit, message):
    data = default_data()
    for section, fields in edit.items():
        data[section] |= fields
    path = write(tmp_path, tomli_w.dumps(data))
    assert_clean_error(*grid_check(capsys, path), message)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ("C_t_F = inf", "[[dg]] #1 (id 1) C_t_F: expected a value in [1e-09, 10] F, found inf F"),
        ("C_t_F = 1e-300", "found 1e-300 F"),
        ("C_t_F = 1e300", "found 1e+300 F"),
    ],
)
def test_probe_design_refuses_the_grid_before_any_solver(tmp_path, capsys, edit, message):
    text = default_toml().replace("C_t_F = 0.00246729", edit, 1)
    out = tmp_path / "design"
    status, _, err = run_cli(capsys, "design", str(write(tmp_path, text)), "--out", str(out), "--quiet")
    assert_clean_error(status, err, message)
    assert not out.exists()  # nothing certified, nothing written


def test_probe_a_single_vsc_limit_default_is_reported_once():
    data = default_data()
    data["vsc"]["max_V"] = math.inf  # the default of every DG
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "v.toml")
    assert info.value.problems == ["vsc.max_V: expected a value in [0, 3000] V, found inf V"]


def test_probe_nan_position(tmp_path, capsys):
    text = default_toml().replace("position = [0.0763, 0.9780]", "position = [nan, 0.9780]")
    status, _, err = run_cli(capsys, "grid", "check", str(write(tmp_path, text)))
    assert_clean_error(
        status, err, "[[dg]] #1 (id 1) position[0]: expected a value in [-1e+06, 1e+06], found nan"
    )


@pytest.mark.parametrize("dgs", ["1", "0", "-3", "2000000000", "65", "x", "2.5", ""])
def test_probe_generate_dg_count(capsys, dgs):
    status, out, err = run_cli(capsys, "grid", "generate", f"--dgs={dgs}")
    shown_value = dgs if dgs.lstrip("-").isdigit() else repr(dgs)
    assert_clean_error(
        status, err, f"error: argument --dgs: expected an integer in [2, 64], found {shown_value}"
    )
    assert out == ""


def test_probe_generate_seed_and_output(tmp_path, capsys):
    status, _, err = run_cli(capsys, "grid", "generate", "--dgs", "3", "--seed", "-1")
    assert_clean_error(
        status, err, "argument --seed: expected an integer in [0, 9223372036854775807], found -1"
    )
    status, _, err = run_cli(capsys, "grid", "generate", "--dgs", "3", "--out", str(tmp_path))
    assert_clean_error(
        status, err, f"error: --out {tmp_path}: cannot write the generated grid: Is a directory"
    )
    assert not list(tmp_path.parent.glob(f".{tmp_path.name}.*"))  # no temporary file left behind


def test_probe_generate_library_call():
    with pytest.raises(
        GridConfigError, match=r"random_grid\(1, seed=0\): n_dg: expected an integer in \[2, 64\]"
    ):
        random_grid(1)
    with pytest.raises(GridConfigError, match=r"seed: expected an integer in \[0, "):
        random_grid(4, seed=-5)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"name = 'x'\nid = " + b"9" * 5000 + b"\n", "not valid TOML: "),
        (b"name = '\xff\xfe'\n", "not UTF-8 text: "),
        (b"name = \n", "not valid TOML: "),
        (b"", "voltage: missing required field"),
    ],
)
def test_probe_unreadable_contents(tmp_path, capsys, content, message):
    path = tmp_path / "raw.toml"
    path.write_bytes(content)
    assert_clean_error(*grid_check(capsys, path), message)


def test_probe_a_folder_and_a_missing_file(tmp_path, capsys):
    assert_clean_error(*grid_check(capsys, tmp_path), "cannot read file: Is a directory")
    missing = tmp_path / "missing.toml"
    assert_clean_error(*grid_check(capsys, missing), "file not found")


def test_probe_too_many_dgs():
    data = default_data()
    data["dg"] = [dict(data["dg"][0], id=k) for k in range(1, 1001)]
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "many.toml")
    assert info.value.problems == [
        f"dg: expected at most {MAX_DG_ID} [[dg]] tables (the CAN node ids 1 … {MAX_DG_ID}), found 1000"
    ]


def test_probe_names_are_bounded_and_found_values_are_cut():
    data = default_data()
    data["name"] = "n" * 10_000
    data["dg"][0]["R_t_ohm"] = "r" * 10_000
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "long.toml")
    assert any(p.startswith("name: String should have at most 200 characters") for p in info.value.problems)
    assert all(len(p) < 300 for p in info.value.problems)


# Every problem at once, cross-field included -------------------------------------------------


def default_toml() -> str:
    return resources.files("dcmg.physics.grids").joinpath("paper_4dg.toml").read_text(encoding="utf-8")


def test_a_field_error_no_longer_hides_cross_field_errors(tmp_path, capsys):
    text = default_toml().replace("C_t_F = 0.00246729", "C_t_F = -1\nreference_V = 70", 1)
    status, _, err = run_cli(capsys, "grid", "check", str(write(tmp_path, text)))
    assert_clean_error(
        status,
        err,
        "[[dg]] #1 (id 1) C_t_F: expected a value in [1e-09, 10] F, found -1 F",
        "[[dg]] #1 (id 1): expected reference_V inside the voltage band [45.6, 50.4] V, found 70.0 V",
        "[[dg]] #1 (id 1): expected reference_V inside the VSC command range (0.0, 60.0) V, found 70.0 V",
    )


def test_every_kind_of_problem_in_one_report():
    data = default_data()
    data["dg"][0]["L_t_H"] = math.nan  # field
    data["dg"][3]["id"] = 2  # duplicate id
    data["dg"][2]["vsc_min_V"] = 70.0  # inverted VSC limits
    data["line"][1]["R_ohm"] = -1.0  # field
    data["line"][3]["to"] = 3  # self-line
    data["voltage"]["min_V"] = 48.5  # band without the reference
    data["design"]["consensus_period_s"] = 0.0025  # not a multiple
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "all.toml")
    problems = "\n".join(info.value.problems)
    for expected in [
        "[[dg]] #1 (id 1) L_t_H: expected a value in [1e-09, 10] H, found nan H",
        "[[line]] #2 (2→3) R_ohm: expected a value in [1e-06, 1000] Ω, found -1.0 Ω",
        "[[dg]] #4 (id 2): id 2 is already used by [[dg]] #2",
        "[[dg]] #3 (id 3): VSC limits inverted",
        "[[line]] #4 (3→3): a line must join two different DGs",
        "voltage band: expected reference_V inside [48.5, 50.4] V, found 48.0 V",
        "design: expected consensus_period_s to be a whole multiple of control_period_s",
    ]:
        assert expected in problems, f"{expected!r} not in\n{problems}"


def test_an_island_is_reported_next_to_a_field_error():
    data = default_data()
    del data["line"][0]  # DG1 alone
    data["dg"][2]["C_t_F"] = math.inf
    with pytest.raises(GridConfigError) as info:
        parse_grid(data, "island.toml")
    assert "physical graph: expected all DGs connected by lines, found 2 separate parts: {1}; {2, 3, 4}" in (
        info.value.problems
    )
    assert len(info.value.problems) == 2


def test_scenario_reports_fields_pairs_and_grid_fit_at_once(tmp_path):
    text = """
name = "bad"
duration_s = 2.0
[initial]
P = nan
[[event]]
t_s = 3.0
dgs = [9]
line = 1
[[event]]
t_s = 1.0
disturbance_A = inf
disturbance_s = 0.1
"""
    with pytest.raises(ScenarioError) as info:
        load_scenario(write(tmp_path, text), builtin_grid())
    text = str(info.value)
    for expected in [
        "initial.P: Input should be a finite number (found nan); expected a value in [0, 100] × nominal",
        "event.1.disturbance_A: Input should be a finite number (found inf); expected a value in [-100000, 100000] A",
        "event #1 (t = 3 s): expected 'line' and 'line_action' together, found only 'line'",
        "event #1 (t = 3 s): expected t_s ≤ duration_s = 2 s, found 3 s",
        "event #1 (t = 3 s): unknown DG id 9; expected one of [1, 2, 3, 4]",
    ]:
        assert expected in text, f"{expected!r} not in\n{text}"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"duration_s": math.inf}, "duration_s: Input should be a finite number (found inf)"),
        ({"duration_s": 1e300}, "duration_s: Input should be less than or equal to 3600"),
        ({"event": [{"t_s": math.nan}]}, "event.0.t_s: Input should be a finite number (found nan)"),
        ({"event": [{"t_s": 1.0, "dgs": []}]}, 'event.0.dgs: expected "all" or a non-empty list of DG ids'),
        ({"event": [{"t_s": 1.0, "dgs": "some"}]}, "found 'some'"),
        (
            {"event": [{"t_s": 1.0, "converter": "explode"}]},
            "event.0.converter: Input should be 'trip' or 'restart'",
        ),
        ({"event": [{"t_s": 1.0, "colour": 1}]}, "event.0: unknown key 'colour'"),
        (
            {"event": [{"t_s": 1.0, "disturbance_s": 0.5}]},
            "expected 'disturbance_A' and 'disturbance_s' together",
        ),
        ({"name": ""}, "name: String should have at least 1 character"),
    ],
)
def test_probe_scenario_values(edit, message):
    with pytest.raises(ScenarioError) as info:
        parse_scenario({"name": "s", "duration_s": 2.0} | edit, "s.toml")
    assert message in str(info.value), str(info.value)


def test_probe_scenario_files(tmp_path):
    deep = write(tmp_path, "name = 'x'\nduration_s = 1.0\nx = " + "[" * 3000 + "]" * 3000 + "\n", "deep.toml")
    with pytest.raises(
        ScenarioError, match=f"deep.toml: nested too deeply: expected at most {MAX_TOML_DEPTH}"
    ):
        load_scenario(deep)
    with pytest.raises(ScenarioError, match="cannot read file: Is a directory"):
        load_scenario(tmp_path)
    short = parse_scenario({"name": "short", "duration_s": 1e-4})
    with pytest.raises(
        ScenarioError, match=r"duration_s: expected at least the grid's control period 0\.001 s"
    ):
        check_against(short, builtin_grid())


# Good input still loads, across the literature's range ---------------------------------------


def test_every_builtin_grid_and_scenario_loads_and_fits():
    root = resources.files("dcmg.physics.scenarios")
    scenarios = sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))
    assert {"paper_10s", "cpl_double", "saturation_hold"} <= set(scenarios)
    for name in builtin_grid_names():
        grid = builtin_grid(name)
        assert parse_grid_text(grid_to_toml(grid)) == grid
        for scenario in scenarios:
            assert load_scenario(f"builtin:{scenario}", grid).name == scenario


def literature_grid(v_ref: float, v_band: float, vsc_max: float, line_L_H: float, period_s: float) -> dict:
    """A 4-DG ring at ``v_ref`` ± ``v_band`` with lines of ``line_L_H`` and control period."""
    scale = v_ref / 48.0
    dgs = [
        {
            "id": k,
            "R_t_ohm": 0.05 * scale,
            "L_t_H": 1e-3 * scale,
            "C_t_F": 2e-3 / scale,
            "rating_W": 1000.0 * scale**2,
            "position": [float(k), 0.0],
            "load": {"R_ohm": 5.0 * scale, "I_A": 2.0, "P_W": 100.0 * scale**2},
        }
        for k in range(1, 5)
    ]
    lines = [{"from": k, "to": k % 4 + 1, "R_ohm": 0.02 * scale, "L_H": line_L_H} for k in range(1, 5)]
    return {
        "name": f"lit_{v_ref:g}V",
        "voltage": {"reference_V": v_ref, "min_V": v_ref - v_band, "max_V": v_ref + v_band},
        "vsc": {"min_V": 0.0, "max_V": vsc_max, "supply_V": 1.5 * vsc_max},
        "design": {"control_period_s": period_s, "consensus_period_s": 100 * period_s},
        "dg": dgs,
        "line": lines,
    }


@pytest.mark.parametrize(
    ("v_ref", "v_band", "vsc_max", "line_L_H", "period_s"),
    [
        (24.0, 1.2, 30.0, 1e-6, 1e-4),  # 24 V nanogrid, µH lines, 10 kHz control
        (48.0, 2.4, 80.0, 2e-6, 5e-5),  # Tucci-style 48 V islanded grid, 20 kHz
        (380.0, 19.0, 450.0, 50e-6, 1e-4),  # 380 V building / data-centre bus
        (750.0, 75.0, 1000.0, 10e-3, 2e-3),  # 750 V traction feeder, 10 mH
        (1425.0, 75.0, 1800.0, 30e-6, 1e-5),  # 1.5 kV PV / MVDC edge, 100 kHz
    ],
)
def test_grids_from_the_literature_load(tmp_path, capsys, v_ref, v_band, vsc_max, line_L_H, period_s):
    path = write(tmp_path, tomli_w.dumps(literature_grid(v_ref, v_band, vsc_max, line_L_H, period_s)))
    grid = load_grid(path)
    assert (grid.voltage.reference_V, grid.line[0].L_H, grid.design.control_period_s) == (
        v_ref,
        line_L_H,
        period_s,
    )
    status, out, _ = run_cli(capsys, "grid", "check", str(path))
    assert status == 0 and out.startswith("ok: grid")


def test_every_closed_bound_is_accepted():
    for key in INDEPENDENT:
        rng = GRID_RANGES[key]
        for value in [rng.high, *([] if rng.low_open else [rng.low])]:
            parse_grid(grid_with(key, value), f"{key}={value}")


@pytest.mark.parametrize("n", [DG_COUNT.low, 17, DG_COUNT.high])
def test_generated_grids_of_every_allowed_size_load(tmp_path, capsys, n):
    out = tmp_path / "g.toml"
    status, _, err = run_cli(
        capsys, "grid", "generate", "--dgs", str(int(n)), "--seed", "7", "--out", str(out)
    )
    assert status == 0, err
    assert load_grid(out) == random_grid(int(n), seed=7)
