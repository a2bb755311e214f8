"""Fault events: parsed with every problem named, resolved against the DBC, applied by the hub."""

from __future__ import annotations

import pytest

from dcmg.contract.wire import Wire
from dcmg.errors import ScenarioError
from dcmg.physics.scenario import parse_scenario
from dcmg.runtime.fault_injection import FaultPlanError, HubFaults, SimClock, fault_plan
from dcmg.runtime.loopback import ID, RECORD


def _scenario(*events: dict):
    return parse_scenario({"name": "f", "duration_s": 1.0, "event": list(events)})


def test_every_problem_of_fault_events_is_named_at_once():
    with pytest.raises(ScenarioError) as err:
        _scenario(
            {"t_s": 0.1, "fault": "drop", "probability": 1.5},
            {"t_s": 0.2, "frames": 3},
            {"t_s": 0.3, "fault": "stop", "process": "plant"},
            {"t_s": 0.4, "fault": "kill", "probability": 0.5},
        )
    text = str(err.value)
    assert "event.0.probability" in text and "expected a value in [0, 1]" in text
    assert "fault 'drop' expects 'message', found none" in text
    assert "'frames' belongs to a fault event" in text
    assert "fault 'stop' expects 'stop_wall_s', found none" in text
    assert "fault 'kill' does not use 'probability'" in text


def test_fault_events_resolve_to_hub_rules_injections_and_actions():
    wire = Wire()
    scenario = _scenario(
        {"t_s": 0.2, "fault": "drop", "message": "DG*_Consensus", "probability": 0.05, "fault_s": 0.5},
        {"t_s": 0.3, "fault": "babble", "message": "DG1_DiagRequest", "frames": 100},
        {"t_s": 0.4, "fault": "kill", "dgs": [2, 3]},
    )
    plan = fault_plan(scenario, wire, 1e-3, (1, 2, 3, 4))
    [rule] = plan.bus_rules
    assert (rule.from_tick, rule.to_tick, rule.probability) == (200, 700, 0.05)
    assert set(rule.ids) == {wire.frame_id(f"DG{i}_Consensus") for i in range(1, 17)}
    [inj] = plan.injections
    assert inj.ids == (wire.frame_id("DG1_DiagRequest"),) and not inj.hil and inj.tick == 300
    assert [(a.process, a.tick) for a in plan.actions] == [("node2", 400), ("node3", 400)]


def test_a_message_pattern_that_names_nothing_is_refused():
    scenario = _scenario(
        {"t_s": 0.2, "fault": "drop", "message": "DG*_Nothing", "probability": 1, "fault_s": 1}
    )
    with pytest.raises(FaultPlanError, match="names no message of the DBC"):
        fault_plan(scenario, Wire(), 1e-3, (1,))


def _records(*ids: int) -> bytes:
    return b"".join(RECORD.pack(i, 0, 1, bytes([i & 0xFF]).ljust(8, b"\0")) for i in ids)


def _ids(records: bytes) -> list[int]:
    return [ID.unpack_from(records, k)[0] for k in range(0, len(records), RECORD.size)]


def test_the_hub_applies_rules_only_in_their_tick_window_and_counts_them():
    wire = Wire()
    cons = wire.frame_id("DG1_Consensus")
    sync = wire.frame_id("PlantSync")
    scenario = _scenario(
        {"t_s": 0.001, "fault": "drop", "message": "DG1_Consensus", "probability": 1, "fault_s": 0.001},
        {"t_s": 0.002, "fault": "delay", "message": "DG1_Consensus", "delay_s": 0.002, "fault_s": 0.001},
    )
    clock = SimClock(sync)
    faults = HubFaults(fault_plan(scenario, wire, 1e-3, (1,)).bus_rules, clock)
    apply = lambda recs: _ids(faults.apply(recs, RECORD.size, lambda r: ID.unpack_from(r)[0]))  # noqa: E731
    assert apply(_records(sync, cons)) == [sync, cons]  # tick 0: no rule yet
    assert apply(_records(sync, cons)) == [sync]  # tick 1: dropped
    assert apply(_records(sync, cons)) == [sync]  # tick 2: held for 2 ticks
    assert apply(_records(sync, cons)) == [sync, cons]  # tick 3: rules over
    assert apply(_records(sync)) == [cons, sync]  # tick 4: the held frame comes out as it begins
    assert [(c["kind"], c["matched"], c["acted"]) for c in faults.stats()] == [
        ("drop", 1, 1),
        ("delay", 1, 1),
    ]
