"""A node's telemetry spool: chunks on disk read back exactly, the node's memory does not
grow with the run, the recording made from a spool holds what the old in-RAM path wrote,
and a damaged spool is refused by name and kept."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from dcmg.cli.node import ENTITIES, record_node, spool_path
from dcmg.runtime.recording import ProcessRecorder, entity_rows, scalar_series
from dcmg.runtime.telemetry_spool import AGES_KEY, TelemetrySpool, TelemetrySpoolError, read_spool

KEYS = tuple(ENTITIES)
PERIOD_S = 1e-3


def _rows(n: int):
    """(tick, row) of a node whose neighbour 3 is first heard at tick 150, neighbour 2 is
    silent on ticks 100–139 (across a chunk boundary), and neighbour 4 reports an infinite age (never heard) until 90."""
    for k in range(n):
        ages = {} if 100 <= k < 140 else {2: 0.001 * (k % 7)}
        if k >= 150:
            ages[3] = 0.002 * (k % 5)
        ages[4] = math.inf if k < 90 else 0.01
        row = {
            "state": 3 + (k > 100),
            "faults": 0,
            "integrator_Vs": 0.5 * k,
            "u_L": math.sin(k),
            "u_G": -0.25 * k,
            "u_unlimited": math.nan if k < 5 else 48.0 + k,
            "u_S": 48.0,
            "saturated": k % 3 == 0,
            AGES_KEY: ages,
            "rejected": k // 50,
        }
        yield 1000 + k, row


def _reference(n: int):
    """What the old in-RAM TelemetryColumns held for the same rows: ticks, value columns,
    and per neighbour its ages, NaN on every tick it was not reported."""
    rows = list(_rows(n))
    ticks = np.array([t for t, _ in rows], dtype=np.int64)
    values = {key: np.array([float(r[key]) for _, r in rows]) for key in KEYS}
    ids = sorted({j for _, r in rows for j in r[AGES_KEY]})
    ages = {j: np.array([r[AGES_KEY].get(j, math.nan) for _, r in rows]) for j in ids}
    return ticks, values, ages


def _spool(path, n: int, chunk_ticks: int = 64) -> TelemetrySpool:
    spool = TelemetrySpool(path, KEYS, chunk_ticks)
    for tick, row in _rows(n):
        spool(tick, row)
    spool.close()
    return spool


@pytest.mark.parametrize("n", [0, 1, 63, 64, 300])
def test_the_spool_reads_back_every_tick_in_batches_of_whole_chunks(tmp_path, n):
    path = tmp_path / "node1.spool"
    assert _spool(path, n).ticks_written == n
    batches = list(read_spool(path, KEYS, batch_ticks=100))
    assert [len(b.ticks) for b in batches] == [128] * (n // 128) + ([n % 128] if n % 128 else [])
    ticks, values, ages = _reference(n)
    got = np.concatenate([b.ticks for b in batches]) if batches else np.zeros(0, dtype=np.int64)
    assert np.array_equal(got, ticks)
    for key in KEYS:
        joined = np.concatenate([b.values[key] for b in batches]) if batches else np.zeros(0)
        np.testing.assert_array_equal(joined, values[key], err_msg=key)
    for j, expected in ages.items():  # a neighbour missing from an early batch is NaN there
        joined = np.concatenate([b.ages.get(j, np.full(len(b.ticks), np.nan)) for b in batches])
        np.testing.assert_array_equal(joined, expected, err_msg=f"neighbour {j}")
    assert set().union(*(b.ages for b in batches)) == set(ages)


def test_the_spool_holds_one_chunk_in_memory_however_long_the_run(tmp_path):
    """30 chunks more cost less than one chunk of memory (the old columns kept all of them:
    ≈ 88 B a tick, here 30 × 1024 ticks ≈ 2.6 MiB)."""
    spool = TelemetrySpool(tmp_path / "node1.spool", KEYS)
    rows = list(_rows(1024))
    tracemalloc.start()
    try:
        for tick, row in rows:  # the first chunk: every neighbour's column allocated
            spool(tick, row)
        before, _ = tracemalloc.get_traced_memory()
        for lap in range(1, 31):
            for tick, row in rows:
                spool(tick + 1024 * lap, row)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        spool.close()
    assert after - before < 16 * 1024, (before, after)
    assert spool.ticks_written == 31 * 1024
    assert sum(len(b.ticks) for b in read_spool(spool.path, KEYS)) == 31 * 1024


def _old_record(path, node_id: int, n: int) -> None:
    """The recording as cli/node.py wrote it before the spool: every column at once."""
    ticks, values, ages = _reference(n)
    rec = ProcessRecorder(path, "rid", PERIOD_S)
    base = f"/node/dg{node_id}"
    for key, entity in ENTITIES.items():
        rec.scalars(f"{base}/{entity}", ticks, values[key])
    for j in sorted(ages):
        rec.scalars(f"{base}/neighbour_age/dg{j}", ticks, np.where(np.isinf(ages[j]), np.nan, ages[j]))
    rec.close()


def test_the_recording_from_a_spool_equals_the_old_in_ram_one(tmp_path, monkeypatch):
    n = 700
    rrd = tmp_path / "node2.rrd"
    spool = _spool(spool_path(rrd), n).path
    monkeypatch.setattr("dcmg.runtime.telemetry_spool.BATCH_TICKS", 256)  # several batches
    record_node(rrd, "rid", 2, PERIOD_S, spool)
    assert not spool.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["node2.rrd"]
    _old_record(tmp_path / "old.rrd", 2, n)
    old_rows = entity_rows(tmp_path / "old.rrd")
    assert entity_rows(rrd) == old_rows
    assert "/node/dg2/neighbour_age/dg4" in old_rows and "/node/dg2/neighbour_age/dg3" in old_rows
    assert old_rows["/node/dg2/neighbour_age/dg4"] == n - 90  # the infinite ages left out
    for entity in old_rows:
        new_t, new_v = scalar_series(rrd, entity)
        old_t, old_v = scalar_series(tmp_path / "old.rrd", entity)
        assert np.array_equal(new_t, old_t), entity
        np.testing.assert_array_equal(new_v, old_v, err_msg=entity)


def test_a_node_stopped_before_its_first_tick_records_no_internals(tmp_path):
    rrd = tmp_path / "node1.rrd"
    spool = _spool(spool_path(rrd), 0).path
    record_node(rrd, "rid", 1, PERIOD_S, spool)
    assert not spool.exists() and not any(e.startswith("/node") for e in entity_rows(rrd))


def _damage(kind: str, path) -> None:
    data = bytearray(path.read_bytes())
    if kind == "truncated":
        del data[-100:]
    elif kind == "cut in a chunk header":
        del data[data.rindex(b"TLMC") + 6 :]
    elif kind == "flipped byte":
        data[-17] ^= 0x40
    elif kind == "not a spool":
        data[:8] = b"RRF2\x00\x00\x00\x00"
    elif kind == "huge tick count":  # the first chunk's row count (after the magic) → 2³¹
        at = data.index(b"TLMC") + 4
        data[at : at + 4] = (2**31).to_bytes(4, "little")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("kind", "says"),
    [
        ("truncated", "truncated at byte"),
        ("cut in a chunk header", "bytes of a chunk header, found 6"),
        ("flipped byte", "CRC-32"),
        ("not a spool", "expected it to start with"),
        ("huge tick count", r"expected 1 … 64 ticks and 0 … 64 neighbours, found 2147483648"),
    ],
)
def test_a_damaged_spool_is_refused_by_name_and_kept(tmp_path, kind, says):
    rrd = tmp_path / "node1.rrd"
    spool = _spool(spool_path(rrd), 300).path
    _damage(kind, spool)
    damaged = spool.read_bytes()
    with pytest.raises(TelemetrySpoolError, match=says) as info:
        record_node(rrd, "rid", 1, PERIOD_S, spool)
    assert str(spool) in str(info.value)
    assert spool.read_bytes() == damaged  # kept as it was, for a later look
    assert sorted(p.name for p in tmp_path.iterdir()) == ["node1.spool"]  # no half recording


def test_a_spool_of_other_columns_is_refused(tmp_path):
    path = tmp_path / "node1.spool"
    _spool(path, 10)
    with pytest.raises(TelemetrySpoolError, match=r"expected format 1 with columns \['u_L'\]") as info:
        list(read_spool(path, ("u_L",)))
    assert str(path) in str(info.value) and "integrator_Vs" in str(info.value)


def test_a_spool_that_cannot_be_created_says_where(tmp_path):
    with pytest.raises(TelemetrySpoolError, match="cannot create it") as info:
        TelemetrySpool(tmp_path / "missing" / "node1.spool", KEYS)
    assert str(tmp_path / "missing" / "node1.spool") in str(info.value)


def test_a_missing_spool_is_refused_by_name(tmp_path):
    rrd = tmp_path / "node1.rrd"
    with pytest.raises(TelemetrySpoolError, match="cannot read it") as info:
        record_node(rrd, "rid", 1, PERIOD_S, spool_path(rrd))
    assert str(spool_path(rrd)) in str(info.value) and list(tmp_path.iterdir()) == []


def test_a_restarted_node_keeps_the_spool_its_dead_predecessor_left(tmp_path):
    path = tmp_path / "node1.spool"
    first = _spool(path, 300)
    assert first.kept is None
    second = _spool(path, 10)
    third = _spool(path, 20)
    assert (second.kept, third.kept) == (tmp_path / "node1.spool.1", tmp_path / "node1.spool.2")
    assert [sum(len(b.ticks) for b in read_spool(p, KEYS)) for p in (second.kept, third.kept, path)] == [
        300,
        10,
        20,
    ]


def test_the_recording_holds_the_ticks_of_a_dead_predecessor_s_spool_first(tmp_path, capsys):
    """A node killed at tick 300 and restarted: its successor sets the spool aside
    (node1.spool.1) and, at exit, records the predecessor's ticks before its own; a third,
    damaged kept spool is named and kept, the rest converted and removed."""
    rrd = tmp_path / "node1.rrd"
    path = spool_path(rrd)
    first = TelemetrySpool(path, KEYS, 64)
    rows = list(_rows(400))
    for tick, row in rows[:300]:
        first(tick, row)
    first.close()
    damaged = tmp_path / "node1.spool.2"
    damaged.write_bytes(b"DCMGTLM1" + b"\xff" * 3)
    second = TelemetrySpool(path, KEYS, 64)
    assert second.kept == tmp_path / "node1.spool.1"
    for tick, row in rows[300:]:
        second(tick, row)
    second.close()
    record_node(rrd, "rid", 1, PERIOD_S, second.path)
    ticks, values = scalar_series(rrd, "/node/dg1/integrator")
    assert list(ticks) == [t for t, _ in rows] and list(values) == [r["integrator_Vs"] for _, r in rows]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["node1.rrd", "node1.spool.2"]
    assert "node1.spool.2" in capsys.readouterr().err
