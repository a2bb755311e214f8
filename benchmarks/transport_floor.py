"""Benchmark: the lockstep ceiling of the loopback transport itself.

One "plant" client and N "node" clients exchange one frame per node per tick through the
hub (a separate process, as in a run), with the same acceptance filters and the same
``recv_any`` as the real processes — but no codec, no control law and no plant model. The
node-steps per second printed here bound what any lockstep run over this transport can
reach on this machine; ``--logger`` adds a client that receives every frame, as the
launcher's candump logger does.

Run: python benchmarks/transport_floor.py [ticks, default 3000] [--logger]
"""

from __future__ import annotations

import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from dcmg.contract.bus import accept_only, recv_any
from dcmg.runtime.loopback import Hub, LoopbackBus

MEAS, CMD = 0x100, 0x200


def _serve(path: str, stop) -> None:
    hub = Hub(path)
    threading.Thread(target=lambda: (stop.wait(), hub.stop()), daemon=True).start()
    hub.serve()


def _node(path: str, i: int, ticks: int) -> None:
    bus = LoopbackBus(path)
    accept_only(bus, [MEAS + i])
    reply = can.Message(arbitration_id=CMD + i, data=bytes(8), is_extended_id=False)
    done = 0
    while done < ticks:
        for _ in recv_any([bus], 1.0):
            bus.send(reply)
            done += 1
    bus.shutdown()


def _logger(path: str, stop) -> None:
    bus = LoopbackBus(path)
    while not stop.is_set():
        recv_any([bus], 0.05)
    bus.shutdown()


def run(n: int, ticks: int, logger: bool) -> float:
    """Node-steps per second of ``ticks`` lockstep ticks with ``n`` nodes."""
    path = str(Path(tempfile.mkdtemp(prefix="dcmg-floor-")) / "bus.sock")
    stop = mp.Event()
    procs = [mp.Process(target=_serve, args=(path, stop))]
    procs[0].start()
    time.sleep(0.3)
    if logger:
        procs.append(mp.Process(target=_logger, args=(path, stop)))
    procs += [mp.Process(target=_node, args=(path, i, ticks)) for i in range(n)]
    for p in procs[1:]:
        p.start()
    plant = LoopbackBus(path)
    accept_only(plant, [CMD + i for i in range(n)])
    time.sleep(1.0)  # every client connected and filtered
    meas = [can.Message(arbitration_id=MEAS + i, data=bytes(8), is_extended_id=False) for i in range(n)]
    t0 = time.perf_counter()
    for _ in range(ticks):
        plant.send_many(meas)
        got = 0
        while got < n:
            got += len(recv_any([plant], 1.0))
    rate = n * ticks / (time.perf_counter() - t0)
    plant.shutdown()
    stop.set()
    for p in procs:
        p.join(timeout=5)
    return rate


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    ticks = int(args[0]) if args else 3000
    logger = "--logger" in sys.argv
    print(f"loopback transport floor: {ticks} lockstep ticks, no codec/law/plant, logger: {logger}")
    print(f"{'DGs':>4} {'node-steps/s':>13}")
    for n in (4, 8, 16):
        print(f"{n:>4} {run(n, ticks, logger):>13.0f}")


if __name__ == "__main__":
    main()
