"""Soak: a long real-time run with 4 DGs; prints memory and CPU per process, first vs last window.

    python benchmarks/soak.py --minutes 60          # the issue's hour (opt-in)
    python benchmarks/soak.py --minutes 2           # what the test suite runs

Uses the built-in grid; designs it first unless --gains names a gain folder.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from dcmg.runtime.soak import soak, steady_scenario, summarise_samples


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minutes", type=float, default=60.0, help="simulated = wall minutes (time scale 1)")
    parser.add_argument("--gains", help="gain folder (default: design the built-in grid)")
    parser.add_argument("--samples", help="append every /proc sample to this CSV (name,wall_s,rss_B,cpu_s)")
    parser.add_argument(
        "--from-samples", metavar="CSV", help="only print the figures of a samples file (an interrupted soak)"
    )
    args = parser.parse_args()
    if args.from_samples:
        print(
            f"soak samples {args.from_samples}, {args.minutes:g} min run; load average {os.getloadavg()[0]:.1f}"
        )
        _table(summarise_samples(Path(args.from_samples), 60.0 * args.minutes))
        return 0
    with tempfile.TemporaryDirectory(prefix="dcmg-soak-") as tmp:
        work = Path(tmp)
        gains = Path(args.gains) if args.gains else work / "gains"
        if not args.gains:
            subprocess.run(
                [sys.executable, "-m", "dcmg", "design", "--out", str(gains), "--quiet"], check=True
            )
        duration_s = 60.0 * args.minutes
        result = soak(
            gains,
            work / "run",
            duration_s,
            scenario=steady_scenario(work / "soak.toml", duration_s),
            samples_csv=Path(args.samples) if args.samples else None,
        )
    print(
        f"soak: {args.minutes:g} min real time, 4 DGs, load average {os.getloadavg()[0]:.1f}; exit {result.exit_code}; "
        f"post-processing {result.post_processing_s:.0f} s wall; orphans: {', '.join(result.orphans) or 'none'}"
    )
    _table(result.processes)
    return 0


def _table(processes) -> None:
    print(
        f"{'process':>9} {'RSS first':>10} {'RSS last':>9} {'growth':>11} {'slope':>11} {'CPU first':>10} {'CPU last':>9}"
    )
    for p in processes:
        print(
            f"{p.name:>9} {p.rss_first_MiB:>8.1f} M {p.rss_last_MiB:>7.1f} M {p.growth_kiB_per_s:>+6.0f} KiB/s"
            f" {p.rss_slope_kiB_per_s:>+6.1f} KiB/s {100 * p.cpu_share_first:>8.1f} % {100 * p.cpu_share_last:>7.1f} %"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
