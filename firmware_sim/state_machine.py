"""The node state machine: the entry precondition of every transition."""

from __future__ import annotations

from dcmg.contract.faults import FATAL, Fault
from dcmg.contract.states import NodeState


def next_state(
    state: NodeState, faults: Fault, has_gains: bool, plant_running: bool, stop: bool
) -> NodeState:
    """The state after one tick, given the fault flags and the node's inputs.

    Preconditions: Ready needs a valid gain set; Running needs Ready (or recovery from a
    cleared Fault) and a plant that runs; any fatal fault leads to Fault, except a missing
    or refused gain set, which leads (back) to WaitingForGains. Stopped is final.
    """
    if stop or state == NodeState.STOPPED:
        return NodeState.STOPPED
    gain_faults = Fault.NO_GAINS | Fault.BAD_GAINS | Fault.FOREIGN_NODE
    if not has_gains or faults & gain_faults:
        return NodeState.WAITING_FOR_GAINS
    if faults & FATAL:
        return NodeState.FAULT
    if state in (NodeState.BOOT, NodeState.WAITING_FOR_GAINS):
        return NodeState.READY
    return NodeState.RUNNING if plant_running else NodeState.READY
