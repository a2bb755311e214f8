"""The plant's trace spool: ticks on disk read back exactly over several chunks, the exit
outputs made from it equal the old in-RAM ones (plant_trace.npz byte for byte, the
recording entity for entity, the latency percentiles bit for bit), the plant's memory does
not grow with the run, a stop mid-tick or mid-write leaves whole ticks, and a damaged spool
is refused by name and offset."""

from __future__ import annotations

import io
import tracemalloc
import zipfile
from types import SimpleNamespace

import numpy as np
import pytest

from dcmg.cli.plant import record_plant
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime import chunk_spool, order_statistics
from dcmg.runtime.chunk_spool import read_chunks
from dcmg.runtime.plant_trace import (
    ARRAYS,
    LATENCIES,
    PlantSpoolError,
    PlantTrace,
    latency_percentiles_s,
    write_npz,
)
from dcmg.runtime.recording import ProcessRecorder, entity_rows, scalar_series

N_DG, N_LINE, CHUNK = 4, 3, 64
PERIOD_S = 1e-3
EVENTS = [(5, 0), (130, 1)]


def _rows(n: int, n_line: int = N_LINE) -> dict[str, np.ndarray]:
    """n ticks of every column, with NaN latencies where no command arrived."""
    rng = np.random.default_rng(n)
    rows = {name: rng.normal(48.0, 2.0, (n, N_DG)) for name in ARRAYS}
    rows["I_line_A"] = rng.normal(0.0, 1.0, (n, n_line))
    rows["saturated"] = rng.random((n, N_DG)) < 0.2
    for name in LATENCIES:
        latency = rng.exponential(2e-4, (n, N_DG))
        latency[rng.random((n, N_DG)) < (0.1 if name == LATENCIES[0] else 0.9)] = np.nan
        rows[name] = latency
    return rows


def _spool(path, n: int, n_line: int = N_LINE) -> tuple[PlantTrace, dict[str, np.ndarray]]:
    trace, rows = PlantTrace(path, N_DG, n_line, CHUNK), _rows(n, n_line)
    for k in range(n):
        for name, values in rows.items():
            trace.put(name, values[k])
        trace.commit(k)
    trace.close()
    return trace, rows


@pytest.mark.parametrize("n", [0, 1, 64, 300])
def test_the_trace_reads_back_every_tick_over_several_chunks_and_a_partial_last(tmp_path, n):
    trace, rows = _spool(tmp_path / "plant_trace.spool", n)
    assert len(trace) == n
    batches = list(read_chunks(trace.path, trace.layout, batch_ticks=100))
    assert [len(b.ticks) for b in batches] == [128] * (n // 128) + ([n % 128] if n % 128 else [])
    if n:
        assert np.array_equal(np.concatenate([b.ticks for b in batches]), np.arange(n))
    for name, expected in rows.items():
        got = np.concatenate([b.values[name] for b in batches]) if batches else expected[:0]
        assert got.dtype == expected.dtype and got.shape == expected.shape, name
        np.testing.assert_array_equal(got, expected, err_msg=name)


def _old_npz(rows: dict[str, np.ndarray], n: int) -> bytes:
    """plant_trace.npz as cli/plant.py wrote it from the in-RAM columns (empty ones 1-D)."""
    arrays = {name: rows[name] if n else np.array([], dtype=rows[name].dtype) for name in ARRAYS}
    buf = io.BytesIO()
    events = np.array([e for e in EVENTS if e[0] < n], dtype=int).reshape(-1, 2)
    np.savez(buf, t_s=np.arange(n) * PERIOD_S, **arrays, events=events)
    return buf.getvalue()


@pytest.mark.parametrize("n", [0, 1, 300])
def test_the_npz_from_the_spool_holds_the_bytes_the_in_ram_columns_gave(tmp_path, monkeypatch, n):
    monkeypatch.setattr(chunk_spool, "BATCH_TICKS", 100)  # several batches
    trace, rows = _spool(tmp_path / "plant_trace.spool", n)
    path = tmp_path / "plant_trace.npz"
    write_npz(path, trace.path, trace.layout, n, PERIOD_S, [e for e in EVENTS if e[0] < n])
    new, old = zipfile.ZipFile(path), zipfile.ZipFile(io.BytesIO(_old_npz(rows, n)))
    assert new.namelist() == old.namelist() == ["t_s.npy", *(f"{a}.npy" for a in ARRAYS), "events.npy"]
    for member in old.namelist():
        assert new.read(member) == old.read(member), member
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plant_trace.npz", "plant_trace.spool"]


def test_the_latency_percentiles_from_the_spool_are_numpy_s_of_all_latencies(tmp_path, monkeypatch):
    monkeypatch.setattr(chunk_spool, "BATCH_TICKS", 64)
    trace, rows = _spool(tmp_path / "plant_trace.spool", 1000)
    every = np.concatenate([rows[name].ravel() for name in LATENCIES])
    every = every[~np.isnan(every)]
    expected = {"p50": np.percentile(every, 50), "p99": np.percentile(every, 99), "max": every.max()}
    assert latency_percentiles_s(trace.path, trace.layout) == expected  # bit for bit


def test_no_latency_gives_nan(tmp_path):
    trace, _ = _spool(tmp_path / "plant_trace.spool", 0)
    assert all(np.isnan(v) for v in latency_percentiles_s(trace.path, trace.layout).values())


@pytest.mark.parametrize("n", [1, 2, 3, 10, 101, 4096])
def test_exact_percentiles_equal_numpy_s_bit_for_bit(n):
    rng = np.random.default_rng(n)
    values = np.concatenate([rng.normal(0, 1e-3, n), rng.integers(-3, 3, n) * 0.5, [0.0, -0.0][: n % 3]])
    parts = np.array_split(values, 7)
    q = (0, 1, 25, 50, 99, 99.9, 100)
    assert order_statistics.percentiles(lambda: iter(parts), q) == [
        float(np.percentile(values, p)) for p in q
    ]


def test_the_plant_holds_one_chunk_in_memory_however_long_the_run(tmp_path):
    """30 chunks more cost less than a chunk (the in-RAM columns kept 196 B a tick: here
    30 × 1024 ticks ≈ 5.7 MiB)."""
    trace = PlantTrace(tmp_path / "plant_trace.spool", N_DG, N_LINE)
    row = {name: values[0] for name, values in _rows(1).items()}
    tracemalloc.start()
    try:
        for k in range(31 * 1024):
            if k == 1024:
                before, _ = tracemalloc.get_traced_memory()
            for name, values in row.items():
                trace.put(name, values)
            trace.commit(k)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        trace.close()
    assert after - before < 16 * 1024, (before, after)
    assert sum(len(b.ticks) for b in read_chunks(trace.path, trace.layout)) == 31 * 1024


def test_a_stop_mid_tick_leaves_the_whole_ticks(tmp_path):
    trace = PlantTrace(tmp_path / "t.spool", N_DG, N_LINE, CHUNK)
    rows = _rows(70)
    for k in range(70):
        for name in ("V_V", "I_t_A", "I_line_A"):  # sampled …
            trace.put(name, rows[name][k])
        if k == 69:
            break  # … and stopped before the command came
        for name in (*ARRAYS[3:], *LATENCIES):
            trace.put(name, rows[name][k])
        trace.commit(k)
    trace.close()
    assert len(trace) == 69
    (batch,) = read_chunks(trace.path, trace.layout)
    np.testing.assert_array_equal(batch.values["V_V"], rows["V_V"][:69])


def test_a_chunk_write_cut_short_by_a_stop_is_written_again_at_close(tmp_path, monkeypatch):
    cuts = []

    def write_half_then_stop(self, data):
        if len(data) > 1000 and not cuts:  # the first chunk: half of it reaches the file
            cuts.append(self._file.write(memoryview(data)[: len(data) // 2]))
            raise KeyboardInterrupt
        original(self, data)

    original = chunk_spool.ChunkSpool._write_all
    monkeypatch.setattr(chunk_spool.ChunkSpool, "_write_all", write_half_then_stop)
    trace, rows = PlantTrace(tmp_path / "t.spool", N_DG, N_LINE, CHUNK), _rows(CHUNK)
    with pytest.raises(KeyboardInterrupt):
        for k in range(CHUNK):
            for name, values in rows.items():
                trace.put(name, values[k])
            trace.commit(k)
    trace.close()
    assert cuts and len(trace) == CHUNK
    (batch,) = read_chunks(trace.path, trace.layout)
    assert np.array_equal(batch.ticks, np.arange(CHUNK))
    np.testing.assert_array_equal(batch.values["applied_V"], rows["applied_V"])


def test_a_restarted_plant_sets_aside_the_spool_its_killed_predecessor_left(tmp_path):
    path = tmp_path / "plant_trace.spool"
    first, _ = _spool(path, 300)
    second, _ = _spool(path, 10)
    assert (first.kept, second.kept) == (None, tmp_path / "plant_trace.spool.1")
    layout = first.layout
    assert [sum(len(b.ticks) for b in read_chunks(p, layout)) for p in (second.kept, path)] == [300, 10]


def _damage(kind: str, path) -> None:
    data = bytearray(path.read_bytes())
    if kind == "truncated":
        del data[-100:]
    elif kind == "flipped byte":
        data[-17] ^= 0x40
    elif kind == "huge tick count":  # the first chunk's row count → 2³¹
        at = data.index(b"PLTC") + 4
        data[at : at + 4] = (2**31).to_bytes(4, "little")
    elif kind == "huge chunk_ticks":
        data[:] = data.replace(b'"chunk_ticks": 64', b'"chunk_ticks": 2147483648')
        data[8:12] = (int.from_bytes(data[8:12], "little") + 8).to_bytes(4, "little")
    elif kind == "a node's spool":
        data[:8] = b"DCMGTLM1"
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("kind", "says"),
    [
        ("truncated", r"truncated at byte \d+: expected \d+ bytes of a chunk of 44 ticks, found \d+"),
        ("flipped byte", r"chunk at byte \d+: expected CRC-32"),
        ("huge tick count", r"expected 1 … 64 ticks and 0 … 0 keyed columns, found 2147483648"),
        ("huge chunk_ticks", r"expected 1 … 1048576 ticks per chunk, found 2147483648"),
        ("a node's spool", "expected it to start with b'DCMGPLT1'"),
    ],
)
def test_a_damaged_spool_is_refused_by_name_and_offset(tmp_path, kind, says):
    trace, _ = _spool(tmp_path / "plant_trace.spool", 300)
    _damage(kind, trace.path)
    with pytest.raises(PlantSpoolError, match=says) as info:
        write_npz(tmp_path / "plant_trace.npz", trace.path, trace.layout, 300, PERIOD_S, [])
    assert str(trace.path) in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plant_trace.spool"]  # no half npz


def test_a_spool_of_another_grid_is_refused(tmp_path):
    trace, _ = _spool(tmp_path / "plant_trace.spool", 10)
    other = PlantTrace(tmp_path / "other.spool", N_DG, N_LINE + 1).layout
    with pytest.raises(PlantSpoolError, match=r"expected columns of \[dtype, shape\]") as info:
        list(read_chunks(trace.path, other))
    assert str(trace.path) in str(info.value)


def _old_record(path, grid, scenario, rows: dict[str, np.ndarray], events) -> None:
    """The recording as cli/plant.py wrote it from the in-RAM columns, all at once."""
    rec = ProcessRecorder(path, "rid", PERIOD_S)
    ticks = np.arange(len(rows["V_V"]))
    Pn = np.array(grid.rated_current_A())
    for i, dg in enumerate(grid.dg):
        name = f"dg{dg.id}"
        rec.scalars(f"/voltage/{name}", ticks, rows["V_V"][:, i])
        rec.scalars(f"/current/{name}", ticks, rows["I_t_A"][:, i])
        rec.scalars(f"/per_unit/{name}", ticks, rows["I_t_A"][:, i] / Pn[i])
        rec.scalars(f"/command/{name}", ticks, rows["command_V"][:, i])
        rec.scalars(f"/applied/{name}", ticks, rows["applied_V"][:, i])
    ends = np.array([0, ticks[-1]])
    rec.scalars("/limits/vsc_min", ends, np.full(ends.size, min(d.vsc_min_V for d in grid.dg)))
    rec.scalars("/limits/vsc_max", ends, np.full(ends.size, max(d.vsc_max_V for d in grid.dg)))
    for k in range(rows["I_line_A"].shape[1]):
        rec.scalars(f"/line_current/line{k + 1}", ticks, rows["I_line_A"][:, k])
    texts = []
    for _tick, idx in events:
        e = scenario.event[int(idx)]
        parts = [f"{c}×{getattr(e, c):g}" for c in ("Z", "I", "P") if getattr(e, c) is not None]
        texts.append(f"t = {e.t_s:g} s: " + (" ".join(parts) or "event"))
    rec.texts("/events", np.array([t for t, _ in events]), texts)
    rec.close()


def test_the_recording_from_the_spool_equals_the_old_in_ram_one(tmp_path, monkeypatch):
    grid, scenario = builtin_grid(), load_scenario("builtin:paper_10s")
    monkeypatch.setattr(chunk_spool, "BATCH_TICKS", 256)
    trace, rows = _spool(tmp_path / "plant_trace.spool", 700, len(grid.line))
    record = SimpleNamespace(trace=trace, ticks=700, events=EVENTS[:1])
    record_plant(tmp_path / "plant.rrd", "rid", grid, scenario, PERIOD_S, record)
    _old_record(tmp_path / "old.rrd", grid, scenario, rows, EVENTS[:1])
    old_rows = entity_rows(tmp_path / "old.rrd")
    assert entity_rows(tmp_path / "plant.rrd") == old_rows and "/line_current/line4" in old_rows
    for entity in old_rows:
        new_t, new_v = scalar_series(tmp_path / "plant.rrd", entity)
        old_t, old_v = scalar_series(tmp_path / "old.rrd", entity)
        assert np.array_equal(new_t, old_t), entity
        np.testing.assert_array_equal(new_v, old_v, err_msg=entity)
    assert not (tmp_path / "plant.rrd.partial").exists()
