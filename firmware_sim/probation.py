"""Probation of a newly activated gain set: confirm it or go back to the previous one.

A set that replaced a good one must show that it works before the node keeps it: it is
confirmed after ``confirm_after_s`` of node time spent Running without interruption and
without a fault that points at the gains; such a fault before then reverts it. Pure logic
on the node's state, faults and time: the node acts on the verdict.
"""

from __future__ import annotations

from typing import Literal

from dcmg.contract.faults import Fault
from dcmg.contract.states import NodeState

REVERT_FAULTS = Fault.INTERNAL | Fault.OUTSIDE_CERTIFIED_REGION | Fault.FOREIGN_GRID | Fault.BAD_GAINS
"""Faults a gain set can cause: the control law failed, left the certified region, or the
set does not fit the grid. Input faults (timeouts, rejected frames) are not the set's."""

Verdict = Literal["", "confirm", "revert"]


class Probation:
    """Whether a set is on probation and how long it has run [s of node time]."""

    def __init__(self, confirm_after_s: float) -> None:
        self.confirm_after_s = confirm_after_s
        self.active = False
        self._running_since: float | None = None

    def start(self) -> None:
        self.active, self._running_since = True, None

    def end(self) -> None:
        self.active, self._running_since = False, None

    def step(self, state: NodeState, faults: Fault, now_s: float) -> Verdict:
        """The verdict after one tick at node time ``now_s`` ("" while undecided)."""
        if not self.active:
            return ""
        if faults & REVERT_FAULTS:
            return "revert"
        if state != NodeState.RUNNING:
            self._running_since = None
            return ""
        if self._running_since is None:
            self._running_since = now_s
        if now_s - self._running_since >= self.confirm_after_s - 1e-12:
            self.end()
            return "confirm"
        return ""
