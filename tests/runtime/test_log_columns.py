"""The columnar post-processing of can.log gives what python-can's frame-by-frame path gave:
the same bus statistics, the same 100 ms windows, the same ASC lines and the same BLF bytes."""

from __future__ import annotations

import dataclasses
import json
import random

import can
import numpy as np
import pytest

from dcmg.contract.wire import Wire
from dcmg.runtime import can_log, log_columns
from dcmg.runtime.can_log import HIL, MICROGRID, vector_channels
from dcmg.runtime.log_formats import ChannelNumbers, read_log, write_log

ROLES = {"vcan0": HIL, "vcan1": MICROGRID}


def _recorded(path, seed: int = 3, frames: int = 3000):
    """A candump log written by python-can's own writer: the two buses, real DBC frames, ids
    outside the DBC, every DLC 0 … 8, extended ids, both directions, waiting before the first
    and after the last PlantSync, an unknown third bus and timestamps that step back."""
    rng, wire = random.Random(seed), Wire()
    sync = wire.frame_id("PlantSync")
    ids = [m.frame_id for m in wire.db.messages] + [0x7FF, 0x123]
    with can.Logger(str(path)) as log:
        for k in range(frames):
            t = 1797456235.0 + 0.0007 * k + (-0.0005 if k % 97 == 0 else 0.0)
            running = 200 <= k < frames - 300
            arb = sync if running and k % 5 == 0 else rng.choice(ids)
            extended = arb != sync and rng.random() < 0.05
            dlc = 8 if arb == sync else rng.randint(0, 8)
            msg = can.Message(
                timestamp=round(t, 6),
                arbitration_id=(arb | 0x1000000) if extended else arb,
                is_extended_id=extended,
                is_rx=rng.random() < 0.9,
                dlc=dlc,
                data=bytes(rng.randrange(256) for _ in range(dlc)),
                channel=rng.choice(["vcan0", "vcan1", "vcan1", "other"]),
            )
            log.on_message_received(msg)
    return path


@pytest.fixture(params=[None, 4096], ids=["one-chunk", "4-KiB-chunks"])
def candump(request, tmp_path, monkeypatch):
    if request.param:
        monkeypatch.setattr(log_columns, "CHUNK_BYTES", request.param)
    return _recorded(tmp_path / "can.log")


def test_columns_equal_python_cans_messages(candump):
    cols = list(log_columns.chunks(candump))
    for got, want in zip(
        (log_columns.message(c, k) for c in cols for k in range(len(c))), read_log(candump), strict=True
    ):
        assert got.equals(want, timestamp_delta=0.0), (got, want)
        assert got.channel == want.channel and got.is_rx == want.is_rx


def test_statistics_and_windows_equal_the_frame_by_frame_path(candump):
    fast, slow = can_log._count_columns(candump), can_log._count_messages(candump)
    assert (fast.counts, fast.totals, fast.dlc) == (slow.counts, slow.totals, slow.dlc)
    stats = can_log.bus_statistics(candump, ROLES, 2.0, 500_000)
    json.dumps([dataclasses.asdict(b) for b in stats])  # plain numbers, as summary.json needs
    counter = can_log._WindowCounter(1e-3, 0.1)
    for c in log_columns.chunks(candump):
        counter.add(c)
    want = can_log._windows_of_messages(candump, 1e-3, 0.1)
    assert counter.result() == want
    assert len(want["vcan1"]) >= 5  # ≥ 500 ticks of 1 ms: at least five 100 ms windows


def test_asc_and_blf_equal_python_cans_writers(candump, tmp_path):
    channels = vector_channels(ROLES)
    windows = can_log.export_and_window(candump, channels, 1e-3, 500_000)
    ref = tmp_path / "ref"
    ref.mkdir()
    for ext in (".asc", ".blf"):
        write_log(read_log(candump), ref / f"can{ext}", ChannelNumbers(dict(channels)))
    assert candump.with_suffix(".blf").read_bytes() == (ref / "can.blf").read_bytes()
    fast, slow = (p.read_text().splitlines() for p in (candump.with_suffix(".asc"), ref / "can.asc"))
    assert fast[0].startswith("date ") and slow[0].startswith("date ")  # the writer's wall clock
    assert fast[1:] == slow[1:]
    want = can_log.windows_from_counts(can_log._windows_of_messages(candump, 1e-3, 0.1), 1e-3, 500_000, 0.1)
    for a, b in zip(windows, want, strict=True):
        assert a.label == b.label and np.array_equal(a.ticks, b.ticks) and np.array_equal(a.load, b.load)
        assert a.load_by_message.keys() == b.load_by_message.keys()


@pytest.mark.parametrize(
    "line",
    [
        "(1797456235.000100) vcan1 301#R R",
        "(1797456235.000100) vcan1 301##1AABB R",
        "(1797456235.0001) vcan1 301#AA R",
    ],
    ids=["remote", "fd", "four-decimals"],
)
def test_a_log_the_fast_path_does_not_take_is_read_by_python_can(tmp_path, line):
    path = _recorded(tmp_path / "can.log", frames=400)
    path.write_text(path.read_text() + line + "\n")
    with pytest.raises(log_columns.NotCanonical):
        list(log_columns.chunks(path))
    buses = can_log.bus_statistics(path, ROLES, 0.1, 500_000)  # falls back, still counts it
    assert sum(b.frames_in_log for b in buses) == 401
    can_log.export_vector_logs(path, vector_channels(ROLES))
    assert len(list(read_log(path.with_suffix(".blf")))) == 401
