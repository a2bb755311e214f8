"""The plant takes its frames as records: each DG's command through a fast path (the compiled
decoder and SecOC's checker, no ``Frame``), every other frame through the general path. Fed
the same genuine, late, future, replayed, forged, malformed and random frames, a plant with
the fast path and one without count the same refusals, offer the same commands to the latch
and see the same node states; and what it sends is what it sent as python-can messages."""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

import can
import pytest
from hypothesis import given, settings

from dcmg.contract.bus import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, record_of
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.pacing import CommandLatch
from dcmg.runtime.plant_process import PlantConfig, PlantProcess, frame_sender
from tests.firmware_sim.conftest import SECRET
from tests.harness import Sink, frame_cases

WIRE = Wire()
KINDS = ("genuine", "genuine", "late", "future", "replay", "forged", "flip", "length", "flags", "random")
KINDS += ("status", "other_dg")


class Records:
    """The plant's receiver, handing over the records it is given (no bus)."""

    def __init__(self) -> None:
        self.queued: list = []

    def records(self, timeout: float) -> list:  # noqa: ARG002 - Receiver.records
        out, self.queued = self.queued, []
        return out


@contextmanager
def _plants():
    """``make(fast)``: plants whose traces live in a temporary folder, closed at the end."""
    made: list[PlantProcess] = []
    tmp = tempfile.TemporaryDirectory()
    tmp_path = Path(tmp.name)

    def make(fast: bool) -> tuple[PlantProcess, Records]:
        bus = Sink()
        config = PlantConfig(control_period_s=1e-3, secret=SECRET)
        trace = tmp_path / f"t{len(made)}.spool"
        plant = PlantProcess(
            builtin_grid(), load_scenario("builtin:paper_10s"), Wire(), bus, bus, config, trace
        )
        plant.secoc.clock_ms = lambda: 1_000  # the authenticators' freshness: the same in both
        if not fast:
            plant._command_paths.clear()  # every frame through the general path
        plant._receive = receiver = Records()
        made.append(plant)
        return plant, receiver

    try:
        yield make
    finally:
        for plant in made:
            plant.record.trace.close()
        tmp.cleanup()


@pytest.fixture
def plants():
    with _plants() as make:
        yield make


def _command(secoc: SecOC, dg: int, tick: int, volts: float, saturated: int) -> tuple:
    signals = {"Command": volts, "Tick": tick, "Saturated": saturated, "Safe": 0}
    return record_of(secoc.protect(f"DG{dg}_Command", signals, tick)[0])


def _frames(kind: str, tick: int, number: int, junk: bytes, byte: int, seen: list) -> list:
    """The records of one step in tick ``tick`` (genuine or spoiled); ``seen``: earlier ones."""
    dg, node = 1 + number % 4, SecOC(WIRE, SECRET)
    volts, sat = 40.0 + number % 200 / 10, number % 2
    genuine = _command(node, dg, tick, volts, sat)
    fid, flags, dlc, data = genuine
    spoiled = {
        "late": lambda: _command(node, dg, tick - 1, volts, sat),
        "future": lambda: _command(node, dg, tick + 1 + byte, volts, sat),
        "replay": lambda: seen[number % len(seen)] if seen else genuine,
        "forged": lambda: _command(SecOC(WIRE, b"\x01" * 32), dg, tick, volts, sat),
        "flip": lambda: (fid, flags, dlc, bytes([*data[:-1], data[-1] ^ (byte | 1)])),
        "length": lambda: (fid, flags, byte % 10, data[: byte % 9]),
        "flags": lambda: (fid, (FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR)[byte % 3], dlc, data),
        "random": lambda: (fid, 0, len(junk), junk),
        "other_dg": lambda: _command(node, 1 + (number + 1) % 4, tick, volts, sat),
    }
    if kind == "status":
        status = WIRE.message(f"DG{dg}_Status")
        signals = {sig.name: 0 for sig in status.signals if sig.name != "Mac"}
        signals |= {"State": number % 5, "GainChecksum": number}
        return [record_of(m) for m in node.protect(f"DG{dg}_Status", signals)]
    return [spoiled[kind]()] if kind in spoiled else [genuine]


def _state(plant: PlantProcess, latch: CommandLatch, applied: list) -> dict:
    return {
        "counts": dict(latch.counts),
        "applied": list(applied),
        "refused": plant.refused(),
        "states": dict(plant.node_states),
        "heard": list(plant.presence._heard),
    }


@settings(max_examples=30, deadline=None)
@given(frame_cases(KINDS))
def test_the_command_fast_path_equals_the_general_path(steps):
    with _plants() as plants:
        _compare_paths(plants, steps)


def _compare_paths(plants, steps) -> None:
    (fast, fast_rx), (general, general_rx) = plants(True), plants(False)
    assert fast._command_paths and not general._command_paths
    latches = CommandLatch(len(fast.ids)), CommandLatch(len(general.ids))
    seen: list = []
    for tick, (kind, number, junk, byte) in enumerate(steps, start=70_000):
        frames = _frames(kind, tick, number, junk, byte, seen)
        seen += frames
        states = []
        for plant, rx, latch in ((fast, fast_rx, latches[0]), (general, general_rx, latches[1])):
            latch.open(tick, 0.0)
            rx.queued = list(frames)
            plant.drain(0.0, latch)
            states.append(_state(plant, latch, latch.close()))
        assert states[0] == states[1]


def test_a_genuine_command_is_applied_and_every_spoiled_one_refused_and_counted(plants):
    plant, rx = plants(True)
    node, latch = SecOC(WIRE, SECRET), CommandLatch(len(plant.ids))
    fid, flags, dlc, data = genuine = _command(node, 1, 70_007, 48.5, 1)
    rx.queued = [
        (fid, flags, dlc, bytes([*data[:-1], data[-1] ^ 1])),  # a MAC bit
        (fid, FLAG_EXTENDED, dlc, data),
        (fid, flags, 7, data[:7]),
        genuine,
        genuine,  # the same frame again: a replay
    ]
    latch.open(70_007, 0.0)
    plant.drain(0.0, latch)
    applied = latch.close()
    assert applied[0] == (pytest.approx(48.5, abs=1e-3), True) and applied[1:] == [None] * 3
    refused = plant.refused()
    assert refused["bad_mac"] == {"DG1_Command": 1} and refused["replayed"] == {"DG1_Command": 1}
    assert refused["unknown_id"] == 1 and refused["wrong_length"] == {"DG1_Command": 1}
    assert latch.counts["on_time"] == 1


def test_the_plant_sends_the_frames_it_sent_as_messages(plants):
    """On a bus without ``send_records`` the frames go out as the python-can messages
    ``SecOC.protect`` makes, in order; on the loopback transport ``send_records`` takes them."""
    plant, _ = plants(True)
    bus = Sink()
    plant._send_hil = frame_sender(bus)
    reference = SecOC(WIRE, SECRET)
    plant.send_tick(3)
    V, I = plant.record.trace._blocks["V_V"][0], plant.record.trace._blocks["I_t_A"][0]
    want = reference.protect("PlantSync", {"Tick": 3, "Mode": 0, "Running": 1}, 3)
    for k, dg in enumerate(plant.ids):
        signals = {"Voltage": float(V[k]), "Current": float(I[k]), "Tick": 3}
        want += reference.protect(f"DG{dg}_Measurement", signals, 3)
    assert bus.sent == [record_of(m) for m in want]
    loopback = Sink()
    loopback.send_records = loopback.sent.extend  # type: ignore[attr-defined]
    frame_sender(loopback)([(0x80, b"\x01")])
    assert loopback.sent[-1] == (0x80, b"\x01") and isinstance(want[0], can.Message)
