"""The real-time driver answers each measurement at once and never commands a tick twice."""

from __future__ import annotations

from dcmg.contract.faults import Fault
from tests.firmware_sim.conftest import ManualClock


def _measure(tester, tick: int) -> None:
    tester.send("DG1_Measurement", {"Voltage": 47.9, "Current": 12.0, "Tick": tick})


def _command_ticks(tester) -> list[int]:
    return [int(f.signals["Tick"]) for f in tester.collect() if f.name == "DG1_Command"]


def test_a_node_never_sends_two_commands_for_one_tick(make_node, tester, gains_bytes):
    clock = ManualClock()
    node = make_node(gains_bytes, mode="realtime", clock=clock)
    _measure(tester, 1)
    node.poll(0.0)
    _measure(tester, 1)  # the same tick again (a repeated frame)
    node.poll(0.0)
    node.control_tick()  # a timer tick while the measurement is fresh: nothing to answer
    _measure(tester, 2)
    _measure(tester, 3)  # the node was away: tick 2's measurement is superseded
    node.poll(0.0)
    clock.t = 0.010  # no measurement for longer than the timeout: a watchdog tick
    node.serve()
    node.control_tick()
    assert _command_ticks(tester) == [1, 3]
    c = node.driver.counters
    # the repeated frame is a replay: its freshness refuses it before the driver sees it
    assert (c.duplicate_measurements, c.measurements_superseded, c.measurement_gaps) == (0, 1, 1)
    assert c.watchdog_ticks >= 1 and node.faults & Fault.MEAS_TIMEOUT
    counters = node.report()["counters"]
    assert counters["commands_sent"] == 2 and counters["replay_refused"] == 1


def test_a_late_tick_is_a_deadline_miss(make_node, tester, gains_bytes):
    clock = ManualClock()
    node = make_node(gains_bytes, mode="realtime", clock=clock)
    _measure(tester, 1)
    node.poll(0.0)
    assert node.counters.deadline_misses == 0
    _measure(tester, 2)
    node.on_raw(node.hil.recv(1.0))  # taken in at t = 0 …
    clock.t = 0.0008  # … answered 0.8 periods later
    node.driver.after_poll()
    assert node.counters.deadline_misses == 1 and node.faults & Fault.DEADLINE_MISSED
    assert _command_ticks(tester) == [1, 2]


def test_while_measurements_flow_only_the_hil_link_wakes_a_running_node(make_node, tester, gains_bytes):
    """Real time, running, the last measurement younger than two periods: a poll waits for
    the HIL link only (the microgrid bus is read when it wakes); before the first
    measurement, once they stop, and always in lockstep, both buses wake it."""
    clock = ManualClock()
    node = make_node(gains_bytes, mode="realtime", clock=clock)
    assert not node.driver.wakes_on_hil_only()
    _measure(tester, 1)
    node.poll(0.0)
    assert node.state.name == "RUNNING" and node.driver.wakes_on_hil_only()
    clock.t = 1.9 * node.period_s
    assert node.driver.wakes_on_hil_only()
    clock.t = 2.0 * node.period_s
    assert not node.driver.wakes_on_hil_only()
    lockstep = make_node(gains_bytes)
    _measure(tester, 1)
    lockstep.poll(0.0)
    assert lockstep.counters.ticks == 1 and not lockstep.driver.wakes_on_hil_only()


def test_a_node_started_mid_run_takes_the_measurement_that_comes_with_its_first_plant_sync(
    make_node, tester, gains_bytes
):
    """A real-time node answers its measurement before the rest of a poll, but PlantSync goes
    with it, first: its full tick is what the measurement's short freshness is rebuilt
    against (a node restarted at tick 5000 refused it as a bad MAC when it went second)."""
    clock = ManualClock()
    node = make_node(gains_bytes, mode="realtime", clock=clock)
    tester.send("PlantSync", {"Tick": 5000, "Mode": 1, "Running": 1})
    _measure(tester, 5000)
    node.poll(0.0)
    assert node.counters.meas_rejected == 0 and node.counters.mac_refused == 0
    assert _command_ticks(tester) == [5000]


def test_rounds_of_one_tick_keep_the_order_and_wake_on_every_bus(make_node, tester):
    """With T_c = T_s a neighbour's frame of the round the next tick uses can come with that
    tick's measurement: the node neither answers first nor waits on the HIL link alone."""
    from dcmg.contract.gainfile import encode
    from tests.firmware_sim.conftest import make_gains

    clock = ManualClock()
    node = make_node(encode(make_gains(consensus_period_s=0.001)), mode="realtime", clock=clock)
    _measure(tester, 1)
    node.poll(0.0)
    assert node.logic.tick_constants().consensus_ticks == 1 and node.state.name == "RUNNING"
    assert not node.driver.answers_first() and not node.driver.wakes_on_hil_only()
