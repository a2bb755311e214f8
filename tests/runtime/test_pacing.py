"""Real-time accounting without timing: a late command is applied at the next tick and
counted; duplicates, stale and missing commands are counted; the schedule skips slots."""

from __future__ import annotations

import itertools

import can
import numpy as np
import pytest

from dcmg.contract.wire import Wire
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.pacing import CommandLatch, Pacer
from dcmg.runtime.plant_process import PlantConfig, PlantProcess

_channels = itertools.count()


def test_latch_applies_a_late_command_at_the_next_tick_and_counts_it():
    latch = CommandLatch(2)
    latch.open(0, 0.0)
    assert latch.offer(0, 0, 48.1, False, 0.0002) == "on_time"
    assert latch.close() == [(48.1, False), None]  # DG 1's command of tick 0 is missing
    np.testing.assert_allclose(latch.closed_latency_s, [[0.0002, np.nan], [np.nan, np.nan]])
    latch.open(1, 0.001)
    assert latch.offer(1, 0, 49.0, True, 0.0015) == "late"
    assert latch.offer(0, 1, 48.2, False, 0.0012) == "on_time"
    assert latch.close() == [(48.2, False), (49.0, True)]
    # each from its own tick's frames: the late one from tick 0's
    np.testing.assert_allclose(latch.closed_latency_s, [[0.0002, np.nan], [np.nan, 0.0015]])
    a = latch.account()
    # DG 1's command of tick 1 is still owed when the account is drawn: missed
    assert (a.on_time, a.late, a.missed, a.duplicate, a.stale) == (2, 1, 1, 0, 0)


def test_latch_counts_duplicates_stale_and_missed_commands():
    latch = CommandLatch(1)
    latch.open(0, 0.0)
    latch.offer(0, 0, 48.0, False, 0.0)
    assert latch.offer(0, 0, 47.0, False, 0.0) == "duplicate"  # the first one stands
    assert latch.close() == [(48.0, False)]
    latch.open(1, 0.0)
    assert latch.offer(0, 0, 46.0, False, 0.0) == "duplicate"  # tick 0 was answered on time
    assert latch.offer(0, 7, 46.0, False, 0.0) == "stale"
    assert latch.close() == [None]
    latch.open(2, 0.0)
    assert latch.close() == [None]  # tick 1's command never came: missed once, not twice
    a = latch.account()
    assert (a.on_time, a.late, a.missed, a.duplicate, a.stale) == (1, 0, 2, 2, 1)
    assert a.missed_by_dg == (2,)


def test_latch_counts_misses_by_dg_and_a_late_command_is_not_one():
    latch = CommandLatch(2)
    latch.open(0, 0.0)
    latch.offer(0, 0, 48.0, False, 0.0)
    latch.close()  # DG 1 has not answered tick 0 yet
    latch.open(1, 0.0)
    assert latch.offer(1, 0, 48.0, False, 0.0) == "late"  # DG 1's tick-0 command, late
    latch.offer(0, 1, 48.0, False, 0.0)
    latch.close()  # DG 1's tick-1 command missing
    latch.open(2, 0.0)
    latch.offer(0, 2, 48.0, False, 0.0)
    latch.close()  # … never came: missed; tick 2's still owed at the end
    a = latch.account()
    assert (a.late, a.missed, a.missed_by_dg) == (1, 2, (0, 2))


def test_pacer_skips_slots_that_have_passed_instead_of_catching_up():
    now = [0.0]
    pacer = Pacer(period_s=0.001, spin_s=0.0, clock=lambda: now[0])
    assert pacer.align(0) == 0
    now[0] = 0.0057  # slot 1 should have started at 1 ms: the plant was away
    assert pacer.align(1) == 4  # slots 1 … 4 are lost; slot 1 now runs from 5 ms to 6 ms
    assert pacer.start_s(2) == pytest.approx(0.006)
    polls = []

    def poll(timeout):
        polls.append(timeout)
        now[0] += 0.0002

    pacer.wait_until(pacer.start_s(2), poll)
    assert now[0] >= 0.006 and len(polls) == 2 and pacer.align(2) == 0


@pytest.fixture
def plant_and_nodes(tmp_path):
    name = f"pacing{next(_channels)}"
    plant_bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
    nodes_bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
    grid = resolve_grid("builtin:paper_4dg")
    wire = Wire()
    config = PlantConfig(control_period_s=0.001, mode="realtime")
    trace = tmp_path / "plant_trace.spool"
    plant = PlantProcess(grid, load_scenario("builtin:paper_10s"), wire, plant_bus, plant_bus, config, trace)
    yield plant, wire, nodes_bus
    plant.record.trace.close()
    plant_bus.shutdown()
    nodes_bus.shutdown()


def _command(wire: Wire, dg: int, tick: int, volts: float) -> can.Message:
    return wire.encode(
        wire.dg_message("Command", dg), {"Command": volts, "Tick": tick, "Saturated": 0, "Safe": 0}
    )


def test_plant_applies_a_late_command_at_the_next_tick_and_counts_it(plant_and_nodes):
    plant, wire, nodes = plant_and_nodes
    latch = CommandLatch(4)
    latch.open(0, plant.send_tick(0))
    for dg in (2, 3, 4):
        nodes.send(_command(wire, dg, 0, 48.0))
    plant.drain(0.0, latch)
    plant.end_tick(latch.close())  # DG1's command of tick 0 is not in: held
    held = plant.record.trace.last("command_V")[0]
    assert held == plant.last_cmd[0]

    latch.open(1, plant.send_tick(1))
    nodes.send(_command(wire, 1, 0, 50.0))  # tick 0's command, after its window closed
    for dg in (2, 3, 4):
        nodes.send(_command(wire, dg, 1, 48.5))
    nodes.send(_command(wire, 2, 1, 40.0))  # a second command for one tick: a replay
    for _ in range(200):  # the frames are queued already; the bound only ends a failure
        if latch.counts["late"] and latch.counts["on_time"] == 6 and plant.refused()["replayed"]:
            break
        plant.drain(0.05, latch)
    plant.end_tick(latch.close())
    assert list(plant.record.trace.last("command_V")) == [50.0, 48.5, 48.5, 48.5]
    a = latch.account()
    # DG1's command of tick 1 is still owed when the account is drawn: missed; the second
    # command of DG2 never reaches the latch: its freshness refuses it as a replay
    assert (a.late, a.duplicate, a.on_time, a.missed) == (1, 0, 6, 1)
    assert plant.refused()["replayed"] == {"DG2_Command": 1}
