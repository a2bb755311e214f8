"""Benchmark: the plant's whole lockstep tick in one warm process, on the loopback transport.

The real :class:`~dcmg.runtime.plant_process.PlantProcess`, authenticated: ``send_tick``
(sample, seal and send PlantSync and every measurement to a loopback hub served by a thread
of this process), ``drain`` of one authenticated command per DG for that tick (handed over
by a stand-in receiver as the transport would: records, or python-can messages for code
that takes those) and ``end_tick`` (apply, integrate, trace). Each figure is µs of the
plant thread's CPU time per tick (``time.thread_time``: the hub thread's is not in it), best
and median of 5 runs; with ``benchmarks/tick_cost.py`` it is the warm figure beside a run's
in-run ``cpu_per_tick_us``.

Run: python benchmarks/plant_tick.py [GRID, default builtin:paper_4dg] [ticks, default 2000]
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from dcmg.contract.bus import message_of, record_of
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.loopback import Hub, LoopbackBus
from dcmg.runtime.pacing import CommandLatch
from dcmg.runtime.plant_process import PlantConfig, PlantProcess

SECRET = bytes(range(32))
RUNS = 5


class Handed:
    """The plant's receiver: hands over the records queued for this tick."""

    def __init__(self) -> None:
        self.queued: list = []

    def records(self, timeout: float) -> list:  # noqa: ARG002 - Receiver.records
        out, self.queued = self.queued, []
        return out

    def __call__(self, timeout: float) -> list:  # noqa: ARG002 - Receiver.__call__
        return [message_of(r) for r in self.records(0.0)]


def _commands(grid, ticks: int) -> list[list]:
    """Each tick's command record of every DG, authenticated as the nodes send them."""
    senders = [(SecOC(Wire(), SECRET), f"DG{i}_Command") for i in grid.dg_ids]
    signals = {"Command": 48.0, "Saturated": 0, "Safe": 0}
    return [
        [record_of(s.protect(name, {**signals, "Tick": k}, k)[0]) for s, name in senders]
        for k in range(ticks)
    ]


def run(grid_spec: str, ticks: int) -> float:
    """µs of the plant thread's CPU per tick over ``ticks`` ticks (the first not counted)."""
    folder = Path(tempfile.mkdtemp(prefix="dcmg-plant-tick-"))
    hub = Hub(str(folder / "hil.sock"))
    serving = threading.Thread(target=hub.serve, daemon=True)
    serving.start()
    bus, grid = LoopbackBus(str(folder / "hil.sock")), resolve_grid(grid_spec)
    config = PlantConfig(control_period_s=1e-3, secret=SECRET)
    plant = PlantProcess(
        grid, load_scenario("builtin:paper_10s"), Wire(), bus, bus, config, folder / "t.spool"
    )
    plant._receive = handed = Handed()
    commands, latch, cpu_s = _commands(grid, ticks), CommandLatch(len(grid.dg_ids)), 0.0
    for k in range(ticks):
        t0 = time.thread_time()
        latch.open(k, plant.send_tick(k))
        handed.queued = list(commands[k])
        plant.drain(0.0, latch)
        plant.end_tick(latch.close(), latch.closed_latency_s)
        cpu_s += (time.thread_time() - t0) if k else 0.0  # the first loads the compiled kernels
    assert latch.counts["on_time"] == ticks * len(grid.dg_ids), latch.counts
    hub.stop()
    serving.join()
    bus.shutdown()
    plant.record.trace.close()
    return cpu_s / (ticks - 1) * 1e6


def main() -> None:
    grid = sys.argv[1] if len(sys.argv) > 1 else "builtin:paper_4dg"
    ticks = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
    runs = [run(grid, ticks) for _ in range(RUNS)]
    print(
        f"plant tick, warm ({grid}, {ticks} ticks, authenticated): best {min(runs):.1f} µs, "
        f"median {statistics.median(runs):.1f} µs of CPU; load average {os.getloadavg()[0]:.2f}"
    )


if __name__ == "__main__":
    main()
