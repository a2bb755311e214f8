"""A node uses only authenticated, fresh frames: spoofs, replays and duplicates are refused
and counted, refusal flags age out, and a node without a secret runs unauthenticated."""

from __future__ import annotations

import pytest

from dcmg.contract.faults import HEALING, Fault
from dcmg.contract.states import NodeState
from tests.firmware_sim.conftest import GRID_HASH, AuthTester

HASH32 = int(GRID_HASH[:8], 16)


def _measure(tester, node, tick, V=48.0, I=12.8):
    tester.send("DG1_Measurement", {"Voltage": V, "Current": I, "Tick": tick})
    node.poll(0.0)


def _commands(tester):
    return [f.signals for f in tester.collect() if f.name == "DG1_Command"]


@pytest.fixture
def spoofer(wire, channel):
    """A sender on the same bus with the wrong secret: it knows every layout, not the keys."""
    return AuthTester(wire, channel(), secret=b"\x55" * 32)


def test_a_spoofed_measurement_is_refused_counted_and_not_acted_on(make_node, tester, spoofer, gains_bytes):
    node = make_node(gains_bytes)
    _measure(tester, node, 1)
    assert len(_commands(tester)) == 1
    _measure(spoofer, node, 2, V=30.0)
    assert _commands(tester) == [] and node.counters.mac_refused == 1
    assert node.faults & Fault.MEAS_REJECTED and node.logic.meas.V_V == 48.0
    _measure(tester, node, 2)
    assert [c["Tick"] for c in _commands(tester)] == [2]


def test_an_unauthenticated_frame_is_refused(make_node, tester, wire, gains_bytes):
    node = make_node(gains_bytes)
    tester.bus.send(wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 1}))  # MAC 0
    node.poll(0.0)
    assert node.counters.mac_refused == 1 and _commands(tester) == []


def test_replays_and_duplicates_are_refused(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    captured = []
    for tick in (1, 2):
        signals = {"Voltage": 48.0, "Current": 12.8, "Tick": tick}
        captured += tester.secoc.protect("DG1_Measurement", signals, tick)
        tester.bus.send(captured[-1])
        node.poll(0.0)
    tester.collect()
    for msg in captured:  # the same authentic frames again
        tester.bus.send(msg)
    node.poll(0.0)
    assert node.counters.replay_refused == 2 and _commands(tester) == []
    assert node.logic.plant_tick.value == 2


def test_a_spoofed_tick_jump_does_not_move_the_node_s_time(make_node, tester, spoofer, gains_bytes):
    node = make_node(gains_bytes)
    _measure(tester, node, 5)
    spoofer.send("PlantSync", {"Tick": 5 + 30000, "Mode": 0, "Running": 1})
    _measure(spoofer, node, 5 + 30000)
    assert node.logic.plant_tick.reference == 5 and node.counters.mac_refused == 2
    _measure(tester, node, 6)
    assert [c["Tick"] for c in _commands(tester)] == [5, 6]


def test_a_spoofed_foreign_grid_is_ignored(make_node, tester, spoofer, gains_bytes):
    node = make_node(gains_bytes)
    for t in range(3):
        spoofer.send("PlantStatus", {"SimTime": t * 0.1, "GridHash": 0})
        _measure(tester, node, t + 1)
    assert not node.faults & Fault.FOREIGN_GRID and node.state == NodeState.RUNNING
    assert node.counters.mac_refused == 3


def test_a_spoofed_consensus_value_is_not_used(make_node, tester, spoofer, gains_bytes):
    node = make_node(gains_bytes)
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.75, "Seq": 0})
    spoofer.send("DG2_Consensus", {"PerUnitCurrent": 1.5, "Seq": 0})
    node.poll(0.0)
    assert node.counters.mac_refused == 1 and node.faults & Fault.NEIGHBOUR_REJECTED
    n_c = node.gains.timing.consensus_ticks
    _measure(tester, node, n_c)
    assert node.output.neighbours_used == 1
    assert node.logic.usable[2].value == 0.75


def test_refusal_flags_age_out(make_node, tester, spoofer, gains_bytes):
    node = make_node(gains_bytes)
    _measure(spoofer, node, 1)
    _measure(tester, node, 1)
    assert node.faults & Fault.MEAS_REJECTED
    age_ticks = round(HEALING[Fault.MEAS_REJECTED].age_s / node.period_s)
    for tick in range(2, age_ticks + 3):
        _measure(tester, node, tick)
    assert not node.faults & Fault.MEAS_REJECTED
    assert node.counters.meas_rejected == 1  # the count stays


def test_a_node_without_a_secret_runs_unauthenticated(make_node, wire, channel, gains_bytes):
    node = make_node(gains_bytes, secret=None)
    plain = AuthTester(wire, channel(), secret=None)
    _measure(plain, node, 1)
    _measure(plain, node, 1)  # freshness still holds: the duplicate is dropped
    assert [c["Tick"] for c in _commands(plain)] == [1]
    assert node.counters.replay_refused == 1 and node.report()["authenticated"] is False


def test_a_stale_neighbour_rejoins_with_its_first_frame_after_a_long_silence(make_node, tester, gains_bytes):
    node = make_node(gains_bytes, consensus_wait_s=0.0)
    n_c = node.gains.timing.consensus_ticks
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.75, "Seq": 0})
    for tick in range(1, 40 * n_c):  # 40 rounds of silence: more than Seq's 16
        _measure(tester, node, tick)
    assert node.faults & Fault.NEIGHBOUR_STALE and node.state == NodeState.RUNNING  # local loop
    assert node.output.neighbours_used == 0
    back = 40 * n_c
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.7, "Seq": back // n_c - 1})  # the previous round
    _measure(tester, node, back)
    assert node.counters.mac_refused == 0 and not node.faults & Fault.NEIGHBOUR_STALE
    assert node.output.neighbours_used == 1 and node.logic.usable[2].value == pytest.approx(0.7, abs=1e-4)


def test_an_authentic_tick_jump_is_refused_and_the_plant_s_time_goes_on(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    tester.send("PlantSync", {"Tick": 5, "Mode": 0, "Running": 1})
    _measure(tester, node, 5)
    tester.send("PlantSync", {"Tick": 5 + 30000, "Mode": 0, "Running": 1})  # signed, but implausible
    node.poll(0.0)
    assert node.counters.tick_refused == 1 and node.logic.plant_tick.reference == 5
    tester.send("PlantSync", {"Tick": 6, "Mode": 0, "Running": 1})
    _measure(tester, node, 6)
    assert node.logic.plant_tick.synced == 6 and [c["Tick"] for c in _commands(tester)] == [5, 6]
