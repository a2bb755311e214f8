"""Benchmark: what the gain-set checks and a UDS download cost.

Prints the time to decode one gain file (parse, checksum, fields, plausibility) without
and with the Ed25519 signature check, and the wall time of a whole download (session,
seed/key, RequestDownload, TransferData, activation, read back) from a udsoncan tester to
a node over the loopback hub, both in one process.

Run: PYTHONPATH=. python benchmarks/uds.py [repeats, default 2000]
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path

import can
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from dcmg.contract.gainfile import decode, encode
from dcmg.contract.signing import raw_public
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import MemoryParameterStore, MonotonicClock
from dcmg.firmware_sim.node import Node, NodeConfig
from dcmg.runtime.deploy import deploy_blob
from dcmg.runtime.loopback import Hub
from tests.firmware_sim.conftest import make_gains

SECRET = bytes(32)


def per_call_us(fn, repeats: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e6


def decode_costs(repeats: int) -> None:
    key = Ed25519PrivateKey.generate()
    trust = raw_public(key.public_key())
    blob = encode(make_gains(neighbours=()), key)
    plain = per_call_us(lambda: decode(blob), repeats)
    signed = per_call_us(lambda: decode(blob, trust=trust), repeats)
    print(f"gain file of {len(blob)} B: decode {plain:.0f} µs, with the signature check {signed:.0f} µs")


def download_cost(downloads: int = 5) -> None:
    folder = Path(tempfile.mkdtemp(prefix="dcmg-uds-"))
    hub = Hub(str(folder / "can.sock"))
    threading.Thread(target=hub.serve, daemon=True).start()
    node_bus = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    tester = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    node = Node(
        NodeConfig(node_id=1, secret=SECRET),
        Wire(),
        node_bus,
        node_bus,
        MonotonicClock(),
        MemoryParameterStore(),
    )
    node.boot()
    stop = threading.Event()
    worker = threading.Thread(target=lambda: [node.poll(0.01) for _ in iter(stop.is_set, True)], daemon=True)
    worker.start()
    blob = encode(make_gains(neighbours=()))
    try:
        t0 = time.perf_counter()
        for version in range(1, downloads + 1):
            gains = make_gains(neighbours=()).model_copy(update={"version": version})
            deploy_blob(tester, 1, encode(gains), SECRET, hot_swap=True, timeout_s=10.0)
        each = (time.perf_counter() - t0) / downloads
        print(
            f"UDS download of {len(blob)} B to one node over the loopback hub: {each * 1e3:.0f} ms each ({downloads} runs)"
        )
    finally:
        stop.set()
        worker.join(timeout=5)
        node_bus.shutdown()
        tester.shutdown()
        hub.stop()


if __name__ == "__main__":
    decode_costs(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
    download_cost()
