"""Properties of the gain-file schema, on gain sets of a real design.

Any valid gain set survives encode → decode unchanged and re-encodes to the same bytes;
corrupted bytes and mutated JSON are either refused with a :class:`GainFileError` or —
when they do not change the content, or change it and carry a matching checksum of a
still-valid gain set — accepted as exactly that gain set. Nothing else may escape.

The gain sets come from the designer (not from a field list), so fields added to the
schema are covered as they appear; mutations walk whatever the payload holds.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from dcmg.contract.gainfile import GainSet, decode, encode
from dcmg.contract.plausibility import problems
from dcmg.errors import GainFileError

#: Enough cases to hit every field of the four gain sets several times, in a few seconds.
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


#: The session's certified default gain sets (tests/conftest.py), set before the first example.
_GAINS: list[tuple[GainSet, ...]] = []


def design_gains() -> tuple[GainSet, ...]:
    """The default grid's certified gain sets, as `dcmg design` writes them."""
    assert _GAINS, "the module fixture _designed_once has not run"
    return _GAINS[0]


@pytest.fixture(scope="module", autouse=True)
def _designed_once(default_gain_sets):
    """Take the session's design before the first example (outside hypothesis' timing)."""
    _GAINS[:] = [default_gain_sets]


def paths(tree: Any, prefix: tuple = ()) -> list[tuple]:
    """Every location in a JSON tree, the root included, as a tuple of keys and indices."""
    out = [prefix]
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, list) else ()
    for key, child in items:
        out += paths(child, (*prefix, key))
    return out


def replace(tree: Any, path: tuple, value: Any) -> Any:
    """A copy of ``tree`` with the node at ``path`` replaced by ``value``."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    copy = dict(tree) if isinstance(tree, dict) else list(tree)
    copy[head] = replace(tree[head], rest, value)
    return copy


def with_checksum(payload: Any) -> bytes:
    """Gain-file bytes of ``payload`` with a checksum that matches it, as encode writes it
    (escaped ASCII, so text that is not valid Unicode can be written at all)."""
    if isinstance(payload, dict):
        body = {k: v for k, v in payload.items() if k != "sha256"}
        canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        digest = hashlib.sha256(canonical.encode("utf-8", "surrogatepass")).hexdigest()
        payload = {**body, "sha256": digest}
    return json.dumps(payload).encode()


# --- valid gain sets ---------------------------------------------------------------------------


@st.composite
def nearby_leaf(draw, value: Any) -> Any:
    """Another value of the same JSON type as ``value``, often close to it."""
    if isinstance(value, bool):
        return draw(st.booleans())
    if isinstance(value, int):
        return draw(st.one_of(st.just(value), st.integers(1, 65535)))
    if isinstance(value, float):
        scaled = st.floats(0.25, 4.0).map(lambda f: value * f)
        return draw(st.one_of(st.just(value), scaled, st.floats(allow_nan=False, allow_infinity=False)))
    if isinstance(value, str):
        return draw(st.one_of(st.just(value), st.text(alphabet="0123456789abcdef", min_size=len(value))))
    return value


@st.composite
def valid_gain_sets(draw) -> GainSet:
    """A designed gain set with some of its leaves moved; kept only if the schema accepts it."""
    base = draw(st.sampled_from(design_gains())).payload()
    leaves = [p for p in paths(base) if p and p[0] != "schema" and not isinstance(_at(base, p), dict | list)]
    payload = base
    for path in draw(st.lists(st.sampled_from(leaves), max_size=6, unique=True)):
        payload = replace(payload, path, draw(nearby_leaf(_at(payload, path))))
    try:
        gains = GainSet.model_validate(payload)
    except ValidationError:
        assume(False)
        raise
    assume(not problems(gains))  # decode refuses implausible sets (tested on their own)
    return gains


def _at(tree: Any, path: tuple) -> Any:
    for key in path:
        tree = tree[key]
    return tree


@FAST
@given(valid_gain_sets())
def test_every_valid_gain_set_round_trips(gains):
    data = encode(gains)
    back = decode(data, node_id=gains.node_id, grid_hash=gains.grid_hash)
    assert back == gains
    assert encode(back) == data


# --- corrupted bytes ---------------------------------------------------------------------------


@st.composite
def corrupted(draw) -> tuple[GainSet, bytes]:
    """A gain file with bytes overwritten, inserted, deleted or cut off."""
    gains = draw(st.sampled_from(design_gains()))
    data = bytearray(encode(gains))
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(data)))
        kind = draw(st.sampled_from(["overwrite", "insert", "delete", "truncate"]))
        chunk = draw(st.binary(min_size=1, max_size=4))
        if kind == "overwrite":
            data[at : at + len(chunk)] = chunk
        elif kind == "insert":
            data[at:at] = chunk
        elif kind == "delete":
            del data[at : at + len(chunk)]
        else:
            del data[at:]
    return gains, bytes(data)


@FAST
@given(corrupted())
def test_corrupted_bytes_are_refused_unless_the_content_is_unchanged(case):
    gains, data = case
    try:
        back = decode(data)
    except GainFileError as exc:
        assert exc.reason in {"format", "schema", "checksum"}
    else:
        assert back == gains  # only bytes that carry no content changed (say, the newline)


# --- mutated JSON ------------------------------------------------------------------------------

JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()  # NaN and ±inf too: Python's json writes and reads them
    # any text, lone surrogates ("\ud800", valid JSON but not Unicode) often on purpose
    | st.text(st.characters(codec=None, exclude_categories=()))
    | st.just("\udcff"),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=6,
)


@st.composite
def mutated(draw) -> tuple[GainSet, Any, bool]:
    """A gain file's JSON with one node replaced, one key deleted or one added; with a
    checksum recomputed to match (``True``) or the original one left in place."""
    gains = draw(st.sampled_from(design_gains()))
    payload = json.loads(encode(gains))
    path = draw(st.sampled_from(paths(payload)))
    node = _at(payload, path)
    kind = draw(st.sampled_from(["replace", "delete", "add"]))
    if kind == "delete" and path:
        parent = _at(payload, path[:-1])
        if isinstance(parent, dict):
            kept = {k: v for k, v in parent.items() if k != path[-1]}
        else:
            kept = [v for k, v in enumerate(parent) if k != path[-1]]
        payload = replace(payload, path[:-1], kept)
    elif kind == "add" and isinstance(node, dict):
        payload = replace(payload, path, {**node, draw(st.text(max_size=12)): draw(JSON_VALUES)})
    else:
        payload = replace(payload, path, draw(JSON_VALUES))
    return gains, payload, draw(st.booleans())


@FAST
@given(mutated())
def test_mutated_json_is_refused_or_is_a_valid_gain_set(case):
    gains, payload, fix_checksum = case
    data = with_checksum(payload) if fix_checksum else json.dumps(payload).encode()
    try:
        back = decode(data)
    except GainFileError as exc:
        assert exc.reason in {"format", "schema", "checksum", "plausibility"}
        return
    # Accepted: then it is a gain set in its own right, and the same one when the
    # original checksum was kept (the mutation must have left the content as it was).
    assert decode(encode(back)) == back
    if not fix_checksum:
        assert back == gains
