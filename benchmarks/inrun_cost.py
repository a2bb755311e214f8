"""Benchmark: where the CPU of a tick goes inside a running virtual microgrid.

``benchmarks/tick_cost.py`` measures a node's and the plant's tick in one warm process; this
runs the real thing (``dcmg up``, lockstep, the loopback hub) with every node and the plant
timing the pieces of their ticks (``time.process_time`` around the functions named in
``benchmarks/inrun/sitecustomize.py``) and prints µs of CPU per plant tick for each piece.
The gap between the two is what six processes taking turns on the cores cost.

Run: python benchmarks/inrun_cost.py DESIGN_FOLDER [simulated seconds, default 5]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).parent


def main() -> None:
    start = os.getloadavg()
    design = sys.argv[1]
    seconds = sys.argv[2] if len(sys.argv) > 2 else "5"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "times"
        out.mkdir()
        env = dict(os.environ, DCMG_INRUN_DIR=str(out))
        env["PYTHONPATH"] = os.pathsep.join([str(HERE / "inrun"), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        )
        argv = [sys.executable, "-m", "dcmg", "up", "--gains", design, "--duration", seconds]
        argv += ["--out", str(Path(tmp) / "run"), "--no-recording", "--no-plot"]
        run = subprocess.run(argv, env=env, capture_output=True, text=True)
        if run.returncode != 0:
            sys.exit(f"dcmg up failed ({run.returncode}):\n{run.stderr}")
        summary = json.loads((Path(tmp) / "run" / "summary.json").read_text(encoding="utf-8"))
        report(out, int(summary["ticks"]))
    cpu = summary["cpu_per_tick_us"]
    nodes = " ".join(f"{float(v):.0f}" for _, v in sorted(cpu["nodes"].items()))
    print(
        f"whole processes (the run's summary, timers included) [µs]: plant {cpu['plant']:.0f}, nodes {nodes}"
    )
    one, five, _ = os.getloadavg()
    print(
        f"load average {one:.2f} {five:.2f} on {os.cpu_count()} CPUs (at the start {start[0]:.2f} {start[1]:.2f})"
    )


def report(folder: Path, ticks: int) -> None:
    """µs of CPU per plant tick for each timed piece, and its calls per tick, the nodes averaged."""
    by_role: dict[str, dict[str, list[tuple[int, float]]]] = defaultdict(lambda: defaultdict(list))
    for path in sorted(folder.glob("*.tsv")):
        role = path.stem.split("-")[0]
        for line in path.read_text(encoding="utf-8").splitlines():
            label, calls, cpu_s = line.split("\t")
            by_role[role][label].append((int(calls), float(cpu_s)))
    print(f"CPU per tick inside a lockstep run of {ticks} ticks [µs] (nodes: the mean of the nodes)")
    for role in ("plant", "node"):
        for label, values in by_role[role].items():
            cpu_us = 1e6 * sum(c for _, c in values) / len(values) / ticks
            calls = sum(n for n, _ in values) / len(values) / ticks
            print(f"  {role:5s} {label:40s} {cpu_us:8.1f}   ({calls:.2f} calls per tick)")


if __name__ == "__main__":
    main()
