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

# slow: the 2-minute run itself plus about 3 minutes of `dcmg up` post-processing (1.2 million
# frames into statistics, ASC, BLF and the merged recording): 6.3 min here, which the CI
# budget does not hold yet. Measured: hub +0, nodes +27…31, plant +112 KiB/s.
pytestmark = [
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="samples /proc"),
    pytest.mark.slow,
]

SOAK_S = 120.0
GROWTH_KIB_PER_S = {"hub": 16.0, "node": 256.0, "plant": 1024.0}
"""Resident-memory growth allowed per second of a 1 kHz run: a node's recording keeps
≈ 80 B a tick and the plant's trace ≈ 330 B (numeric columns); a dict a tick was ≈ 2.9 KiB."""


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains")
    assert main(["design", "--out", str(out), "--samples", "2000", "--quiet"]) == 0
    return out


def test_two_minutes_of_real_time_leave_every_process_its_size(gains_dir, tmp_path):
    result = soak(
        gains_dir, tmp_path / "run", SOAK_S, scenario=steady_scenario(tmp_path / "soak.toml", SOAK_S)
    )
    assert {p.name for p in result.processes} == {"node1", "node2", "node3", "node4", "plant", "hub"}
    for p in result.processes:
        print(
            f"{p.name}: RSS {p.rss_first_MiB:.1f} → {p.rss_last_MiB:.1f} MiB ({p.growth_kiB_per_s:+.0f} KiB/s)"
        )
        assert p.growth_kiB_per_s < GROWTH_KIB_PER_S[p.name.rstrip("0123456789")], p
