"""An attacker on the buses of a running lockstep microgrid: its own hub clients, no keys.

It follows the run by the plant's PlantSync frames (it reads the tick, it cannot forge
one) and calls its probe on every tick it sees; the probe sends what it likes, unsigned or
with made-up MACs, captured frames included.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
import pytest

from dcmg.contract.bus import accept_only, recv_any
from dcmg.contract.wire import Wire
from dcmg.runtime.launcher import BusSetup, run_microgrid
from dcmg.runtime.run_result import RunResult

DURATION_S = 1.0
ATTACK_TICK = 200
"""The tick from which the probes attack."""
SETTLE_TICKS = 500
"""Regulation is compared with the no-attack run from this many ticks after the attack began."""


@dataclass
class Attacker:
    """Injects a probe's frames into a running microgrid from a thread of the test process."""

    probe: Callable[[Attacker, int], None]
    capture_ids: tuple[int, ...] = ()
    wire: Wire = field(default_factory=Wire)
    captured: list[can.Message] = field(default_factory=list)
    sent: int = 0
    hil: can.BusABC | None = None
    net: can.BusABC | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def on_buses(self, buses: BusSetup) -> None:
        """The launcher's hook: the buses are up, the nodes not started yet."""
        self.hil = can.Bus(interface=buses.interface, channel=buses.hil_channel)
        self.net = can.Bus(interface=buses.interface, channel=buses.can_channel)
        accept_only(self.hil, [self.wire.frame_id("PlantSync")])
        accept_only(self.net, list(self.capture_ids) or [0x7FF])
        self._thread = threading.Thread(target=self._run, name="attacker", daemon=True)
        self._thread.start()

    def send(self, bus: can.BusABC | None, msg: can.Message) -> None:
        assert bus is not None
        bus.send(msg)
        self.sent += 1

    def send_raw(self, bus: can.BusABC | None, frame_id: int, data: bytes) -> None:
        self.send(bus, can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def _run(self) -> None:
        assert self.hil is not None and self.net is not None
        sync = self.wire.frame_id("PlantSync")
        while not self._stop.is_set():
            try:
                got = recv_any([self.hil, self.net], 0.05)
            except can.CanOperationError:  # the hub closed: the run is over
                return
            for msg in got:
                if msg.arbitration_id == sync:
                    self.probe(self, int.from_bytes(msg.data[:4], "little"))
                else:
                    self.captured.append(msg)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        for bus in (self.hil, self.net):
            if bus is not None:
                bus.shutdown()


def run_with(gains_dir: Path, run_dir: Path, *attackers: Attacker) -> RunResult:
    """One lockstep run of the paper scenario, with ``attackers`` on its buses (each its own
    hub clients, thread and count of frames sent)."""

    def on_buses(buses: BusSetup) -> None:
        for attacker in attackers:
            attacker.on_buses(buses)

    try:
        return run_microgrid(
            grid_spec=None,
            gains_dir=gains_dir,
            scenario="builtin:paper_10s",
            run_dir=run_dir,
            duration_s=DURATION_S,
            on_buses=on_buses if attackers else None,
        )
    finally:
        for attacker in attackers:
            attacker.close()


@pytest.fixture(scope="session")
def attack_gains(default_gains_dir):
    """The session's `dcmg design` of the default grid (tests/conftest.py), read only."""
    return default_gains_dir


@pytest.fixture(scope="session")
def baseline(attack_gains, tmp_path_factory) -> RunResult:
    """The no-attack run every probe is compared with."""
    return run_with(attack_gains, tmp_path_factory.mktemp("baseline"))


def sharing_spread(run: RunResult) -> float:
    """(max − min) / mean of the DGs' per-unit currents over the last 0.1 s."""
    rated = np.array(run.grid.rated_current_A())
    pu = run.traces.I_t_A[-100:].mean(axis=0) / rated
    return float((pu.max() - pu.min()) / pu.mean())


def assert_survived(run: RunResult, baseline: RunResult) -> None:
    """No process died, nothing was lost from can.log, regulation held."""
    assert [n.node_id for n in run.nodes] == [1, 2, 3, 4]  # every node reported at its exit
    assert run.plant.ticks == baseline.plant.ticks and run.plant.missed_commands == 0
    assert all(n.state == "STOPPED" for n in run.nodes)
    assert run.hub is not None and all(h.dropped == 0 for h in run.hub)
    assert {h.label: h.frames for h in run.hub} == {b.label: b.frames_in_log for b in run.buses}
    settled = ATTACK_TICK + SETTLE_TICKS
    dv = np.abs(run.traces.V_V[settled:] - baseline.traces.V_V[settled:]).max()
    assert dv <= 0.05, f"voltages {dv:.3f} V from the no-attack run"
    assert sharing_spread(run) < 0.01
