"""Post-processing of a run's can.log: frames per second of CPU, python-can's frame-by-frame
path against the columnar one (:mod:`dcmg.runtime.log_columns`), and whether they agree.

    python benchmarks/post_processing.py out/run/can.log

Times are CPU seconds of this process (``time.process_time``), with the load average.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from dcmg.runtime import can_log
from dcmg.runtime.can_log import HIL, MICROGRID, vector_channels
from dcmg.runtime.log_formats import ChannelNumbers, read_log, write_log

ROLES = {"hil": HIL, "can": MICROGRID, "vcan0": HIL, "vcan1": MICROGRID}


def _cpu(fn):
    t = time.process_time()
    out = fn()
    return out, time.process_time() - t


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("log", help="a run's candump can.log")
    parser.add_argument("--fast-only", action="store_true", help="skip python-can's path (long logs)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dcmg-post-") as tmp:
        fast_log, slow_dir = Path(tmp) / "can.log", Path(tmp) / "slow"
        shutil.copy(args.log, fast_log)
        channels = vector_channels(ROLES)
        (counted, windows), fast_s = _cpu(
            lambda: (
                can_log._count_columns(fast_log),
                can_log.export_and_window(fast_log, channels, 1e-3, 500_000),
            )
        )
        frames = sum(counted.totals.values())
        print(f"{frames} frames, load average {os.getloadavg()[0]:.1f}")
        print(
            f"columnar: statistics + ASC + BLF + windows in {fast_s:.1f} s CPU, {frames / fast_s:,.0f} frames/s"
        )
        if args.fast_only:
            return 0
        slow_dir.mkdir()

        def slow():
            ref = can_log._count_messages(fast_log)
            for ext in (".asc", ".blf"):
                write_log(read_log(fast_log), slow_dir / f"can{ext}", ChannelNumbers(dict(channels)))
            return ref, can_log._windows_of_messages(fast_log, 0.1)

        (ref, per), slow_s = _cpu(slow)
        print(f"python-can: the same in {slow_s:.1f} s CPU, {frames / slow_s:,.0f} frames/s")
        same = (counted.counts, counted.totals, counted.dlc) == (ref.counts, ref.totals, ref.dlc)
        same &= fast_log.with_suffix(".blf").read_bytes() == (slow_dir / "can.blf").read_bytes()
        asc = [p.read_text().splitlines()[1:] for p in (fast_log.with_suffix(".asc"), slow_dir / "can.asc")]
        same &= asc[0] == asc[1]
        same &= [w.load.tolist() for w in windows] == [
            w.load.tolist() for w in can_log.windows_from_counts(per, 1e-3, 500_000, 0.1)
        ]
        print(f"identical results: {same}; load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
