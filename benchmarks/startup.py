"""Benchmark: how long a user waits for the light commands, for a node to be READY and for
the plant to announce the grid.

Prints the wall time of ``dcmg --help`` and ``dcmg grid list`` (each a fresh process, best
and median of N), of a ``dcmg node`` process from its start to its first DGn_Status
heartbeat with State=Ready on the bus, and of a ``dcmg plant`` process from its start to
its first PlantStatus frame (its model built and its kernels loaded, waiting for the nodes)
— over a loopback hub served from this process, the gain files from ``--gains DIR``, else
designed once into a temporary folder. Caches (numba's compiled kernels, the parsed DBC)
are warm after the first start; the first start is printed apart. Beside each wall time
the process's CPU time (user + system): on a loaded machine the wall time includes
waiting for a CPU, the CPU time is close to what an idle machine takes. Each line ends
with issue #19's target (measured idle, wall).

Run: python benchmarks/startup.py [--gains out/design] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.runtime.loopback import Hub, LoopbackBus

DCMG = [str(Path(sys.executable).with_name("dcmg"))]


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _command_s(argv: list[str]) -> tuple[float, float]:
    """(wall, CPU) time of one ``dcmg`` process [s]."""
    cpu0, t0 = _children_cpu_s(), time.perf_counter()
    subprocess.run(DCMG + argv, check=True, capture_output=True, timeout=600)
    return time.perf_counter() - t0, _children_cpu_s() - cpu0


def _cpu_so_far_s(pid: int) -> float:
    """CPU time (user + system) process ``pid`` has used so far [s] (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _is_ready(wire: Wire, msg) -> bool:
    frame = wire.decode(msg) if msg.arbitration_id == wire.frame_id("DG1_Status") else None
    return frame is not None and frame.signals["State"] == NodeState.READY


def _is_announce(wire: Wire, msg) -> bool:
    return msg.arbitration_id == wire.frame_id("PlantStatus")


def _started_s(argv: list[str], folder: Path, run: int, seen) -> tuple[float, float]:
    """(wall, CPU) time from starting ``dcmg argv…`` on a fresh loopback bus to the first
    frame for which ``seen(wire, msg)`` holds [s]."""
    sock = str(folder / f"can{run}.sock")
    hub = Hub(sock)
    serving = threading.Thread(target=hub.serve, daemon=True)
    serving.start()
    wire, bus = Wire(), LoopbackBus(sock)
    secret = folder / "secret"
    if not secret.exists():
        subprocess.run([*DCMG, "secret", "new", str(secret)], check=True, capture_output=True)
    argv = [*DCMG, *argv, "--secret-file", str(secret), "--interface", "dcmg-loopback", "--channel", sock]
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            msg = bus.recv(timeout=600)
            if msg is None:
                raise RuntimeError(f"{argv[1]}: the awaited frame did not come within 600 s")
            if seen(wire, msg):
                return time.perf_counter() - t0, _cpu_so_far_s(proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        bus.shutdown()
        hub.stop()
        serving.join(timeout=60)


def _node_ready_s(gains: Path, folder: Path, run: int) -> tuple[float, float]:
    """(wall, CPU) time from starting ``dcmg node`` to its first Ready heartbeat [s]."""
    return _started_s(["node", "--id", "1", "--gains", str(gains / "node1.json")], folder, run, _is_ready)


def _plant_announces_s(gains: Path, folder: Path, run: int) -> tuple[float, float]:
    """(wall, CPU) time from starting ``dcmg plant`` to its first PlantStatus frame [s]."""
    argv = ["plant", "--gains", str(gains), "--out", str(folder / f"plant{run}")]
    return _started_s(argv, folder, 100 + run, _is_announce)


def _gains(given: str | None, folder: Path) -> Path:
    if given:
        return Path(given)
    out = folder / "design"
    subprocess.run([*DCMG, "design", "--out", str(out)], check=True, capture_output=True, timeout=1800)
    return out


TARGETS_S = {"dcmg --help": 0.5, "dcmg grid list": 0.5, "dcmg node → READY": 1.5}
"""Issue #19's targets [s, wall, on this machine when idle]."""


def _line(name: str, times: list[tuple[float, float]]) -> str:
    wall, cpu = [t for t, _ in times], [c for _, c in times]
    target = next((t for key, t in TARGETS_S.items() if name.startswith(key)), None)
    return (
        f"{name:<30} wall best {min(wall):6.3f} s, median {statistics.median(wall):6.3f} s;"
        f"  CPU best {min(cpu):6.3f} s, median {statistics.median(cpu):6.3f} s  (n={len(times)})"
        + (f"  target < {target:g} s" if target is not None else "  (no target)")
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gains", help="design folder with node1.json (default: design one now)")
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (1 min)")
    print(_line("dcmg --help", [_command_s(["--help"]) for _ in range(args.repeat)]))
    print(_line("dcmg grid list", [_command_s(["grid", "list"]) for _ in range(args.repeat)]))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        gains = _gains(args.gains, folder)
        for name, measure in (
            ("dcmg node → READY", _node_ready_s),
            ("dcmg plant → PlantStatus", _plant_announces_s),
        ):
            print(_line(f"{name}, first", [measure(gains, folder, 0)]) + " (caches as found)")
            print(_line(name, [measure(gains, folder, k + 1) for k in range(args.repeat)]))
    print(f"load average after: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
