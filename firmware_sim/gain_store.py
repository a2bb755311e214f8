"""The node's gain store: an A/B bank of validated, signed gain sets on the parameter store.

The active slot holds the set the node runs; the previous slot the last confirmed one. A
set activated while a good one runs is on probation (``pending``) until the node confirms
it (it ran long enough without a fault, or the tester said so) or reverts to the previous
one (it faulted). A node that restarts with a set still on probation boots the previous
set: a gain set that crashed the node is never booted twice. Write order keeps every crash
recoverable: previous slot, then the pending mark, then the active slot.
"""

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
PREVIOUS_SLOT, STATE_SLOT = "previous", "bank"
PENDING = b'{"pending":true}'
CONFIRMED = b'{"pending":false}'


@dataclass(frozen=True)
class LoadResult:
    gains: GainSet | None
    fault: Fault
    reason: str
    """Empty when the gains loaded; otherwise the refusal message."""


def check_blob(data: bytes | None, node_id: int, trust: bytes | None = None) -> LoadResult:
    """``data`` as a gain set for ``node_id`` (grid identity is checked later, against what
    the plant announces), or why not."""
    if data is None:
        return LoadResult(None, Fault.NO_GAINS, "no gain set stored")
    try:
        return LoadResult(decode(data, node_id=node_id, trust=trust), Fault.NONE, "")
    except GainFileError as exc:
        return LoadResult(None, _REASON_FAULT[exc.reason], str(exc))


def load_gains(store: ParameterStore, node_id: int, trust: bytes | None = None) -> LoadResult:
    """Load and check the blob in ``store`` for ``node_id``."""
    return check_blob(store.read(), node_id, trust)


class GainBank:
    """The two slots and the probation mark of one node's gain store."""

    def __init__(self, store: ParameterStore) -> None:
        self.active = store
        self.previous = store.sibling(PREVIOUS_SLOT)
        self.state = store.sibling(STATE_SLOT)
        self.reverts = 0

    @property
    def pending(self) -> bool:
        """Whether the active set is on probation; an unreadable mark counts as pending."""
        mark = self.state.read()
        return mark is not None and mark != CONFIRMED

    def boot(self, node_id: int, trust: bytes | None) -> tuple[LoadResult, str]:
        """The set to boot, and a note when a set on probation was reverted."""
        if self.pending and self.previous.read() is not None:
            unconfirmed = check_blob(self.active.read(), node_id, trust)
            self.revert()
            what = f"version {unconfirmed.gains.version}" if unconfirmed.gains else "the active set"
            return load_gains(
                self.active, node_id, trust
            ), f"{what} was not confirmed: booted the previous set"
        if self.pending:  # on probation with nothing to return to: keep it
            self.confirm()
        return load_gains(self.active, node_id, trust), ""

    def stage(self, blob: bytes, on_probation: bool) -> None:
        """Make ``blob`` the active set; ``on_probation`` keeps the current set to return to."""
        if on_probation:
            current = self.active.read()
            if current is not None and not self.pending:  # keep the last *confirmed* set
                self.previous.write(current)
            self.state.write(PENDING)
        else:
            self.state.write(CONFIRMED)
        self.active.write(blob)

    def confirm(self) -> None:
        self.state.write(CONFIRMED)

    def revert(self) -> bytes | None:
        """Put the previous set back in the active slot; returns it (None if there is none)."""
        previous = self.previous.read()
        if previous is not None:
            self.active.write(previous)
            self.reverts += 1
        self.state.write(CONFIRMED)
        return previous


def grid_matches(gains: GainSet, announced_hash32: int) -> bool:
    """Whether the gain set's grid hash starts with the plant's 32-bit announcement."""
    return int(gains.grid_hash[:8], 16) == announced_hash32
