"""Properties of the grid parser, on random but physically reasonable microgrids.

Every description the strategy draws parses, and its TOML re-serialisation parses back to
the same grid (and the same grid hash, which gain files carry). Mutated descriptions —
a field replaced by any TOML value, a key deleted or added, the text itself corrupted —
either still describe a valid grid or raise one :class:`GridConfigError` listing
problems; no other exception escapes.
"""

from __future__ import annotations

import math
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.errors import GridConfigError
from dcmg.physics.grid import grid_hash, grid_to_toml, parse_grid, parse_grid_text

#: Eighty grids per property keep each to a few seconds on an idle machine.
FAST = settings(max_examples=80, deadline=None)

NAMES = st.text(st.characters(categories=["L", "N"]), min_size=1, max_size=12)


def band(nominal_V: float) -> st.SearchStrategy[dict[str, float]]:
    """The allowed PCC band: ± 2 … 10 % around the nominal voltage [V]."""
    return st.floats(0.02, 0.10).map(
        lambda w: {"reference_V": nominal_V, "min_V": nominal_V * (1 - w), "max_V": nominal_V * (1 + w)}
    )


@st.composite
def zip_load(draw, nominal_V: float, rating_W: float) -> dict[str, float]:
    """A ZIP load of at most 70 % of the DG's rating at nominal voltage; the impedance part
    as R or as Y (or none)."""
    load: dict[str, float] = {}
    form = draw(st.sampled_from(["R", "Y", "none"]))
    if form == "R":
        load["R_ohm"] = nominal_V**2 / (rating_W * draw(st.floats(0.05, 0.3)))
    elif form == "Y":
        load["Y_S"] = rating_W * draw(st.floats(0.0, 0.3)) / nominal_V**2
    load["I_A"] = draw(st.floats(0.0, 0.2)) * rating_W / nominal_V
    load["P_W"] = draw(st.floats(0.0, 0.2)) * rating_W
    return load


@st.composite
def dg_table(draw, dg_id: int, nominal_V: float, limits: dict[str, float]) -> dict[str, Any]:
    """One DG with an LC filter of the paper's order of magnitude."""
    rating = draw(st.floats(200.0, 5000.0))
    dg: dict[str, Any] = {
        "id": dg_id,
        "R_t_ohm": draw(st.floats(0.01, 0.2)),
        "L_t_H": draw(st.floats(2e-3, 2e-2)),
        "C_t_F": draw(st.floats(5e-4, 5e-3)),
        "rating_W": rating,
        "load": draw(zip_load(nominal_V, rating)),
    }
    if draw(st.booleans()):
        dg["name"] = draw(NAMES)
    if draw(st.booleans()):
        dg["position"] = [draw(st.floats(0.0, 1.0)), draw(st.floats(0.0, 1.0))]
    if draw(st.booleans()):  # its own reference inside the band; else the grid's default
        dg["reference_V"] = draw(st.floats(limits["min_V"], limits["max_V"]))
    if draw(st.booleans()):
        dg["vsc_min_V"], dg["vsc_max_V"] = 0.0, nominal_V * draw(st.floats(1.2, 1.5))
    return dg


@st.composite
def lines(draw, ids: list[int]) -> list[dict[str, Any]]:
    """A random spanning tree over the DGs plus some extra links (no duplicates, no loops)."""
    pairs = [(ids[k], draw(st.sampled_from(ids[:k]))) for k in range(1, len(ids))]
    others = [(a, b) for i, a in enumerate(ids) for b in ids[i + 1 :]]
    have = {frozenset(p) for p in pairs}
    pairs += [p for p in draw(st.lists(st.sampled_from(others), max_size=3)) if frozenset(p) not in have]
    unique = list({frozenset(p): p for p in pairs}.values())
    oriented = [(a, b) if draw(st.booleans()) else (b, a) for a, b in unique]
    return [
        {"from": a, "to": b, "R_ohm": draw(st.floats(0.01, 0.5)), "L_H": draw(st.floats(1e-5, 1e-2))}
        for a, b in oriented
    ]


@st.composite
def grid_tables(draw) -> dict[str, Any]:
    """A whole valid description as the TOML table a user would write."""
    nominal = draw(st.sampled_from([24.0, 48.0, 380.0]))
    voltage = draw(band(nominal))
    ids = draw(st.lists(st.integers(1, 64), min_size=2, max_size=6, unique=True))
    data: dict[str, Any] = {
        "name": draw(NAMES),
        "voltage": voltage,
        "vsc": {"min_V": 0.0, "max_V": nominal * 1.25, "supply_V": nominal * 2.5},
        "dg": [draw(dg_table(i, nominal, voltage)) for i in ids],
        "line": draw(lines(ids)),
    }
    if draw(st.booleans()):
        data["description"] = draw(st.text(max_size=30))
    if draw(st.booleans()):
        period = draw(st.sampled_from([1e-4, 5e-4, 1e-3]))
        data["design"] = {
            "control_period_s": period,
            "consensus_period_s": period * draw(st.integers(1, 20)),
            "graph": draw(st.sampled_from(["hard", "soft"])),
        }
    return data


@FAST
@given(grid_tables())
def test_valid_grids_parse_and_round_trip_through_toml(data):
    grid = parse_grid(data)
    again = parse_grid_text(grid_to_toml(grid))
    assert again == grid
    assert grid_hash(again) == grid_hash(grid)
    assert [d.id for d in grid.dg] == [d["id"] for d in data["dg"]]  # matrix order kept


# --- mutations ---------------------------------------------------------------------------------

TOML_VALUES = st.recursive(
    st.booleans() | st.integers() | st.floats() | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=5,
)


def locations(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every node of a TOML table below its root, as a tuple of keys and indices."""
    out = [prefix] if prefix else []
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for key, child in items:
        out += locations(child, (*prefix, key))
    return out


def changed(tree: Any, path: tuple, value: Any = None, delete: bool = False) -> Any:
    """A copy of ``tree`` with the node at ``path`` replaced by ``value`` (or deleted)."""
    head, rest = path[0], path[1:]
    copy = dict(tree) if isinstance(tree, dict) else list(tree)
    if rest:
        copy[head] = changed(tree[head], rest, value, delete)
    elif delete:
        del copy[head]
    else:
        copy[head] = value
    return copy


def parses_or_lists_problems(call) -> None:
    """``call()`` returns a grid, or raises a GridConfigError whose problems are listed."""
    try:
        call()
    except GridConfigError as exc:
        assert exc.problems and all(isinstance(p, str) and p.strip() for p in exc.problems), exc.problems
        assert all(p in str(exc) for p in exc.problems)


@FAST
@given(grid_tables(), st.data())
def test_a_field_replaced_by_any_value_is_parsed_or_refused_with_problems(data, draw):
    path = draw.draw(st.sampled_from(locations(data)))
    mutated = changed(data, path, draw.draw(TOML_VALUES))
    parses_or_lists_problems(lambda: parse_grid(mutated))


@FAST
@given(grid_tables(), st.data())
def test_a_deleted_key_is_parsed_or_refused_with_problems(data, draw):
    path = draw.draw(st.sampled_from(locations(data)))
    parses_or_lists_problems(lambda: parse_grid(changed(data, path, delete=True)))


@FAST
@given(grid_tables(), st.data())
def test_an_unknown_key_is_refused_by_name(data, draw):
    tables = [p for p in locations(data) if isinstance(_at(data, p), dict)] + [()]
    where = draw.draw(st.sampled_from(tables))
    key = "zz_" + draw.draw(NAMES)
    target = _at(data, where)
    mutated = {**data, key: 1} if not where else changed(data, where, {**target, key: 1.0})
    try:
        parse_grid(mutated)
    except GridConfigError as exc:
        assert any(f"unknown key {key!r}" in p for p in exc.problems), exc.problems
    else:
        raise AssertionError(f"unknown key {key!r} at {where} was accepted")


def _at(tree: Any, path: tuple) -> Any:
    for key in path:
        tree = tree[key]
    return tree


@settings(FAST, max_examples=40)  # each example writes and parses TOML text
@given(grid_tables(), st.data())
def test_corrupted_toml_text_is_parsed_or_refused_with_problems(data, draw):
    text = grid_to_toml(parse_grid(data))
    at = draw.draw(st.integers(0, len(text)))
    cut = draw.draw(st.integers(0, 8))
    text = text[:at] + draw.draw(st.text(max_size=6)) + text[at + cut :]
    parses_or_lists_problems(lambda: parse_grid_text(text))


def test_the_strategy_draws_physically_reasonable_grids():
    """Guard the guard: a sample of drawn grids has its loads within the DGs' ratings."""

    @settings(max_examples=30, deadline=None)
    @given(grid_tables())
    def check(data):
        grid = parse_grid(data)
        for d in grid.dg:
            V = d.reference_V
            load_W = d.load.conductance_S * V**2 + d.load.I_A * V + d.load.P_W
            assert 0 <= load_W < d.rating_W and math.isfinite(load_W)

    check()
