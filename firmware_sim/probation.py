"""Probation of a newly activated gain set: confirm it or go back to the previous one.

A set that replaced a good one must show that it works before the node keeps it: it is
confirmed after ``confirm_after_s`` worth of control ticks run in a row in Running without
a fault that points at the gains; such a fault before then reverts it. Ticks are counted,
not clock differences, so a spoofed measurement whose tick jumps ahead cannot shorten
probation. Pure logic on the node's state and faults: the node acts on the verdict.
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
    """Whether a set is on probation and how long it has run in a row [s of ticks]."""

    def __init__(self, confirm_after_s: float) -> None:
        self.confirm_after_s = confirm_after_s
        self.active = False
        self.ran_s = 0.0

    def start(self) -> None:
        self.active, self.ran_s = True, 0.0

    def end(self) -> None:
        self.active, self.ran_s = False, 0.0

    def step(self, state: NodeState, faults: Fault, period_s: float) -> Verdict:
        """The verdict after one control tick of ``period_s`` ("" while undecided)."""
        if not self.active:
            return ""
        if faults & REVERT_FAULTS:
            return "revert"
        if state != NodeState.RUNNING:
            self.ran_s = 0.0
            return ""
        self.ran_s += period_s
        if self.ran_s >= self.confirm_after_s - 1e-9:
            self.end()
            return "confirm"
        return ""
