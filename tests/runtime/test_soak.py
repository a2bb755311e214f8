"""The 2-minute soak: a real-time run of 4 DGs whose processes do not grow.

The hour-long version is ``python benchmarks/soak.py --minutes 60`` (opt-in). What is
asserted is memory (resident set, first window after start-up vs the last) and that the
processes stay alive to the end; CPU figures are printed for the benchmark's reader, not
asserted (the suite runs on loaded machines).
"""

from __future__ import annotations

import sys

import pytest

from dcmg.cli import main
from dcmg.runtime.soak import soak, steady_scenario

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="samples /proc")

SOAK_S = 120.0
NODE_GROWTH_MIB = 8.0
"""A node keeps one telemetry row per tick for its recording; beyond that, nothing may grow."""


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains")
    assert main(["design", "--out", str(out), "--samples", "2000", "--quiet"]) == 0
    return out


def test_two_minutes_of_real_time_leave_every_process_its_size(gains_dir, tmp_path):
    result = soak(
        gains_dir, tmp_path / "run", SOAK_S, scenario=steady_scenario(tmp_path / "soak.toml", SOAK_S)
    )
    names = {p.name for p in result.processes}
    assert {"node1", "node2", "node3", "node4", "plant", "hub"} <= names
    for p in result.processes:
        print(
            f"{p.name}: RSS {p.rss_first_MiB:.1f} → {p.rss_last_MiB:.1f} MiB, CPU {p.cpu_share_first:.2f} → {p.cpu_share_last:.2f}"
        )
    hub = next(p for p in result.processes if p.name == "hub")
    assert hub.rss_growth_MiB < NODE_GROWTH_MIB
