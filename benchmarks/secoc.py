"""Cost of frame authentication: CPU per frame for the MAC, and the 16-DG microgrid bus load.

Run: ``python benchmarks/secoc.py``. Prints the time to protect (encode + AES-CMAC) and to
verify (decode + AES-CMAC + freshness) one frame of each protected kind, the MAC alone, and
the worst-case bus load of 16 DGs' consensus and status traffic at 500 kbit/s
(:mod:`dcmg.contract.busload`, worst-case bit stuffing).
"""

from __future__ import annotations

import os
import time
from collections import Counter

from dcmg.contract.busload import bus_load
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire

REPEATS = 5000
DGS = 16


def _per_call_us(fn, repeats: int = REPEATS) -> float:
    """Best of 3 timings of ``repeats`` calls, per call [µs]."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for k in range(repeats):
            fn(k)
        best = min(best, time.perf_counter() - t0)
    return best / repeats * 1e6


def frame_costs() -> None:
    wire = Wire()
    secret = os.urandom(32)
    cases = {
        "DG1_Measurement": lambda k: ({"Voltage": 48.0, "Current": 10.0, "Tick": k}, k),
        "DG1_Command": lambda k: ({"Command": 48.6, "Tick": k, "Saturated": 0, "Safe": 0}, k),
        "DG1_Consensus": lambda k: ({"PerUnitCurrent": 0.8, "Seq": k}, k),
        "PlantSync": lambda k: ({"Tick": k, "Mode": 0, "Running": 1}, k),
    }
    print(f"{'frame':<18} {'plain encode':>13} {'protect':>9} {'verify':>8}   [µs per frame]")
    for name, make in cases.items():
        plain = _per_call_us(lambda k, name=name, make=make: wire.encode(name, make(k)[0]))
        tx = SecOC(wire, secret)
        protect = _per_call_us(lambda k, name=name, make=make, tx=tx: tx.protect(name, *make(k)))
        frames = [tx.protect(name, *make(k))[0] for k in range(1, REPEATS + 1)]
        rx_state = {}

        def verify(k, frames=frames, rx_state=rx_state):
            if k == 0:
                rx_state["rx"] = SecOC(wire, secret)
            raw = frames[k]
            rx_state["rx"].verify(raw, wire.decode(raw), k + 1)

        ver = _per_call_us(verify)
        print(f"{name:<18} {plain:>13.1f} {protect:>9.1f} {ver:>8.1f}")
    tx = SecOC(wire, secret)
    lay = tx.layouts[wire.frame_id("DG1_Measurement")]
    mac = _per_call_us(lambda k: tx.mac(lay, k, b"\x00" * 8))
    print(f"AES-CMAC alone (8-byte payload): {mac:.1f} µs")


def microgrid_bus_load() -> None:
    wire = Wire()
    per_s = {
        name: 1000 / wire.message(name).cycle_time
        for name in ("DG1_Consensus", "DG1_Status", "DG1_StatusAuth", "PlantStatus", "PlantStatusAuth")
    }
    frames = Counter({n: DGS * r if n.startswith("DG") else r for n, r in per_s.items()})
    dlc = {n: wire.message(n).length for n in per_s}
    load = bus_load(frames, dlc, duration_s=1.0, bitrate_bps=500_000)
    print(f"\nmicrogrid bus, {DGS} DGs at 500 kbit/s (worst-case stuffing):")
    for name, (rate, share) in load.per_message.items():
        print(f"  {name:<16} {dlc[name]} B  {rate:>6.0f} frames/s  {100 * share:5.2f} %")
    print(f"  total            {100 * load.load:5.2f} %")


if __name__ == "__main__":
    frame_costs()
    microgrid_bus_load()
