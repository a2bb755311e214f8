"""The plant's exit from its trace spool: how long plant_trace.npz, the latency percentiles
and the recording take for a run of a given length, and the process's peak resident set.

    python benchmarks/plant_exit.py MINUTES FOLDER [--no-rrd]

Writes a synthetic spool of MINUTES at 1 kHz (4 DGs, 4 lines, the builtin grid) into FOLDER,
then converts it as ``dcmg plant`` does at exit, each step timed (wall clock), and prints the
peak RSS (``ru_maxrss``) after each.
"""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from dcmg.cli.plant import record_plant
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.plant_trace import ARRAYS, LATENCIES, PlantTrace, latency_percentiles_s, write_npz

PERIOD_S = 1e-3


def _peak_MiB() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _spool(folder: Path, ticks: int, n_dg: int, n_line: int) -> PlantTrace:
    rng = np.random.default_rng(0)
    rows = {name: rng.normal(48.0, 1.0, (1024, n_dg)) for name in (*ARRAYS, *LATENCIES)}
    rows["I_line_A"] = rng.normal(0.0, 1.0, (1024, n_line))
    rows["saturated"] = rng.random((1024, n_dg)) < 0.1
    trace = PlantTrace(folder / "plant_trace.spool", n_dg, n_line)
    for k in range(ticks):
        for name, values in rows.items():
            trace.put(name, values[k % 1024])
        trace.commit(k)
    trace.close()
    return trace


def main() -> None:
    minutes, folder = float(sys.argv[1]), Path(sys.argv[2])
    grid, scenario = builtin_grid(), load_scenario("builtin:paper_10s")
    ticks = round(minutes * 60 / PERIOD_S)
    t0 = time.monotonic()
    trace = _spool(folder, ticks, grid.n_dg, len(grid.line))
    size_MB = trace.path.stat().st_size / 1e6
    print(
        f"spool: {ticks} ticks, {size_MB:.0f} MB, written in {time.monotonic() - t0:.1f} s; peak {_peak_MiB():.0f} MiB"
    )
    steps = {
        "latency p50/p99/max": lambda: latency_percentiles_s(trace.path, trace.layout),
        "plant_trace.npz": lambda: write_npz(
            folder / "plant_trace.npz", trace.path, trace.layout, ticks, PERIOD_S, []
        ),
    }
    if "--no-rrd" not in sys.argv:
        record = SimpleNamespace(trace=trace, ticks=ticks, events=[])
        steps["plant.rrd"] = lambda: record_plant(
            folder / "plant.rrd", "bench", grid, scenario, PERIOD_S, record
        )
    for what, step in steps.items():
        t0 = time.monotonic()
        step()
        print(f"{what}: {time.monotonic() - t0:.1f} s; peak RSS so far {_peak_MiB():.0f} MiB")


if __name__ == "__main__":
    main()
