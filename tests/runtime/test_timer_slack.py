"""The real-time processes' timer slack (Linux prctl), and the plant's spin that follows it."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a Linux prctl")

PROBE = """
import os, threading
from pathlib import Path
from dcmg.runtime.timer_slack import set_timer_slack, timer_slack_ns
from dcmg.cli.plant import realtime_spin_s
before = int(Path(f"/proc/{os.getpid()}/timerslack_ns").read_text())  # the kernel's own account
now = set_timer_slack(2_000)
assert int(Path(f"/proc/{os.getpid()}/timerslack_ns").read_text()) == 2_000
seen = []
t = threading.Thread(target=lambda: seen.append(timer_slack_ns()))
t.start(); t.join()
print(before, now, seen[0], realtime_spin_s())
"""


def test_a_real_time_process_wakes_within_a_microsecond_and_spins_less():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True).stdout
    before, now, thread, spin = out.split()
    assert int(before) > 2_000 and int(now) == 2_000  # the kernel's default (50 µs) replaced
    assert int(thread) == 2_000  # a thread started afterwards inherits it
    assert float(spin) == 5e-5  # with 1 µs the plant spins 50 µs instead of 200 µs
