"""The node state machine: the entry precondition of every transition, and what the node
does on leaving and on entering a state."""

from __future__ import annotations

from enum import Flag, auto

from dcmg.contract.faults import FATAL, Fault
from dcmg.contract.states import NodeState

GAIN_FAULTS = Fault.NO_GAINS | Fault.BAD_GAINS | Fault.FOREIGN_NODE
"""Faults of the stored gain set itself: the node waits for (other) gains."""


class Action(Flag):
    """Actions of a transition, run exit first, then entry."""

    NONE = 0
    RELEASE_OUTPUT = auto()
    """The control law's output no longer drives the converter (the safe command does)."""
    PUBLISH_STATUS = auto()
    """Send the status frame now, so a supervisor sees every transition."""


EXIT_ACTIONS: dict[NodeState, Action] = {NodeState.RUNNING: Action.RELEASE_OUTPUT}
ENTRY_ACTIONS: dict[NodeState, Action] = {state: Action.PUBLISH_STATUS for state in NodeState}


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
    if not has_gains or faults & GAIN_FAULTS:
        return NodeState.WAITING_FOR_GAINS
    if faults & FATAL:
        return NodeState.FAULT
    if state in (NodeState.BOOT, NodeState.WAITING_FOR_GAINS):
        return NodeState.READY
    return NodeState.RUNNING if plant_running else NodeState.READY


def transition_actions(previous: NodeState, state: NodeState) -> Action:
    """The exit actions of ``previous`` and the entry actions of ``state`` (none when the
    state does not change)."""
    if previous == state:
        return Action.NONE
    return EXIT_ACTIONS.get(previous, Action.NONE) | ENTRY_ACTIONS.get(state, Action.NONE)
