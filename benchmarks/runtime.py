"""Benchmark: lockstep node-steps per second over the loopback transport for 4, 8 and 16
DGs, and the frames per second and share of a 500 kbit/s bus the microgrid traffic takes.

Run: python benchmarks/runtime.py [seconds of simulated time per run, default 2]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

from dcmg.cli import main as dcmg


def main() -> None:
    seconds = sys.argv[1] if len(sys.argv) > 1 else "2"
    print(f"lockstep over dcmg-loopback, {seconds} s simulated per run, T_s = 1 ms")
    print(
        f"{'DGs':>4} {'wall [s]':>9} {'node-steps/s':>13} {'microgrid frames/s':>19} {'load @500k':>11} {'HIL frames/s':>13}"
    )
    for n in (4, 8, 16):
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            grid = "builtin:paper_4dg"
            if n != 4:
                grid = str(folder / f"grid{n}.toml")
                dcmg(["grid", "generate", "--dgs", str(n), "--seed", "1", "--out", grid])
            design, run = folder / "design", folder / "run"
            dcmg(["design", grid, "--out", str(design), "--samples", "1000", "--quiet"])
            dcmg(["up", grid, "--gains", str(design), "--duration", seconds, "--out", str(run)])
            s = json.loads((run / "summary.json").read_text())
            bus, hil = s["bus"].get("can", {}), s["bus"].get("hil", {})
            print(
                f"{n:>4} {s['run_wall_s']:>9.2f} {s['node_steps_per_s']:>13.0f} {bus.get('frames_per_s', 0):>19.0f} "
                f"{100 * bus.get('load', 0):>10.1f}% {hil.get('frames_per_s', 0):>13.0f}"
            )


if __name__ == "__main__":
    main()
