"""CAN bus load from frame counts, with worst-case bit stuffing (pure functions).

A classic frame with n data bytes occupies at most

    standard (11-bit) id: 8n + 47 + ⌊(34 + 8n − 1)/4⌋ bits
    extended (29-bit) id: 8n + 67 + ⌊(54 + 8n − 1)/4⌋ bits

(header, CRC and trailer including the 3-bit interframe space, plus one stuff bit per
four bits of the stuffed region in the worst case — Davis, Burns, Bril and Lukkien, 2007).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass


def frame_bits(dlc: int, extended: bool = False) -> int:
    if not 0 <= dlc <= 8:
        raise ValueError(f"frame_bits: expected a classic CAN DLC 0 … 8, found {dlc}")
    if extended:
        return 8 * dlc + 67 + (54 + 8 * dlc - 1) // 4
    return 8 * dlc + 47 + (34 + 8 * dlc - 1) // 4


@dataclass(frozen=True)
class BusLoad:
    bitrate_bps: int
    duration_s: float
    frames_per_s: float
    load: float
    """Share of the bus time used (0 … 1)."""
    per_message: dict[str, tuple[float, float]]
    """name → (frames/s, share of the bus)."""


def bus_load(
    frames: Counter, dlc_of: dict[str, int], duration_s: float, bitrate_bps: int = 500_000
) -> BusLoad:
    """Load of a bus that carried ``frames[name]`` frames of each message in ``duration_s``."""
    per = {}
    bits_total = 0.0
    for name, count in frames.items():
        bits = count * frame_bits(dlc_of[name])
        bits_total += bits
        per[name] = (count / duration_s, bits / duration_s / bitrate_bps)
    total_frames = sum(frames.values())
    return BusLoad(
        bitrate_bps, duration_s, total_frames / duration_s, bits_total / duration_s / bitrate_bps, per
    )
