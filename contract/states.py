"""Node states as the wire carries them (the ``State`` signal of DGn_Status)."""

from __future__ import annotations

from enum import IntEnum


class NodeState(IntEnum):
    """Values of the ``State`` signal of DGn_Status."""

    BOOT = 0
    WAITING_FOR_GAINS = 1
    READY = 2
    RUNNING = 3
    FAULT = 4
    STOPPED = 5
