"""Benchmark: the runtime side by side in one invocation, on the loopback transport.

For each grid size: the transport floor (:mod:`transport_floor`: hub, filters, plant-like
and node-like clients, no codec, law or plant), the lockstep run's node-steps/s and its
share of that floor, then real-time runs at each time scale with missed / late /
duplicate command shares, skipped ticks and the command latency p50 / p99 / max, and each
run's CPU per tick by process (the plant's tick loop, the nodes, the hub threads) and the
CPU time the host took from this virtual machine meanwhile (steal: it stalls the run). The
per-tick CPU breakdown (:mod:`tick_cost`) and the load average before and after are
printed too: on a shared machine every figure is pessimistic. With ``--rt-priority N``
every real-time run is made twice, under the ordinary scheduler and with the tick loops at
SCHED_FIFO N (``dcmg up --rt-priority``), one row each (column ``sched``). Real-time runs
hold the CPU latency request of their default (0 µs where the OS takes it,
:mod:`dcmg.runtime.cpu_latency`); with ``--cpu-latency-us N`` the floor and the lockstep
runs hold N too, so they compare under the same idle states.

Run: python benchmarks/runtime.py [--dgs 4,8,16] [--scales 1.0,0.5,0.2] [--seconds 2]
     [--realtime-seconds 10] [--floor-ticks 3000] [--rt-priority N] [--cpu-latency-us N]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import tick_cost
import transport_floor

from dcmg.cli import main as dcmg
from dcmg.runtime.cpu_latency import CpuLatencyRequest


def steal_ms() -> float:
    """The time the host has taken this virtual machine's CPUs from it so far, summed over
    them [ms] (``/proc/stat``'s steal column; 0 where there is none): a stall it causes is no
    run's doing."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    except OSError:
        return 0.0
    return 1000 * int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} CPUs"


def design(folder: Path, n: int) -> tuple[str, Path]:
    grid = "builtin:paper_4dg"
    if n != 4:
        grid = str(folder / f"grid{n}.toml")
        dcmg(["grid", "generate", "--dgs", str(n), "--seed", "1", "--out", grid])
    out = folder / f"design{n}"
    dcmg(["design", grid, "--out", str(out), "--samples", "1000", "--quiet"])
    return grid, out


def up(
    grid: str,
    gains: Path,
    out: Path,
    seconds: str,
    mode: str,
    scale: float,
    priority: int | None = None,
    cpu_latency_us: int | None = None,
) -> dict:
    argv = ["up", grid, "--gains", str(gains), "--duration", seconds, "--out", str(out)]
    argv += ["--mode", mode, "--time-scale", str(scale), "--max-missed-pct", "100", "--no-plot"]
    argv += [] if priority is None else ["--rt-priority", str(priority)]
    argv += [] if cpu_latency_us is None else ["--cpu-latency-us", str(cpu_latency_us)]
    stolen = steal_ms()
    dcmg(argv)
    summary = json.loads((out / "summary.json").read_text())
    summary["steal_ms"] = steal_ms() - stolen
    return summary


def realtime_row(n: int, scale: float, priority: int | None, s: dict) -> str:
    owed = max(1, s["ticks"] * n)
    lat = s.get("command_latency_s") or {}
    ms = [1e3 * lat.get(k, float("nan")) for k in ("p50", "p99", "max")]
    sched = "other" if priority is None else f"fifo{priority}"
    return (
        f"{n:>4} {scale:>6g} {sched:>6} {100 * s['missed_commands'] / owed:>8.2f}% {100 * s['late_commands'] / owed:>7.2f}% "
        f"{s.get('duplicate_commands', 0):>5} {s.get('skipped_ticks', 0):>8} {ms[0]:>8.3f} {ms[1]:>8.3f} {ms[2]:>8.3f} "
        f"{1e3 * s['worst_steady_voltage_error_V']:>9.1f} {100 * s['final_sharing_spread_pu']:>7.2f}%  "
        f"{cpu_row(s.get('cpu_per_tick_us') or {})}   {s['steal_ms']:6.0f}"
    )


def cpu_row(cpu: dict) -> str:
    """The run's CPU per tick by process (summary.json's cpu_per_tick_us)."""
    nodes = [v for v in (cpu.get("nodes") or {}).values() if v is not None]
    hubs = " ".join(f"{k} {v:.0f}" for k, v in (cpu.get("hub") or {}).items() if v is not None)
    plant = cpu.get("plant")
    node = sum(nodes) / len(nodes) if nodes else float("nan")
    return f"{plant if plant is not None else float('nan'):6.0f} {node:6.0f}   {hubs}"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dgs", default="4,8,16")
    p.add_argument("--scales", default="1.0,0.5,0.2")
    p.add_argument("--seconds", default="2", help="simulated seconds per lockstep run")
    p.add_argument("--realtime-seconds", default="10", help="simulated seconds per real-time run")
    p.add_argument("--floor-ticks", type=int, default=3000)
    p.add_argument("--rt-priority", type=int, help="also run each real-time case at this SCHED_FIFO priority")
    p.add_argument(
        "--cpu-latency-us", type=int, help="hold this CPU latency request in every run and the floor"
    )
    args = p.parse_args()
    held = args.cpu_latency_us
    priorities = [None] if args.rt_priority is None else [None, args.rt_priority]
    sizes = [int(x) for x in args.dgs.split(",")]
    scales = [float(x) for x in args.scales.split(",")]
    print(f"runtime benchmark over dcmg-loopback, T_s = 1 ms; {load()}")
    lockstep, realtime = [], []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for n in sizes:
            grid, gains = design(folder, n)
            if n == sizes[0]:
                tick_cost.print_costs(gains, 2000)
            with CpuLatencyRequest(held) if held is not None else contextlib.nullcontext():
                floor = transport_floor.run(n, args.floor_ticks, False)
            s = up(grid, gains, folder / f"lockstep{n}", args.seconds, "lockstep", 1.0, None, held)
            lockstep.append((n, s["node_steps_per_s"], floor, s.get("cpu_per_tick_us") or {}))
            for scale in scales:
                for prio in priorities:
                    out = folder / f"rt{n}_{scale}_{prio}"
                    s = up(grid, gains, out, args.realtime_seconds, "realtime", scale, prio, held)
                    realtime.append((n, scale, prio, s))
    print(f"\nlockstep, {args.seconds} s simulated, next to the transport floor of the same invocation")
    print(
        f"{'DGs':>4} {'node-steps/s':>13} {'floor':>8} {'share':>7}   CPU per tick [µs]: plant, node mean, hubs"
    )
    for n, steps, floor, cpu in lockstep:
        print(f"{n:>4} {steps:>13.0f} {floor:>8.0f} {100 * steps / floor:>6.1f}%   {cpu_row(cpu)}")
    said = {s.get("cpu_latency_request", "") for *_, s in realtime}
    print(f"\nreal time, {args.realtime_seconds} s simulated (missed/late: share of the commands owed)")
    print(
        f"CPU latency request: {', '.join(sorted(said))}; floor and lockstep: {held if held is not None else 'none'}"
    )
    print(
        f"{'DGs':>4} {'scale':>6} {'sched':>6} {'missed':>9} {'late':>8} {'dup':>5} {'skipped':>8} "
        f"{'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'worst mV':>9} {'spread':>8}  CPU/tick µs: plant, node, hubs"
        "   stolen ms"
    )
    for n, scale, prio, s in realtime:
        print(realtime_row(n, scale, prio, s))
    print(f"\n{load()}")


if __name__ == "__main__":
    main()
