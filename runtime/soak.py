"""Long real-time runs: does any process grow in memory or in CPU per simulated second?

Samples every process of one ``dcmg up`` run from ``/proc`` (resident memory, CPU time) while
it runs, and compares the first window after the warm-up with the last. A leak, or a tick
whose cost grows (a catch-up loop that never ends), shows as growth; steady work does not.
Linux only (``/proc``). ``benchmarks/soak.py`` prints the figures; a 2-minute version runs in
the test suite.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.errors import DcmgError

PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


class SoakError(DcmgError, RuntimeError):
    """The soak run could not be started or sampled."""


@dataclass(frozen=True)
class Sample:
    """One process at one instant: resident memory [bytes] and CPU time so far [s]."""

    wall_s: float
    rss_bytes: int
    cpu_s: float


@dataclass(frozen=True)
class ProcessSoak:
    """What one process did between the first and the last window of the run."""

    name: str
    rss_first_MiB: float
    rss_last_MiB: float
    cpu_share_first: float
    """CPU seconds per wall second in the first window (1.0 = one core busy)."""
    cpu_share_last: float
    window_gap_s: float
    """Wall time between the two windows' centres [s]."""
    rss_slope_kiB_per_s: float = 0.0
    """Least-squares slope of the resident set over 20–90 % of the run [KiB/s]: steady work
    gives about 0, a kept trace its bytes per second, a leak more."""

    @property
    def rss_growth_MiB(self) -> float:
        return self.rss_last_MiB - self.rss_first_MiB

    @property
    def growth_kiB_per_s(self) -> float:
        """Resident-memory growth per second of the run [KiB/s] (a recording grows by its
        rows; a leak grows faster)."""
        return 1024.0 * self.rss_growth_MiB / self.window_gap_s


@dataclass(frozen=True)
class SoakResult:
    duration_s: float
    exit_code: int
    processes: tuple[ProcessSoak, ...]
    orphans: tuple[str, ...] = ()
    """Processes of the run still alive once ``dcmg up`` had exited (role and pid)."""
    post_processing_s: float = 0.0
    """Wall time from the plant's exit to ``dcmg up``'s (statistics, logs, plots) [s]."""


def _read(pid: int) -> tuple[str, Sample] | None:
    """The process's role (from its command line) and a sample; None once it has gone."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        statm = Path(f"/proc/{pid}/statm").read_text().split()
    except (OSError, IndexError):
        return None
    args = [a.decode(errors="replace") for a in cmdline if a]
    cpu_s = (int(stat[11]) + int(stat[12])) / CLOCK_TICKS_PER_S  # utime + stime
    return _role(args), Sample(time.monotonic(), int(statm[1]) * PAGE_BYTES, cpu_s)


def _role(args: list[str]) -> str:
    if "node" in args and "--id" in args:
        return f"node{args[args.index('--id') + 1]}"
    if "plant" in args:
        return "plant"
    if any(a.endswith("loopback") for a in args):
        return "hub"
    return "launcher"


def _members(run_dir: Path) -> list[int]:
    """Pids of the processes whose command line names ``run_dir``."""
    key = str(run_dir).encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if key in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


def soak(
    gains_dir: Path,
    run_dir: Path,
    duration_s: float,
    *,
    scenario: Path,
    every_s: float = 2.0,
    samples_csv: Path | None = None,
) -> SoakResult:
    """Run ``dcmg up --mode realtime`` for ``duration_s`` and sample its processes (every
    sample also appended to ``samples_csv``: name, wall [s], RSS [bytes], CPU [s])."""
    argv = [sys.executable, "-m", "dcmg", "up", "--gains", str(gains_dir), "--scenario", str(scenario)]
    argv += ["--mode", "realtime", "--out", str(run_dir), "--max-missed-pct", "100"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    series = _sample_until_exit(proc, run_dir, every_s, samples_csv)
    if proc.returncode not in (0, 1):
        raise SoakError(
            f"dcmg up: expected exit status 0 or 1, found {proc.returncode}: {proc.stderr.read()[-2000:]}"
        )
    orphans = tuple(f"{got[0]} (pid {pid})" for pid in _members(run_dir) if (got := _read(pid)) is not None)
    plant = series.get("plant")
    if not plant:
        raise SoakError(f"{run_dir}: expected samples of the plant process, found none")
    return SoakResult(
        duration_s,
        proc.returncode,
        tuple(_summarise(n, s, plant[0].wall_s, duration_s) for n, s in sorted(series.items())),
        orphans,
        series["launcher"][-1].wall_s - plant[-1].wall_s if "launcher" in series else 0.0,
    )


def _sample_until_exit(
    proc: subprocess.Popen, run_dir: Path, every_s: float, samples_csv: Path | None
) -> dict[str, list[Sample]]:
    """Every process of the run every ``every_s`` until ``proc`` exits, by role."""
    series: dict[str, list[Sample]] = {}
    with open(samples_csv or os.devnull, "a", encoding="utf-8") as csv:
        while proc.poll() is None:
            for pid in _members(run_dir):
                got = _read(pid)
                if got is not None:
                    series.setdefault(got[0], []).append(got[1])
                    csv.write(f"{got[0]},{got[1].wall_s:.3f},{got[1].rss_bytes},{got[1].cpu_s:.2f}\n")
            csv.flush()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=every_s)
    return series


def summarise_samples(samples_csv: Path, duration_s: float) -> tuple[ProcessSoak, ...]:
    """The per-process figures of a soak from its samples file (``soak(samples_csv=…)``), for
    a run that was interrupted or is still going (its windows must have passed)."""
    series: dict[str, list[Sample]] = {}
    for line_no, line in enumerate(Path(samples_csv).read_text(encoding="utf-8").splitlines(), start=1):
        try:
            name, wall, rss, cpu = line.split(",")
            series.setdefault(name, []).append(Sample(float(wall), int(rss), float(cpu)))
        except ValueError as exc:
            raise SoakError(
                f"{samples_csv}:{line_no}: expected name,wall_s,rss_B,cpu_s, found {line!r}"
            ) from exc
    if not series.get("plant"):
        raise SoakError(f"{samples_csv}: expected samples of the plant process, found none")
    start = series["plant"][0].wall_s
    return tuple(_summarise(n, s, start, duration_s) for n, s in sorted(series.items()))


def _summarise(name: str, samples: list[Sample], start_s: float, duration_s: float) -> ProcessSoak:
    """First window: 20–40 % of the run after the plant started; last: 70–90 % (the
    start-up before and the post-processing after stay out of both)."""

    def window(a: float, b: float) -> list[Sample]:
        w = [s for s in samples if start_s + a * duration_s <= s.wall_s <= start_s + b * duration_s]
        if len(w) < 2:
            raise SoakError(
                f"{name}: expected at least 2 samples from {a:.0%} to {b:.0%} of the run, found {len(w)}"
            )
        return w

    def share(w: list[Sample]) -> float:
        return (w[-1].cpu_s - w[0].cpu_s) / max(w[-1].wall_s - w[0].wall_s, 1e-9)

    def rss(w: list[Sample]) -> float:
        return max(s.rss_bytes for s in w) / 2**20

    first, last, span = window(0.2, 0.4), window(0.7, 0.9), window(0.2, 0.9)
    wall = np.array([s.wall_s for s in span])
    slope = np.polyfit(wall - wall[0], np.array([s.rss_bytes for s in span]) / 1024.0, 1)[0]
    return ProcessSoak(name, rss(first), rss(last), share(first), share(last), 0.5 * duration_s, float(slope))


def steady_scenario(path: Path, duration_s: float, step_every_s: float = 10.0) -> Path:
    """A scenario of ``duration_s`` whose current loads step on and off every ``step_every_s``."""
    lines = [f'name = "soak"\nduration_s = {duration_s}\n\n[initial]\nZ = 1.0\nI = 0.0\nP = 0.0\n']
    t, on = step_every_s, True
    while t < duration_s:
        lines.append(f"[[event]]\nt_s = {t}\nI = {1.0 if on else 0.0}\n")
        t, on = t + step_every_s, not on
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
