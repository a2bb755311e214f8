"""Benchmark: what a wake-up costs on this machine, with idle CPUs sleeping and with the CPU
latency request held (:mod:`dcmg.runtime.cpu_latency`).

Two processes pass 16 bytes back and forth over a socket pair, each waiting in ``select``
as the run's processes do, with a 0.5 ms pause between round trips (so the CPUs go idle as
between ticks). Printed: the round trip's p50 / p99 / max in µs, the OS placing the two
processes (normally on different CPUs), then both pinned to one CPU, then with the request
of 0 µs held (where the OS takes it: root, or write access to /dev/cpu_dma_latency). A tick
of a run is four such wake-ups in a row (plant → hub → node → hub → plant).

Run: python benchmarks/wakeup.py [round trips, default 5000]
"""

from __future__ import annotations

import os
import select
import socket
import sys
import time

from dcmg.runtime.cpu_latency import CpuLatencyRefused, CpuLatencyRequest


def round_trips_us(n: int, cpu: int | None = None) -> list[float]:
    """``n`` round trips [µs], sorted; both processes on ``cpu`` if given."""
    a, b = socket.socketpair()
    allowed = os.sched_getaffinity(0)
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    pid = os.fork()
    if pid == 0:
        for _ in range(n):
            select.select([b], [], [], 2.0)
            b.send(b.recv(64))
        os._exit(0)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        a.send(bytes(16))
        select.select([a], [], [], 2.0)
        a.recv(64)
        out.append(1e6 * (time.perf_counter() - t))
        time.sleep(0.0005)
    os.waitpid(pid, 0)
    if cpu is not None:
        os.sched_setaffinity(0, allowed)
    a.close()
    b.close()
    return sorted(out)


def row(label: str, us: list[float]) -> str:
    n = len(us)
    return f"  {label:<44} p50 {us[n // 2]:7.1f}  p99 {us[int(0.99 * n)]:7.1f}  max {us[-1]:8.0f}"


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    one, five, _ = os.getloadavg()
    print(f"round trip between two processes, {n} times [µs]; load average {one:.2f} {five:.2f}")
    print(row("placed by the OS, idle CPUs sleeping", round_trips_us(n)))
    first = min(os.sched_getaffinity(0))
    print(row(f"both on CPU {first}", round_trips_us(n, cpu=first)))
    try:
        with CpuLatencyRequest(0):
            print(row("placed by the OS, CPU latency request 0 µs", round_trips_us(n)))
    except CpuLatencyRefused as exc:
        print(f"  with the CPU latency request: not measured ({exc})")


if __name__ == "__main__":
    main()
