"""Progress follows what the plant reports on the bus, and stays silent off a terminal."""

from __future__ import annotations

from dcmg.contract.wire import Wire
from dcmg.runtime.loopback import LoopbackBus
from dcmg.runtime.progress import RunProgress, step
from tests.harness import wait_for


def test_the_run_bar_follows_the_plant_status_frames(hub):
    wire = Wire()
    plant = LoopbackBus(hub.channel)
    try:
        with RunProgress(10.0, enabled=True) as progress:
            progress.watch("dcmg-loopback", hub.channel)
            for sim_s in (0.1, 2.5, 4.0):
                plant.send(wire.encode("PlantStatus", {"SimTime": sim_s, "GridHash": 7}))
                # another frame on the same bus is not progress
                plant.send(wire.encode("DG1_Consensus", {"PerUnitCurrent": 0.5, "Seq": 1}))
            wait_for(lambda: progress.shown_s == 4.0, "the bar at the last reported simulated time")
            plant.send(wire.encode("PlantStatus", {"SimTime": 12.0, "GridHash": 7}))
            wait_for(lambda: progress.shown_s == 10.0, "the bar capped at the run's duration")
    finally:
        plant.shutdown()


def test_nothing_is_shown_off_a_terminal(capsys, hub):
    with RunProgress(10.0) as progress:  # stderr is captured: not a terminal
        progress.watch("dcmg-loopback", hub.channel)
        assert progress.shown_s is None
    with step("a step"):
        pass
    assert capsys.readouterr().err == ""


def test_a_bus_the_bar_cannot_open_leaves_the_run_alone(tmp_path):
    with RunProgress(10.0, enabled=True) as progress:
        progress.watch("dcmg-loopback", str(tmp_path / "no-hub.sock"))
        assert progress.shown_s is None
