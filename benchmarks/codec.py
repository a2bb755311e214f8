"""Benchmark: encode and decode of the per-tick frames, cantools against the codecs compiled
from the DBC (:mod:`dcmg.contract.codec`), and through :class:`~dcmg.contract.wire.Wire`
(which uses the compiled ones), in µs per frame.

Run: python benchmarks/codec.py [repeats, default 20000]
"""

from __future__ import annotations

import sys
import timeit

import can

from dcmg.contract.codec import compile_message
from dcmg.contract.wire import Wire

FRAMES = {
    "PlantSync": {"Tick": 1234, "Mode": 1, "Running": 1},
    "DG1_Measurement": {"Voltage": 47.912, "Current": 12.346, "Tick": 1234},
    "DG1_Command": {"Command": 48.64, "Tick": 1234, "Saturated": 0, "Safe": 0},
    "DG1_Consensus": {"PerUnitCurrent": 0.8, "Seq": 12},
}


def per_call_us(fn, n: int) -> float:
    return min(timeit.repeat(fn, number=n, repeat=3)) / n * 1e6


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20000
    wire = Wire()
    print(f"per-tick frames, µs per frame (best of 3 × {n})")
    print(
        f"{'message':>16} {'cantools enc':>13} {'compiled enc':>13} {'cantools dec':>13} {'compiled dec':>13} {'Wire dec':>9}"
    )
    for name, values in FRAMES.items():
        msg = wire.message(name)
        codec = compile_message(msg)
        data = msg.encode(values, scaling=True, strict=True)
        raw = can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False)
        row = [
            per_call_us(lambda m=msg, v=values: m.encode(v, scaling=True, strict=True), n),
            per_call_us(lambda c=codec, v=values: c.encode(v), n),
            per_call_us(lambda m=msg, d=data: m.decode(d, decode_choices=False, scaling=True), n),
            per_call_us(lambda c=codec, d=data: c.decode_dict(d), n),
            per_call_us(lambda r=raw: wire.decode(r), n),
        ]
        print(f"{name:>16} " + " ".join(f"{x:>13.2f}" for x in row[:4]) + f" {row[4]:>9.2f}")


if __name__ == "__main__":
    main()
