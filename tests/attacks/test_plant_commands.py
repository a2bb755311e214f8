"""The plant takes one authenticated command per node and tick: a second one for the same
tick, a forged one and a late one are not applied, and each is counted."""

from __future__ import annotations

import can
import pytest

from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.pacing import CommandLatch
from dcmg.runtime.plant_process import PlantConfig, PlantProcess
from tests.firmware_sim.conftest import SECRET
from tests.harness import wait_for


@pytest.fixture
def plant_and_node(tmp_path):
    wire = Wire()
    plant_bus = can.Bus(interface="virtual", channel="plant-commands", receive_own_messages=False)
    node_bus = can.Bus(interface="virtual", channel="plant-commands", receive_own_messages=False)
    config = PlantConfig(control_period_s=1e-3, secret=SECRET)
    plant = PlantProcess(
        builtin_grid(),
        load_scenario("builtin:paper_10s"),
        wire,
        plant_bus,
        plant_bus,
        config,
        tmp_path / "t.spool",
    )
    yield plant, node_bus
    plant.record.trace.close()
    plant_bus.shutdown()
    node_bus.shutdown()


def _command(secoc: SecOC, tick: int, volts: float) -> can.Message:
    signals = {"Command": volts, "Tick": tick, "Saturated": 0, "Safe": 0}
    (msg,) = secoc.protect("DG1_Command", signals, tick)
    return msg


def test_one_command_per_node_and_tick(plant_and_node):
    plant, bus = plant_and_node
    node, forger = SecOC(plant.wire, SECRET), SecOC(plant.wire, b"\x01" * 32)
    bus.send(_command(forger, 7, 60.0))
    bus.send(_command(node, 7, 48.5))
    bus.send(_command(node, 7, 30.0))  # a second one, authentic, for the same tick
    bus.send(_command(node, 6, 40.0))  # late
    latch = CommandLatch(len(plant.ids))
    latch.open(7, 0.0)

    def drained() -> bool:
        plant.drain(0.01, latch)
        refused = plant.refused()
        return sum(refused["bad_mac"].values()) + sum(refused["replayed"].values()) == 3

    wait_for(drained, "the plant to take the four commands")
    applied = latch.close()
    assert applied[0] == (pytest.approx(48.5, abs=1e-3), False) and applied[1:] == [None] * (len(applied) - 1)
    refused = plant.refused()
    assert refused["bad_mac"] == {"DG1_Command": 1}
    assert refused["replayed"] == {"DG1_Command": 2}  # the second one and the older one
