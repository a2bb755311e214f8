"""The node state machine's transitions and their exit and entry actions."""

from __future__ import annotations

from dcmg.contract.faults import Fault
from dcmg.contract.states import NodeState
from dcmg.firmware_sim.state_machine import Action, next_state, transition_actions


def test_preconditions_of_the_states():
    S = NodeState
    assert next_state(S.BOOT, Fault.NONE, has_gains=True, plant_running=True, stop=False) == S.READY
    assert next_state(S.READY, Fault.NONE, True, True, False) == S.RUNNING
    assert next_state(S.RUNNING, Fault.NONE, True, False, False) == S.READY
    assert next_state(S.RUNNING, Fault.MEAS_TIMEOUT, True, True, False) == S.FAULT
    assert next_state(S.RUNNING, Fault.BAD_GAINS, True, True, False) == S.WAITING_FOR_GAINS
    assert next_state(S.FAULT, Fault.NONE, True, True, False) == S.RUNNING  # recovery
    assert next_state(S.STOPPED, Fault.NONE, True, True, False) == S.STOPPED


def test_every_state_change_publishes_and_leaving_running_releases_the_output():
    S = NodeState
    assert transition_actions(S.RUNNING, S.RUNNING) == Action.NONE
    assert transition_actions(S.READY, S.RUNNING) == Action.PUBLISH_STATUS
    assert transition_actions(S.RUNNING, S.FAULT) == Action.RELEASE_OUTPUT | Action.PUBLISH_STATUS
    assert transition_actions(S.RUNNING, S.STOPPED) & Action.RELEASE_OUTPUT


def test_a_node_leaving_running_no_longer_reports_saturation(make_node, tester, gains_bytes):
    """The exit action runs before the entry action's status frame."""
    node = make_node(gains_bytes)
    tester.send("DG1_Measurement", {"Voltage": 48.0, "Current": 12.8, "Tick": 1})  # starts the law
    node.poll(0.0)
    tester.send("DG1_Measurement", {"Voltage": 20.0, "Current": 12.8, "Tick": 2})  # far below: saturates
    node.poll(0.0)
    assert node.state == NodeState.RUNNING and node.output.saturated
    node.stop()
    status = [f for f in tester.collect() if f.name == "DG1_Status"][-1].signals
    assert status["State"] == NodeState.STOPPED and status["SatActive"] == 0
    assert node.output is None
