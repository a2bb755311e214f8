"""One DG controller node as firmware: the node's logic on its HAL ports, run by a driver.

:class:`Node` binds :class:`~dcmg.firmware_sim.logic.NodeLogic` (state machine, gains,
control law, what to send) to the two buses, the clock and the parameter store: it decodes
frames into the logic's inputs, sends what the logic puts out, programs the acceptance
filters and serves UDS diagnostics. When a tick runs is the driver's business
(:mod:`dcmg.firmware_sim.drivers`): in lockstep the arrival of this node's measurement
frame, in real time an absolute-deadline timer phase-locked to the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import can
import numpy as np

from dcmg.contract.bus import BusPort, accept_only, recv_any
from dcmg.contract.faults import Fault
from dcmg.contract.gainfile import GainSet
from dcmg.contract.secoc import SecOC
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Frame, Wire
from dcmg.firmware_sim.control_law import LawOutput, LawParams, LawState, warm_up
from dcmg.firmware_sim.diagnostics import Activation, DiagServer
from dcmg.firmware_sim.drivers import Driver, LockstepDriver, RealtimeDriver
from dcmg.firmware_sim.gain_store import load_gains
from dcmg.firmware_sim.hal import Clock, ParameterStore
from dcmg.firmware_sim.inputs import Received
from dcmg.firmware_sim.logic import NodeCounters, NodeLogic, Telemetry, WireLimits

__all__ = ["Node", "NodeConfig", "NodeCounters", "wire_limits"]

TICK_WINDOW = 1000
"""How many ticks ahead of the node's time an authentic PlantSync may be (the plant's tick
never jumps; a node that starts late takes its first PlantSync whatever its tick)."""
_WAITING = Frame(name="", signals={}, timestamp=0.0)
"""Stands for a frame held until its authenticator arrives: neither used nor refused."""


@dataclass(frozen=True)
class NodeConfig:
    """How this node process runs; everything about the control loop is in the gain file."""

    node_id: int
    mode: Literal["lockstep", "realtime"] = "lockstep"
    uds_secret: bytes | None = None
    """Deployment secret for UDS security access; None disables the diagnostic server."""
    secret: bytes | None = None
    """The installation secret (:mod:`dcmg.contract.secrets`) the node's keys derive from;
    None runs the node's frames unauthenticated (the CLI allows that only with --insecure)."""
    sync_offset: float = 0.25
    """Real time: ticks run this share of a period after the latest measurement frame
    arrived — the node's timer is phase-locked to the plant's sampling, as a CANopen SYNC
    would do, so a command reaches the plant within the period it belongs to."""
    consensus_wait_s: float = 0.5
    """Lockstep: how long (wall clock) a consensus tick waits for the neighbour values of
    the previous consensus round before it runs without the missing ones."""
    acceptance_filters: bool = True
    """Program the buses' acceptance filters (SocketCAN kernel filters, the loopback hub's,
    an adapter's hardware filters) to the frames this node uses, as CAN firmware does:
    the node is not woken for other nodes' traffic."""


def wire_limits(wire: Wire, node_id: int) -> WireLimits:
    """What the DBC tells a node before it has gains: cycle times, the command range, the
    consensus signal's resolution."""
    command = wire.message(wire.dg_message("Command", node_id)).get_signal_by_name("Command")
    pu = wire.message(wire.dg_message("Consensus", node_id)).get_signal_by_name("PerUnitCurrent")

    def pu_on_wire(y_pu: float) -> float:
        # clipped to the DBC's range and rounded to its resolution, so this node's own
        # snapshot equals what its neighbours decode
        return float(np.rint(min(max(y_pu, pu.minimum), pu.maximum) / pu.scale) * pu.scale)

    return WireLimits(
        period_s=wire.message(wire.dg_message("Measurement", node_id)).cycle_time / 1000,
        status_period_s=wire.message(wire.dg_message("Status", node_id)).cycle_time / 1000,
        command_min_V=command.minimum,
        command_max_V=command.maximum,
        pu_on_wire=pu_on_wire,
    )


class Node:
    """A DG controller node. All I/O goes through the injected HAL ports."""

    def __init__(
        self,
        config: NodeConfig,
        wire: Wire,
        hil_bus: BusPort,
        net_bus: BusPort,
        clock: Clock,
        store: ParameterStore,
        telemetry: Telemetry | None = None,
    ) -> None:
        me = config.node_id
        self.config, self.wire, self.hil, self.net = config, wire, hil_bus, net_bus
        self.clock, self.store = clock, store
        self.logic = NodeLogic(me, wire_limits(wire, me), telemetry)
        self.secoc = SecOC(wire, config.secret)
        self._sync_id = wire.frame_id("PlantSync")
        self._plant_status_auth_id = wire.frame_id("PlantStatusAuth")
        self._meas_id = wire.frame_id(wire.dg_message("Measurement", me))
        self._diag_id = wire.frame_id(wire.dg_message("DiagRequest", me))
        self._consensus_sender = {
            wire.frame_id(wire.dg_message("Consensus", j)): j for j in range(1, wire.max_nodes() + 1)
        }
        """Frame id → the node that sends it, built once from the DBC."""
        self.diag: DiagServer | None = None
        if config.uds_secret is not None:
            self.diag = DiagServer(
                node_id=me,
                request_id=self._diag_id,
                response_id=wire.frame_id(wire.dg_message("DiagResponse", me)),
                bus=net_bus,
                clock=clock,
                secret=lambda: config.uds_secret,
                activate=self.activate,
                active=lambda: self.logic.gains,
            )
        self.driver: Driver = (
            LockstepDriver(self, config.consensus_wait_s)
            if config.mode == "lockstep"
            else RealtimeDriver(self, config.sync_offset)
        )

    # --- what a supervisor or a test may read ----------------------------------------------
    @property
    def state(self) -> NodeState:
        return self.logic.state

    @property
    def faults(self) -> Fault:
        return self.logic.faults

    @property
    def gains(self) -> GainSet | None:
        return self.logic.gains

    @property
    def params(self) -> LawParams | None:
        return self.logic.params

    @property
    def gain_refusal(self) -> str:
        return self.logic.gain_refusal

    @property
    def law_state(self) -> LawState:
        return self.logic.law_state

    @property
    def output(self) -> LawOutput | None:
        return self.logic.output

    @property
    def counters(self) -> NodeCounters:
        return self.logic.counters

    @property
    def period_s(self) -> float:
        return self.logic.period_s

    def report(self) -> dict:
        """The node's final account, as the launcher reads it (JSON-ready)."""
        logic = self.logic
        return {
            "node_id": logic.node_id,
            "state": logic.state.name,
            "faults": [f.name for f in Fault if f and logic.faults & f],
            "counters": {f.name: getattr(logic.counters, f.name) for f in fields(logic.counters)},
            "authenticated": self.secoc.authenticated,
            "refused_frames": {**self.secoc.rejects.by_message(), **self.wire.rejects.by_reason()},
            "gain_version": logic.gains.version if logic.gains else 0,
        }

    # --- boot and gains ----------------------------------------------------------------------
    def boot(self) -> None:
        """Load the gain set from the parameter store and enter WaitingForGains or Ready."""
        warm_up()
        self.logic.load(load_gains(self.store, self.config.node_id), self.clock.now())
        self._configure_acceptance()
        self._flush()

    def activate(self, request: Activation) -> str:
        """Take a verified gain set (from the diagnostic server): refuse while running unless
        a hot swap is asked for, which is bumpless; store the blob atomically first, so a
        crash leaves the old or the new set. Returns the refusal, "" when activated."""
        refusal = self.logic.activation_refusal(request.gains, request.hot_swap)
        if refusal:
            return refusal
        self.store.write(request.blob)
        self.logic.activate(request.gains, self.clock.now())
        self._configure_acceptance()
        self._flush()
        return ""

    def accepted_ids(self) -> dict[str, list[int]]:
        """Frame IDs this node reads, per bus ("hil", "net"): its measurement and PlantSync;
        PlantStatus, its diagnostic requests and its in-neighbours' consensus frames."""
        w, me = self.wire, self.config.node_id
        hil = [self._meas_id, self._sync_id]
        net = [w.frame_id("PlantStatus"), self._plant_status_auth_id, self._diag_id]
        net += [w.frame_id(w.dg_message("Consensus", j)) for j in self.logic.listen_ids if j != me]
        return {"hil": hil, "net": net}

    def _configure_acceptance(self) -> None:
        if not self.config.acceptance_filters:
            return
        ids = self.accepted_ids()
        if self.hil is self.net:
            accept_only(self.hil, ids["hil"] + ids["net"])
        else:
            accept_only(self.hil, ids["hil"])
            accept_only(self.net, ids["net"])

    # --- inputs ----------------------------------------------------------------------------
    def on_raw(self, raw: can.Message) -> None:
        """Handle one received frame (any bus)."""
        fid = raw.arbitration_id
        if self.diag is not None and fid == self._diag_id:
            self.diag.feed(raw)
            return
        decoded = self.wire.decode(raw)
        frame = self._authentic(raw, decoded) if decoded is not None else None
        if frame is None:
            if decoded is None:
                self.logic.counters.wire_refused += 1
            if fid == self._meas_id:
                self.logic.on_rejected(Fault.MEAS_REJECTED, self.clock.now())
            elif self._consensus_sender.get(fid) in self.logic.listen_ids:
                self.logic.on_rejected(Fault.NEIGHBOUR_REJECTED, self.clock.now())
            return
        self._on_frame(fid, frame)

    def _authentic(self, raw: can.Message, frame: Frame) -> Frame | None:
        """``frame`` if its MAC and freshness hold (with its full tick or round), else None
        (counted). A status frame waits for its authenticator: None, but not refused."""
        fid = raw.arbitration_id
        ticks = self.logic.plant_tick
        window = None
        if fid == self._meas_id:
            reference = ticks.reference
        elif fid in self._consensus_sender:
            reference = self.logic.current_round()
        elif fid == self._sync_id and ticks.reference > 0:  # the first one sets the time
            reference, window = ticks.reference, TICK_WINDOW
        else:
            reference = None
        before = self.secoc.rejects.as_dict()
        checked = self.secoc.verify(raw, frame, reference, window)
        after = self.secoc.rejects.as_dict()
        self.logic.counters.mac_refused += (
            after["bad_mac"] + after["unpaired"] - before["bad_mac"] - before["unpaired"]
        )
        self.logic.counters.replay_refused += after["replayed"] - before["replayed"]
        self.logic.counters.tick_refused += after["implausible"] - before["implausible"]
        if checked is None and before == after:
            return _WAITING
        return checked

    def _on_frame(self, fid: int, frame: Frame) -> None:
        sender = self._consensus_sender.get(fid)
        now = self.clock.now()
        if frame is _WAITING:
            return
        if fid == self._meas_id:
            self._on_measurement(frame)
        elif sender is not None:
            assert frame.freshness is not None
            self.logic.on_consensus(sender, frame.signals["PerUnitCurrent"], frame.freshness, now)
        elif frame.name == "PlantStatus":
            self.logic.on_plant_status(int(frame.signals["GridHash"]), now)
        elif frame.name == "PlantSync":
            self.logic.plant_tick.sync(int(frame.signals["Tick"]))
            self.logic.on_plant_sync(bool(frame.signals["Running"]))

    def _on_measurement(self, frame: Frame) -> None:
        assert frame.freshness is not None
        tick = frame.freshness
        self.clock.follow_tick(self.logic.plant_tick.update(tick), self.logic.period_s)
        s = frame.signals
        self.logic.on_measurement(s["Voltage"], s["Current"], tick, self.clock.now())
        self.driver.on_measurement()

    def poll(self, timeout: float) -> int:
        """Receive and handle every frame available within ``timeout`` seconds; returns the
        number handled. Reads both buses (once if they are the same object)."""
        buses = [self.hil] if self.hil is self.net else [self.hil, self.net]
        handled = 0
        for raw in recv_any(buses, self.driver.poll_timeout(timeout)):
            self.on_raw(raw)
            handled += 1
        self.driver.after_poll()
        if self.diag is not None and not self.diag.idle:
            self.diag.process()
        return handled

    # --- ticks and outputs ---------------------------------------------------------------------
    def run_tick(self, k: int, snapshot: dict[int, Received] | None) -> None:
        """One control tick of the logic now (the driver says which and with what)."""
        self.logic.tick(self.clock.now(), k, snapshot)
        self._flush()

    def control_tick(self) -> None:
        """Run one control tick now, as the driver would."""
        self.driver.tick()

    def serve(self) -> None:
        """One turn of the node's main loop (the driver's: a poll, or one timer period)."""
        self.driver.serve()

    def heartbeat(self) -> None:
        """Publish the status frame now (the process calls this while idle, before the
        first tick, so supervisors see the node before the plant starts)."""
        self.logic.publish_status(self.clock.now())
        self._flush()

    def stop(self) -> None:
        """Enter Stopped and say so on the bus (called on SIGTERM/SIGINT)."""
        self.logic.stop(self.clock.now())
        self._flush()

    def _flush(self) -> None:
        """Send what the logic put out, in its order."""
        for out in self.logic.outbox:
            bus = self.hil if out.bus == "hil" else self.net
            for msg in self.secoc.protect(out.name, out.signals, out.freshness):
                bus.send(msg)
        self.logic.outbox.clear()
