"""Benchmark: the CPU cost of one control tick, piece by piece, in one process (no hub, no
other process): what a node and the plant spend per tick besides the transport.

The node is the real :class:`~dcmg.firmware_sim.node.Node` (lockstep driver, gains from a
design folder) on python-can's in-process ``virtual`` bus; the plant is the real
:class:`~dcmg.runtime.plant_process.PlantProcess`. Each figure is µs of this process's CPU
time per call (``time.process_time``: usable on a loaded machine, where wall time also
counts the waits for a CPU), the median of repeated runs.

Run: python benchmarks/tick_cost.py DESIGN_FOLDER [ticks, default 2000]
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import can

from dcmg.contract.bus import record_of
from dcmg.contract.secoc import SecOC
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import FileParameterStore, TickClock
from dcmg.firmware_sim.node import Node, NodeConfig
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.pacing import CommandLatch
from dcmg.runtime.plant_process import PlantConfig, PlantProcess

RUNS = 5


def _us(fn, n: int) -> tuple[float, float]:
    """(best, median) CPU µs per call of ``fn(i)`` over :data:`RUNS` runs of ``n`` calls;
    ``i`` counts on across the runs (0 … RUNS·n − 1), so frames stay fresh. On a loaded
    machine the best run is the steadier figure (other processes also slow a CPU's caches)."""
    runs = []
    for r in range(RUNS):
        t0 = time.process_time()
        for i in range(r * n, (r + 1) * n):
            fn(i)
        runs.append((time.process_time() - t0) / n * 1e6)
    return min(runs), statistics.median(runs)


def _node(design: Path, secret: bytes | None, channel: str) -> tuple[Node, can.BusABC, can.BusABC]:
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sink = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    # its neighbours never speak here: a lockstep consensus tick must not wait for them
    config = NodeConfig(node_id=1, secret=secret, consensus_wait_s=0.0)
    node = Node(config, Wire(), bus, bus, TickClock(), FileParameterStore(design / "node1.json"))
    node.boot()
    return node, bus, sink


def _whole_tick(design: Path, n: int, secret: bytes | None) -> tuple[float, float]:
    """CPU µs of one measurement frame in → the node's tick → its frames on the bus, the
    measurements authenticated as the plant sends them when ``secret`` is given."""
    node, bus, sink = _node(design, secret, f"tick-cost-node-{secret is not None}")
    plant = SecOC(node.wire, secret)
    meas = [
        plant.protect("DG1_Measurement", {"Voltage": 47.9, "Current": 12.3, "Tick": k}, k)[0]
        for k in range(1, RUNS * n + 1)
    ]
    us = _us(lambda i: node.on_raw(meas[i]), n)
    assert node.counters.ticks == RUNS * n and node.counters.meas_rejected == 0, node.counters
    assert node.state == NodeState.RUNNING, node.state
    while sink.recv(0.0) is not None:
        pass
    bus.shutdown()
    sink.shutdown()
    return us


def node_costs(design: Path, n: int) -> dict[str, tuple[float, float]]:
    wire = Wire()
    meas = [
        wire.encode("DG1_Measurement", {"Voltage": 47.9, "Current": 12.3, "Tick": k % 65536})
        for k in range(RUNS * n)
    ]
    cmd = {"Command": 48.64, "Tick": 1, "Saturated": 0, "Safe": 0}
    return {
        "decode measurement (Wire.decode)": _us(lambda i: wire.decode(meas[i]), n),
        "encode command (Wire.encode)": _us(lambda _i: wire.encode("DG1_Command", cmd), n),
        "whole tick, unauthenticated (--insecure)": _whole_tick(design, n, None),
        "whole tick, SecOC verify + protect": _whole_tick(design, n, bytes(range(32))),
    }


class _Handed:
    """The plant's receiver in this benchmark: the same command records on every call (after
    the first, each is refused as a replay by the freshness check, after its decode: what a
    command costs short of the latch)."""

    def __init__(self, records: list) -> None:
        self._records = records

    def records(self, timeout: float) -> list:  # noqa: ARG002 - Receiver.records
        return list(self._records)


def plant_costs(n: int) -> dict[str, tuple[float, float]]:
    wire = Wire()
    bus = can.Bus(interface="virtual", channel="tick-cost-plant", receive_own_messages=False)
    grid = resolve_grid("builtin:paper_4dg")
    config = PlantConfig(control_period_s=0.001)
    spool = tempfile.TemporaryDirectory()
    trace = Path(spool.name) / "plant_trace.spool"
    plant = PlantProcess(grid, load_scenario("builtin:paper_10s"), wire, bus, bus, config, trace)
    cmds = [
        record_of(
            wire.encode(
                wire.dg_message("Command", i), {"Command": 48.6, "Tick": 0, "Saturated": 0, "Safe": 0}
            )
        )
        for i in grid.dg_ids
    ]
    latch = CommandLatch(len(grid.dg_ids))
    plant._receive = _Handed(cmds)
    out = {
        "sample + encode + send 5 frames (send_tick)": _us(plant.send_tick, n),
        "take 4 commands (drain: decode, freshness check)": _us(lambda _i: plant.drain(0.0, latch), n),
        "apply + integrate one period (end_tick)": _us(lambda _i: plant.end_tick(latch.close()), n),
    }
    bus.shutdown()
    plant.record.trace.close()
    spool.cleanup()
    return out


def print_costs(design: Path, n: int) -> None:
    print(f"CPU per tick, in one process: µs of CPU time, best and median of {RUNS} × {n} ticks")
    print(f"load average {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} CPUs")
    for who, costs in (("node", node_costs(design, n)), ("plant, 4 DGs", plant_costs(n))):
        for what, (best, median) in costs.items():
            print(f"  {who:>13}: {what:<45} best {best:7.1f}  median {median:7.1f}")
    print(f"load average after {os.getloadavg()[0]:.1f}")


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit("usage: python benchmarks/tick_cost.py DESIGN_FOLDER [ticks]")
    print_costs(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 2000)


if __name__ == "__main__":
    main()
