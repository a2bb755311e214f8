"""Fault flags of a DG node, one bit each, in the order of the ``Fault*`` bits of DGn_Status.

Each flag has a cause and a remedy (:data:`FAULT_INFO`). Fatal faults put the node in the
Fault state with the safe command; the others are reported and the node keeps running.
Flags in :data:`HEALING` heal as diagnostic trouble codes do: a debounce before they are
set, an ageing time after which they clear (:class:`FaultMemory`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntFlag


class Fault(IntFlag):
    NONE = 0
    NO_GAINS = 1 << 0
    BAD_GAINS = 1 << 1
    FOREIGN_NODE = 1 << 2
    FOREIGN_GRID = 1 << 3
    MEAS_TIMEOUT = 1 << 4
    MEAS_REJECTED = 1 << 5
    NEIGHBOUR_STALE = 1 << 6
    NEIGHBOUR_REJECTED = 1 << 7
    DEADLINE_MISSED = 1 << 8
    OUTSIDE_CERTIFIED_REGION = 1 << 9
    INTERNAL = 1 << 10

    # A node's tick combines flags a dozen times: enum's own & and | build each result through
    # Enum.__call__ (≈ 1 µs apiece). These return the same members, looked up directly; a
    # test checks them against enum's on every combination.
    def __and__(self, other):
        if not isinstance(other, int):
            return NotImplemented
        value = self._value_ & int(other)
        member = Fault._value2member_map_.get(value)
        return member if member is not None else Fault(value)

    def __or__(self, other):
        if not isinstance(other, int):
            return NotImplemented
        value = self._value_ | int(other)
        member = Fault._value2member_map_.get(value)
        return member if member is not None else Fault(value)

    __rand__ = __and__
    __ror__ = __or__


#: (DBC signal suffix, cause, remedy) per flag, in bit order.
FAULT_INFO: dict[Fault, tuple[str, str, str]] = {
    Fault.NO_GAINS: ("NoGains", "no gain set is stored", "deploy gains (dcmg deploy)"),
    Fault.BAD_GAINS: (
        "BadGains",
        "the stored gain set failed its schema or checksum check",
        "redeploy the gains",
    ),
    Fault.FOREIGN_NODE: (
        "ForeignNode",
        "the gain set is for another node id",
        "deploy this node's gain file",
    ),
    Fault.FOREIGN_GRID: (
        "ForeignGrid",
        "the gain set is for another grid than the one the plant announces",
        "redesign for this grid or deploy the matching gains",
    ),
    Fault.MEAS_TIMEOUT: (
        "MeasTimeout",
        "no fresh measurement within the watchdog time",
        "check the HIL I/O link and the plant",
    ),
    Fault.MEAS_REJECTED: (
        "MeasRejected",
        "a measurement frame was out of range and rejected",
        "check the plant's sensors/scaling",
    ),
    Fault.NEIGHBOUR_STALE: (
        "NeighbourStale",
        "a consensus neighbour sent nothing for too long; it is dropped from the consensus term",
        "check that neighbour node and the microgrid bus",
    ),
    Fault.NEIGHBOUR_REJECTED: (
        "NeighbourRejected",
        "a consensus frame was out of range and rejected",
        "check the sending node",
    ),
    Fault.DEADLINE_MISSED: (
        "DeadlineMissed",
        "a control tick started late (real-time mode)",
        "reduce load or the time scale",
    ),
    Fault.OUTSIDE_CERTIFIED_REGION: (
        "OutsideCertifiedRegion",
        "PCC voltage outside the band or command outside the region where the certificate holds",
        "inspect the event; the stability certificate does not cover this state",
    ),
    Fault.INTERNAL: ("Internal", "internal error in the control task", "see the node log; restart the node"),
}

#: Faults that stop closed-loop control (safe command, Fault state) until cleared.
FATAL = (
    Fault.NO_GAINS
    | Fault.BAD_GAINS
    | Fault.FOREIGN_NODE
    | Fault.FOREIGN_GRID
    | Fault.MEAS_TIMEOUT
    | Fault.INTERNAL
)

FAULT_SIGNALS = tuple(f"Fault{FAULT_INFO[f][0]}" for f in Fault if f != Fault.NONE)


@dataclass(frozen=True)
class Healing:
    """DTC-style handling of one flag: debounce on the way in, ageing on the way out."""

    confirm_after: int
    """Failed checks in a row before the flag is set (counter-based debounce)."""
    age_s: float
    """The flag clears this long after its last failed check [s, node time]; ``inf``: only a
    passed check clears it."""


#: How each healing flag is set and cleared; the other flags follow their check each tick.
HEALING: dict[Fault, Healing] = {
    Fault.FOREIGN_GRID: Healing(confirm_after=2, age_s=math.inf),
    Fault.MEAS_REJECTED: Healing(confirm_after=1, age_s=1.0),
    Fault.NEIGHBOUR_REJECTED: Healing(confirm_after=1, age_s=1.0),
    Fault.DEADLINE_MISSED: Healing(confirm_after=1, age_s=1.0),
}


@dataclass
class FaultMemory:
    """Debounce counters and the time of the last failed check, per healing flag."""

    in_row: dict[Fault, int] = field(default_factory=dict)
    last_failed_s: dict[Fault, float] = field(default_factory=dict)

    def failed(self, flag: Fault, now_s: float) -> bool:
        """One failed check of ``flag`` at ``now_s``; True once the flag is confirmed."""
        self.in_row[flag] = self.in_row.get(flag, 0) + 1
        self.last_failed_s[flag] = now_s
        return self.in_row[flag] >= HEALING[flag].confirm_after

    def passed(self, flag: Fault) -> None:
        """One passed check of ``flag``: the debounce starts again."""
        self.in_row[flag] = 0

    def aged(self, active: Fault, now_s: float) -> Fault:
        """The flags of ``active`` whose ageing time has passed since their last failed check
        (a flag set elsewhere, without a failed check here, starts ageing now)."""
        out = Fault.NONE
        if not active:  # the common case, every tick
            return out
        for flag, rule in HEALING.items():
            if not active & flag:
                continue
            since = self.last_failed_s.setdefault(flag, now_s)
            if now_s - since > rule.age_s:
                out |= flag
                del self.last_failed_s[flag]
        return out
