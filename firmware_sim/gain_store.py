"""The node's gain store: validated, versioned, checksummed gains on the parameter store."""

from __future__ import annotations

from dataclasses import dataclass

from dcmg.contract.faults import Fault
from dcmg.contract.gainfile import GainSet, decode
from dcmg.errors import GainFileError
from dcmg.firmware_sim.hal import ParameterStore

_REASON_FAULT = {
    "format": Fault.BAD_GAINS,
    "schema": Fault.BAD_GAINS,
    "checksum": Fault.BAD_GAINS,
    "signature": Fault.BAD_GAINS,
    "plausibility": Fault.BAD_GAINS,
    "node_id": Fault.FOREIGN_NODE,
    "grid_hash": Fault.FOREIGN_GRID,
}


@dataclass(frozen=True)
class LoadResult:
    gains: GainSet | None
    fault: Fault
    reason: str
    """Empty when the gains loaded; otherwise the refusal message."""


def load_gains(store: ParameterStore, node_id: int) -> LoadResult:
    """Load and check the stored gain set for ``node_id`` (grid identity is checked later,
    against what the plant announces)."""
    data = store.read()
    if data is None:
        return LoadResult(None, Fault.NO_GAINS, "no gain set stored")
    try:
        return LoadResult(decode(data, node_id=node_id), Fault.NONE, "")
    except GainFileError as exc:
        return LoadResult(None, _REASON_FAULT[exc.reason], str(exc))


def grid_matches(gains: GainSet, announced_hash32: int) -> bool:
    """Whether the gain set's grid hash starts with the plant's 32-bit announcement."""
    return int(gains.grid_hash[:8], 16) == announced_hash32
