"""Loaded by every process of the run `benchmarks/inrun_cost.py` starts (this folder is put
first on PYTHONPATH): in a node and the plant it times the pieces of a tick with
``time.process_time`` and writes the totals to $DCMG_INRUN_DIR when the process ends.
Any other Python process (the hub, the launcher, tools) is left alone."""

import atexit
import os
import sys
import time

_ROLE = sys.argv[1] if len(sys.argv) > 1 else ""
_OUT = os.environ.get("DCMG_INRUN_DIR")


def _install() -> None:
    totals: dict[str, list] = {}  # label → [calls, CPU s], in the order installed

    def timed(owner, name: str, label: str) -> None:
        inner = getattr(owner, name, None)
        if inner is None:  # another version of the code (a before/after comparison)
            return

        def wrapper(*args, **kwargs):
            t = time.process_time()
            try:
                return inner(*args, **kwargs)
            finally:
                entry = totals[label]
                entry[0] += 1
                entry[1] += time.process_time() - t

        setattr(owner, name, wrapper)
        totals[label] = [0, 0.0]

    from dcmg.contract import bus
    from dcmg.runtime import loopback

    timed(bus.Receiver, "__call__", "receive (select, read, parse)")  # the plant: can.Messages
    timed(bus.Receiver, "records", "receive (select, read, parse)")  # a node: records
    timed(loopback.LoopbackBus, "_take", "  of it: parse the transport records")
    if _ROLE == "node":
        from dcmg.firmware_sim import logic, node

        timed(node.Node, "poll", "poll (all of a wake-up)")
        handle = "on_record" if hasattr(node.Node, "on_record") else "on_raw"  # (the code before records)
        timed(node.Node, handle, "handle every frame")
        timed(node.Node, "_on_measurement", "  of it: the measurement's tick")
        timed(logic.NodeLogic, "tick", "    of it: the logic's tick")
        timed(node.Node, "_flush", "    of it: protect and send")
    else:
        from dcmg.runtime import plant_process

        timed(plant_process.PlantProcess, "drain", "drain (receive and handle commands)")
        timed(plant_process.PlantProcess, "send_tick", "send_tick (sample, protect, send)")
        timed(plant_process.PlantProcess, "end_tick", "end_tick (apply, integrate, trace)")

    def write() -> None:
        path = os.path.join(_OUT, f"{_ROLE}-{os.getpid()}.tsv")
        with open(path, "w", encoding="utf-8") as f:
            for label, (calls, cpu_s) in totals.items():
                f.write(f"{label}\t{calls}\t{cpu_s}\n")

    atexit.register(write)


if _OUT and _ROLE in ("node", "plant"):
    _install()
