"""Fault flags of a DG node, one bit each, in the order of the ``Fault*`` bits of DGn_Status.

Each flag has a cause and a remedy (:data:`FAULT_INFO`). Fatal faults put the node in the
Fault state with the safe command; the others are reported and the node keeps running.
"""

from __future__ import annotations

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
