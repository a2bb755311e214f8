"""The embedded-style node, driven by message and signal names in lockstep."""

from __future__ import annotations

import itertools

import pytest

from dcmg.contract.faults import Fault
from dcmg.contract.gainfile import encode
from dcmg.contract.states import NodeState
from dcmg.firmware_sim.control_law import LawParams, LawState, start_state, step
from tests.firmware_sim.conftest import GRID_HASH, ManualClock, make_gains

HASH32 = int(GRID_HASH[:8], 16)


def _measure(tester, node, tick, V, I):
    tester.send("DG1_Measurement", {"Voltage": V, "Current": I, "Tick": tick})
    node.poll(0.0)


def test_boot_with_gains_is_ready_and_reports_its_gain_set(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    assert node.state == NodeState.READY
    status = tester.expect("DG1_Status")
    assert status["State"] == NodeState.READY and status["GainVersion"] == 7
    assert status["GainChecksum"] != 0 and status["FaultNoGains"] == 0


def test_commands_equal_the_control_law(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    tester.send("PlantStatus", {"SimTime": 0.0, "GridHash": HASH32})
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.75, "Seq": 0})
    node.poll(0.0)
    params = LawParams.from_gains(make_gains())
    n_c = node.gains.timing.consensus_ticks
    samples = [(47.9, 13.0), (47.95, 13.2), (48.02, 12.9), (48.1, 12.5), (47.99, 12.8)]
    state = start_state(params, *samples[0])  # the first control tick starts at the operating point
    # lockstep: from consensus tick n_c on, the values of round 0 (Seq 0) are used
    for tick, (V, I) in enumerate(samples, start=n_c):
        _measure(tester, node, tick, V, I)
        expected, state = step(params, state, V, I, {2: 0.75})
        cmd = tester.expect("DG1_Command")
        assert cmd["Tick"] == tick and cmd["Safe"] == 0
        assert cmd["Command"] == pytest.approx(expected.command_V, abs=0.00051)  # 1 mV quantisation
    assert node.state == NodeState.RUNNING
    assert node.law_state.integrator_Vs == pytest.approx(state.integrator_Vs, rel=1e-12)


def test_the_command_goes_out_before_the_consensus_frame_every_consensus_period(
    make_node, tester, gains_bytes
):
    """The converter's command first: a consensus frame sent before it wakes the neighbours
    while this tick's commands are still owed (real time at 1 kHz: the consensus ticks'
    commands were the latest of all)."""
    node = make_node(gains_bytes)
    tester.collect()
    order = []
    n_c = node.gains.timing.consensus_ticks
    for tick in range(1, 21):
        if tick % n_c == 0:  # the neighbour's previous round, which the consensus tick uses
            tester.send("DG2_Consensus", {"PerUnitCurrent": 0.8, "Seq": tick // n_c - 1})
        _measure(tester, node, tick, 48.0, 12.8)
        order += [f.name for f in tester.collect() if f.name in ("DG1_Consensus", "DG1_Command")]
    cons = [i for i, n in enumerate(order) if n == "DG1_Consensus"]
    assert len(cons) == 2  # ticks 10 and 20 with T_c = 10 T_s
    assert all(order[i - 1] == "DG1_Command" for i in cons)
    value = next(f for f in tester.seen if f.name == "DG1_Consensus").signals["PerUnitCurrent"]
    assert value == pytest.approx(12.8 / 16.0, abs=1e-4)


def test_a_late_first_round_is_waited_for_not_skipped(make_node, tester, gains_bytes):
    """A neighbour never heard yet is silent since this node's gains were activated, not
    forever: the first consensus tick waits for its round-0 value as for any other round
    (it ran without it, and lockstep runs differed when that frame was merely late)."""
    node = make_node(gains_bytes)
    n_c = node.gains.timing.consensus_ticks
    for tick in range(1, n_c):
        _measure(tester, node, tick, 48.0, 12.8)
    tester.collect()
    _measure(tester, node, n_c, 48.0, 12.8)  # DG2's round 0 is not in: the tick waits
    assert "DG1_Command" not in [f.name for f in tester.collect()]
    assert not node.faults & Fault.NEIGHBOUR_STALE
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.9, "Seq": 0})
    node.poll(0.0)
    assert "DG1_Command" in [f.name for f in tester.collect()]
    assert node.output.neighbours_used == 1


def test_stale_neighbour_is_dropped_and_flagged(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.9, "Seq": 0})
    node.poll(0.0)
    n_c = node.gains.timing.consensus_ticks
    _measure(tester, node, n_c, 48.0, 12.8)  # the first consensus tick uses round 0
    assert node.output.neighbours_used == 1
    assert not node.faults & Fault.NEIGHBOUR_STALE
    for tick in range(n_c + 1, 40):  # silence for more than 3 consensus periods (30 ticks)
        _measure(tester, node, tick, 48.0, 12.8)
    assert node.faults & Fault.NEIGHBOUR_STALE
    assert node.output.neighbours_used == 0 and node.output.u_G_V == 0.0
    assert node.state == NodeState.RUNNING  # not fatal


def test_consensus_term_is_the_weighted_sum_of_current_differences():
    """u_G = Σ_j k_ij (y_i − y_j) with y = I_t / P_n, computed by hand for two neighbours."""
    params = LawParams.from_gains(make_gains(neighbours=((2, 0.5), (3, -1.25))))
    I_t = 12.8  # y_i = 0.8 pu at P_n = 16 A
    out, _ = step(params, LawState(), 48.0, I_t, {2: 0.6, 3: 0.95})
    assert out.u_G_V == pytest.approx(0.5 * (0.8 - 0.6) - 1.25 * (0.8 - 0.95), rel=1e-12)
    assert out.neighbours_used == 2
    only_2, _ = step(params, LawState(), 48.0, I_t, {2: 0.6})  # neighbour 3 stale: no term
    assert only_2.u_G_V == pytest.approx(0.5 * (0.8 - 0.6), rel=1e-12)
    assert out.command_V - only_2.command_V == pytest.approx(-1.25 * (0.8 - 0.95), rel=1e-9)


def _first_stale_tick(node, tester, last_tick: int) -> int | None:
    """Drive lockstep ticks 1 … last_tick after one DG2 consensus frame at time 0."""
    tester.send("DG2_Consensus", {"PerUnitCurrent": 0.9, "Seq": 0})
    node.poll(0.0)
    for tick in range(1, last_tick + 1):
        _measure(tester, node, tick, 48.0, 12.8)
        if node.faults & Fault.NEIGHBOUR_STALE:
            return tick
    return None


@pytest.mark.parametrize("control_period_s", [0.5e-3, 1e-3])
def test_a_neighbour_is_stale_at_the_tick_the_gain_file_implies(make_node, tester, control_period_s):
    """Lockstep time is the plant's tick × the gain file's control period: the neighbour
    goes stale at the first tick k with k T_s > the gain file's stale-link timeout."""
    gains = make_gains(control_period_s=control_period_s, consensus_period_s=0.01)
    node = make_node(encode(gains), consensus_wait_s=0.0)  # DG2 stays silent: do not wait for it
    T_s, timeout = gains.timing.control_period_s, gains.timeouts.stale_link_s
    expected = next(k for k in itertools.count(1) if k * T_s > timeout + 1e-12)
    assert expected == 3 * gains.timing.consensus_ticks + 1  # 3 consensus periods, then one tick
    assert _first_stale_tick(node, tester, expected + 5) == expected


def test_missing_measurements_give_the_safe_command_and_a_fault(make_node, tester, gains_bytes):
    clock = ManualClock()
    node = make_node(gains_bytes, mode="realtime", clock=clock)
    tester.send("DG1_Measurement", {"Voltage": 47.5, "Current": 12.0, "Tick": 1})
    node.poll(0.0)  # real time: the measurement is answered at once
    assert node.state == NodeState.RUNNING
    clock.t = 0.010  # 10 control periods later, no new measurement (timeout is 5)
    node.control_tick()  # the watchdog tick: fault and status, no second command for tick 1
    assert node.faults & Fault.MEAS_TIMEOUT and node.state == NodeState.FAULT
    frames = tester.collect()
    cmds = [f for f in frames if f.name == "DG1_Command"]
    assert [c.signals["Tick"] for c in cmds] == [1]
    status = [f for f in frames if f.name == "DG1_Status"][-1].signals
    assert status["State"] == NodeState.FAULT and status["FaultMeasTimeout"] == 1
    # measurements return: the fault clears and control resumes
    tester.send("DG1_Measurement", {"Voltage": 47.6, "Current": 12.0, "Tick": 11})
    node.poll(0.0)
    assert node.state == NodeState.RUNNING and not node.faults & Fault.MEAS_TIMEOUT


def test_gains_for_another_node_are_refused(make_node, tester):
    node = make_node(encode(make_gains(node_id=3)))
    assert node.state == NodeState.WAITING_FOR_GAINS
    assert node.faults & Fault.FOREIGN_NODE
    assert "gain file is for node 3, expected node 1" in node.gain_refusal
    status = tester.expect("DG1_Status")
    assert status["FaultForeignNode"] == 1 and status["GainVersion"] == 0
    _measure(tester, node, 1, 48.0, 0.0)
    assert tester.expect("DG1_Command")["Safe"] == 1


def test_corrupted_gain_file_is_refused(make_node, tester, gains_bytes):
    node = make_node(gains_bytes.replace(b'"k_V":-0.5', b'"k_V":-5.5'))
    assert node.state == NodeState.WAITING_FOR_GAINS and node.faults & Fault.BAD_GAINS
    assert "checksum mismatch" in node.gain_refusal
    assert tester.expect("DG1_Status")["FaultBadGains"] == 1


def test_missing_gain_file(make_node):
    node = make_node(None)
    assert node.state == NodeState.WAITING_FOR_GAINS and node.faults & Fault.NO_GAINS


def test_foreign_grid_stops_control_after_a_debounce_and_heals_when_the_grid_returns(
    make_node, tester, gains_bytes
):
    node = make_node(gains_bytes)
    tester.send("PlantStatus", {"SimTime": 0.0, "GridHash": 0x12345678})
    _measure(tester, node, 1, 48.0, 12.8)
    assert not node.faults & Fault.FOREIGN_GRID  # one announcement is not yet confirmed
    tester.send("PlantStatus", {"SimTime": 0.1, "GridHash": 0x12345678})
    _measure(tester, node, 2, 48.0, 12.8)
    assert node.faults & Fault.FOREIGN_GRID and node.state == NodeState.FAULT
    assert [f for f in tester.collect() if f.name == "DG1_Command"][-1].signals["Safe"] == 1
    tester.send("PlantStatus", {"SimTime": 0.2, "GridHash": HASH32})  # the real plant is back
    _measure(tester, node, 3, 48.0, 12.8)
    assert not node.faults & Fault.FOREIGN_GRID and node.state == NodeState.RUNNING
    assert [f for f in tester.collect() if f.name == "DG1_Command"][-1].signals["Safe"] == 0


def test_out_of_range_measurement_is_rejected_and_counted(make_node, tester, wire, gains_bytes):
    node = make_node(gains_bytes)
    msg = wire.message("DG1_Measurement")
    data = msg.encode(
        {"Voltage": 65.5, "Current": 0.0, "Tick": 1, "Mac": 0}, strict=False
    )  # above the 65 V range
    tester.collect()
    tester.send_raw(msg.frame_id, data)
    node.poll(0.0)
    assert (
        node.counters.wire_refused == 1
        and node.counters.meas_rejected == 1
        and node.faults & Fault.MEAS_REJECTED
    )
    assert wire.rejects.out_of_range["DG1_Measurement"] == 1
    assert not [f for f in tester.collect() if f.name == "DG1_Command"]  # nothing computed from it


def test_out_of_range_consensus_is_rejected(make_node, tester, wire, gains_bytes):
    node = make_node(gains_bytes)
    msg = wire.message("DG2_Consensus")
    tester.send_raw(msg.frame_id, msg.encode({"PerUnitCurrent": 1.9, "Seq": 0, "Mac": 0}, strict=False))
    node.poll(0.0)
    assert node.counters.consensus_rejected == 1 and node.faults & Fault.NEIGHBOUR_REJECTED


def test_acceptance_filters_keep_other_traffic_away(make_node, tester, wire, gains_bytes):
    node = make_node(gains_bytes)
    before = wire.rejects.unknown_id
    tester.send("DG3_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 1})  # not this node's
    tester.send_raw(0x123, b"")
    assert node.poll(0.0) == 0 and wire.rejects.unknown_id == before
    ids = node.accepted_ids()
    assert wire.frame_id("DG1_Measurement") in ids["hil"]
    assert {wire.frame_id(f"DG{j}_Consensus") for j in node.params.listen_ids if j != 1} <= set(ids["net"])
    _measure(tester, node, 1, 48.0, 12.8)
    assert tester.expect("DG1_Command")["Safe"] == 0


def test_unknown_frames_are_ignored_and_counted(make_node, tester, wire, gains_bytes):
    node = make_node(gains_bytes, filters=False)  # an adapter without acceptance filters
    before = wire.rejects.unknown_id
    tester.send_raw(0x7FF, b"\x01\x02")
    tester.send_raw(0x123, b"")
    node.poll(0.0)
    assert wire.rejects.unknown_id == before + 2
    assert node.state == NodeState.READY
    _measure(tester, node, 1, 48.0, 12.8)
    assert tester.expect("DG1_Command")["Safe"] == 0


def test_stop_reports_stopped(make_node, tester, gains_bytes):
    node = make_node(gains_bytes)
    node.stop()
    statuses = [f for f in tester.collect() if f.name == "DG1_Status"]
    assert statuses[-1].signals["State"] == NodeState.STOPPED
