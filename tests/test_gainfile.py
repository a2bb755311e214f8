"""Gain files: round trip, checksum, and every named refusal; the CLI writes certified files."""

from __future__ import annotations

import hashlib
import json

import pytest

from dcmg.atomic import write_atomic
from dcmg.contract.gainfile import SCHEMA, Timing, checksum, decode, encode, short_checksum
from dcmg.errors import GainFileError
from dcmg.physics.grid import builtin_grid, grid_hash


@pytest.fixture(scope="module")
def design_dir(default_gains_dir):
    """The session's `dcmg design` of the default grid (tests/conftest.py), read only."""
    return default_gains_dir


def test_cli_writes_one_file_per_node_and_a_report(design_dir):
    names = sorted(p.name for p in design_dir.iterdir())
    assert names == [
        "node1.json",
        "node2.json",
        "node3.json",
        "node4.json",
        "report.json",
        "report.md",
        "topology.png",
    ]
    report = json.loads((design_dir / "report.json").read_text())
    assert report["certificate"]["passed"] is True
    assert {g["node_id"] for g in report["gain_files"]} == {1, 2, 3, 4}
    assert (design_dir / "topology.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_round_trip(design_dir):
    data = (design_dir / "node2.json").read_bytes()
    gains = decode(data, node_id=2, grid_hash=grid_hash(builtin_grid()))
    assert gains.node_id == 2 and gains.schema_version == SCHEMA
    assert encode(gains) == data
    assert json.loads(data)["sha256"] == checksum(gains)
    assert 0 <= short_checksum(gains) < 2**32


def test_corrupted_file_is_refused(design_dir):
    data = (design_dir / "node1.json").read_bytes().replace(b'"k_V":-', b'"k_V":-1', 1)
    with pytest.raises(GainFileError, match="checksum mismatch") as info:
        decode(data)
    assert info.value.reason == "checksum"


def test_truncated_file_is_refused(design_dir):
    data = (design_dir / "node1.json").read_bytes()[:-40]
    with pytest.raises(GainFileError, match="not valid JSON") as info:
        decode(data)
    assert info.value.reason == "format"


def test_foreign_node_is_refused(design_dir):
    with pytest.raises(GainFileError, match="gain file is for node 3, expected node 1") as info:
        decode((design_dir / "node3.json").read_bytes(), node_id=1)
    assert info.value.reason == "node_id"


def test_foreign_grid_is_refused(design_dir):
    with pytest.raises(GainFileError, match="expected grid") as info:
        decode((design_dir / "node3.json").read_bytes(), grid_hash=grid_hash(builtin_grid("meshed_6dg")))
    assert info.value.reason == "grid_hash"


def _resigned(raw: dict) -> bytes:
    """``raw`` with a valid checksum again, as a designer of that version would have written it."""
    body = {k: v for k, v in raw.items() if k != "sha256"}
    body["sha256"] = hashlib.sha256(
        json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()
    return json.dumps(body).encode()


def test_unknown_schema_is_refused(design_dir):
    raw = json.loads((design_dir / "node1.json").read_bytes())
    raw["schema"] = "dcmg-gains/99"
    with pytest.raises(
        GainFileError, match=r"expected schema 'dcmg-gains/2', found 'dcmg-gains/99'$"
    ) as info:
        decode(_resigned(raw))
    assert info.value.reason == "schema"


def test_a_file_of_the_previous_schema_is_refused_with_what_to_do(design_dir):
    """Version 1 had no reference-shift limit and no timeouts: the node must not guess them."""
    raw = json.loads((design_dir / "node1.json").read_bytes())
    raw["schema"] = "dcmg-gains/1"
    del raw["timeouts"]
    del raw["limits"]["secondary_limit_V"]
    with pytest.raises(
        GainFileError,
        match=r"expected schema 'dcmg-gains/2', found 'dcmg-gains/1' \(written by an older designer: "
        r"design the grid again with `dcmg design`\)",
    ) as info:
        decode(_resigned(raw))
    assert info.value.reason == "schema"


def test_the_designer_writes_every_limit_and_timeout_the_node_uses(design_dir):
    """From the grid's band and periods: the reference shift keeps V_r inside the band, the
    stale-link timeout covers the sampled certificate's lost frames ((3 + 1.5) consensus
    periods), the measurement timeout is whole periods, and the consensus ticks come from the
    two periods."""
    grid = builtin_grid()
    gains = decode((design_dir / "node1.json").read_bytes())
    v, d = grid.voltage, grid.design
    assert gains.limits.secondary_limit_V == min(v.reference_V - v.min_V, v.max_V - v.reference_V)
    assert gains.limits.vsc_max_V == grid.dg[0].vsc_max_V
    assert gains.timeouts.stale_link_s == pytest.approx(4.5 * d.consensus_period_s, rel=1e-12)
    assert gains.timeouts.measurement_s == pytest.approx(5 * d.control_period_s, rel=1e-12)
    assert gains.timing.consensus_ticks == round(d.consensus_period_s / d.control_period_s)


@pytest.mark.parametrize(
    ("control_s", "consensus_s", "ticks"), [(1e-3, 10e-3, 10), (0.5e-3, 10e-3, 20), (1e-3, 0.4e-3, 1)]
)
def test_consensus_ticks(control_s, consensus_s, ticks):
    assert Timing(control_period_s=control_s, consensus_period_s=consensus_s).consensus_ticks == ticks


def test_atomic_write_never_leaves_a_partial_file(tmp_path):
    target = tmp_path / "g.json"
    write_atomic(target, b"old")

    with pytest.raises(TypeError):
        write_atomic(target, 12345)  # type: ignore[arg-type]
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["g.json"]
