"""The soak: a real-time run of 4 DGs whose processes neither grow nor slow down, and leave
no process behind.

The 2-minute version runs in the default suite (issue #17: "CI runs a 2-minute version");
a 10-minute one is ``-m slow``; the hour is ``python benchmarks/soak.py --minutes 60``.
Asserted per process: the least-squares slope of its resident set over 20–90 % of the run
against a bound per role, and its CPU per wall second in the last window against the first
(a tick whose cost grows, such as a catch-up loop, shows there); no orphan once ``dcmg up``
has exited. The bounds come from measured runs (docs/security.md, "Soak") with margin.
"""

from __future__ import annotations

import sys

import pytest

from dcmg.cli import main
from dcmg.runtime.soak import soak, steady_scenario

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="samples /proc")

SLOPE_KIB_PER_S = {"hub": 16.0, "launcher": 32.0, "node": 16.0, "plant": 16.0}
"""RSS slope allowed per role [KiB/s]. Measured (2026-12, this 2-core machine, 1 kHz real
time, load 20–29): over 2 minutes hub +0.1 … +1.8, launcher +5.3 … +11.8 (its logger
warming up: +0.2 over the hour). A dict per tick (the old trace, ≈ 2.9 KiB a tick) would be
≈ 2 900 KiB/s. Nodes, their telemetry spooled to disk (load 3–9, three runs): −0.0 … +0.1
KiB/s (before the spool +118.8 idle). The plant, its trace in RAM (196 B a tick): +228.5 at
load 4, +260.6 at load 4–6; with its trace and its absence spans spooled to disk
(runtime/plant_trace.py, runtime/presence.py): +0.1 at load 3–4 (trace alone, the spans
still in a list: +89.0). Every role's bound but the launcher's is a flat process's noise
with margin: it catches 16 B a tick kept at 1 kHz."""
STEP_S = 30.0
"""Load steps every 30 s: the metrics simulate the plant once per step after the run, so
fewer steps keep the test's post-processing short; the processes' work per tick is the same."""
CPU_GROWTH = 1.5
CPU_SLACK = 0.03
"""The last window's CPU share may be at most 1.5 × the first's + 0.03 cores (measured:
equal within ±10 % on a shared machine; the catch-up loop of issue #17 grew 7000×)."""


@pytest.fixture(scope="module")
def gains_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("gains")
    assert main(["design", "--out", str(out), "--samples", "1000", "--quiet"]) == 0
    return out


def _check(result) -> None:
    assert result.orphans == (), f"processes left behind: {result.orphans}"
    assert {p.name for p in result.processes} == {
        "node1",
        "node2",
        "node3",
        "node4",
        "plant",
        "hub",
        "launcher",
    }
    for p in result.processes:
        print(
            f"{p.name}: RSS {p.rss_first_MiB:.1f} → {p.rss_last_MiB:.1f} MiB, slope {p.rss_slope_kiB_per_s:+.1f} "
            f"KiB/s; CPU {100 * p.cpu_share_first:.1f} → {100 * p.cpu_share_last:.1f} %"
        )
        assert p.rss_slope_kiB_per_s < SLOPE_KIB_PER_S[p.name.rstrip("0123456789")], p
        assert p.cpu_share_last <= CPU_GROWTH * p.cpu_share_first + CPU_SLACK, p
    print(f"post-processing {result.post_processing_s:.0f} s wall")


def test_two_minutes_of_real_time_neither_grow_nor_slow_any_process(gains_dir, tmp_path):
    result = soak(
        gains_dir, tmp_path / "run", 120.0, scenario=steady_scenario(tmp_path / "soak.toml", 120.0, STEP_S)
    )
    _check(result)


@pytest.mark.slow
def test_ten_minutes_of_real_time_neither_grow_nor_slow_any_process(gains_dir, tmp_path):
    result = soak(
        gains_dir, tmp_path / "run", 600.0, scenario=steady_scenario(tmp_path / "soak.toml", 600.0, STEP_S)
    )
    _check(result)
