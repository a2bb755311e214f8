"""Lockstep status frames: a node heartbeats on its wall-clock timer only until the plant
ticks; from the plant's first PlantSync on, its status frames are paced by ticks (found on
the real CAN stack, issue #20: under emulation a node's first measurement can come long
after the PlantSync of its tick, and the timer filled that gap with status frames)."""

from __future__ import annotations

from dcmg.firmware_sim.drivers import HEARTBEAT_S, LockstepDriver


class FakeWall:
    """A wall clock [s] the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _status_frames(bus, wire) -> int:
    status_id = wire.frame_id("DG1_Status")
    n = 0
    while (msg := bus.recv(timeout=0.0)) is not None:
        n += msg.arbitration_id == status_id
    return n


def _idle_turns(node, wall: FakeWall, turns: int) -> None:
    for _ in range(turns):
        wall.t += 2 * HEARTBEAT_S
        node.serve()


def test_heartbeats_stop_once_the_plant_ticks(make_node, gains_bytes, tester, channel, wire):
    node = make_node(gains_bytes)
    wall = FakeWall()
    node.driver = LockstepDriver(node, consensus_wait_s=0.5, wall_clock=wall)
    listener = channel()
    _idle_turns(node, wall, 3)
    assert _status_frames(listener, wire) == 3  # waiting for the plant: one per heartbeat period
    tester.send("PlantSync", {"Tick": 0, "Mode": 0, "Running": 1})
    _idle_turns(node, wall, 5)  # the tick's measurement is late (a slow process)
    assert node.counters.ticks == 0
    assert _status_frames(listener, wire) == 0
