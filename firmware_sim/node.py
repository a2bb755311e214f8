"""One DG controller node as firmware: the node's logic on its HAL ports, run by a driver.

:class:`Node` binds :class:`~dcmg.firmware_sim.logic.NodeLogic` (state machine, gains,
control law, what to send) to the two buses, the clock and the parameter store: it decodes
frames into the logic's inputs, sends what the logic puts out, programs the acceptance
filters and serves UDS diagnostics. When a tick runs is the driver's business
(:mod:`dcmg.firmware_sim.drivers`): in lockstep the arrival of this node's measurement
frame, in real time an absolute-deadline timer phase-locked to the measurements.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

import can

from dcmg.contract.bus import BusPort, Receiver, Record, accept_only, message_of, record_of
from dcmg.contract.faults import Fault
from dcmg.contract.gainfile import GainSet
from dcmg.contract.secoc import AuthCounters, SecOC
from dcmg.contract.states import NodeState
from dcmg.contract.uds import node_key
from dcmg.contract.wire import Frame, Wire
from dcmg.firmware_sim.control_law import LawOutput, LawParams, LawState
from dcmg.firmware_sim.diagnostics import Activation, DiagServer, NodeHooks
from dcmg.firmware_sim.drivers import Driver, LockstepDriver, RealtimeDriver
from dcmg.firmware_sim.gain_store import GainBank, check_blob
from dcmg.firmware_sim.hal import Clock, ParameterStore
from dcmg.firmware_sim.inputs import Received
from dcmg.firmware_sim.logic import NodeCounters, NodeLogic, Telemetry, WireLimits
from dcmg.firmware_sim.probation import Probation
from dcmg.firmware_sim.security_access import SecurityAccess

__all__ = ["Node", "NodeConfig", "NodeCounters", "wire_limits"]

TICK_WINDOW = 1000
"""How many ticks ahead of the node's time an authentic PlantSync may be (the plant's tick
never jumps; a node that starts late takes its first PlantSync whatever its tick)."""
_SENT_KINDS = ("Command", "Consensus", "Status")
"""The per-DG messages a node sends (their codecs and sealers are made at boot)."""
_WAITING = Frame(name="", signals={}, timestamp=0.0)
"""Stands for a frame held until its authenticator arrives: neither used nor refused."""


@dataclass(frozen=True)
class NodeConfig:
    """How this node process runs; everything about the control loop is in the gain file."""

    node_id: int
    mode: Literal["lockstep", "realtime"] = "lockstep"
    secret: bytes | None = None
    """The installation secret (:mod:`dcmg.contract.secrets`) the node's keys derive from;
    None disables the diagnostic server (no key, no gain download) and runs the node's frames
    unauthenticated (the CLI allows that only with --insecure)."""
    trust: bytes | None = None
    """The designer's raw Ed25519 public key: gain sets it did not sign are refused, stored
    or downloaded (None: the checksum alone is checked)."""
    confirm_after_s: float = 2.0
    """A gain set activated over a running one is confirmed after this many seconds' worth
    of ticks Running without a gain fault, and reverted to the previous set if one occurs
    first [s]."""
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
        # clipped to the DBC's range and rounded to its resolution (half to even, as the
        # codec), so this node's own snapshot equals what its neighbours decode
        return float(round(min(max(y_pu, pu.minimum), pu.maximum) / pu.scale) * pu.scale)

    return WireLimits(
        period_s=wire.message(wire.dg_message("Measurement", node_id)).cycle_time / 1000,
        status_period_s=wire.message(wire.dg_message("Status", node_id)).cycle_time / 1000,
        command_min_V=command.minimum,
        command_max_V=command.maximum,
        pu_on_wire=pu_on_wire,
    )


def _sender(bus: BusPort) -> Callable[[int, bytes], None]:
    """How to send a standard data frame given by its id and payload on ``bus``: the
    loopback transport's ``send_record`` (no ``can.Message`` built), else python-can's send."""
    send_record = getattr(bus, "send_record", None)
    if send_record is not None:
        return send_record
    return lambda fid, data: bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def _tally(rejects: AuthCounters) -> tuple[int, int, int, int]:
    """(bad MAC, replayed, implausible, unpaired) frames refused so far."""
    return (
        rejects.bad_mac.total(),
        rejects.replayed.total(),
        rejects.implausible.total(),
        rejects.unpaired.total(),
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
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        """``wall``: the monotonic wall clock [s] of the UDS timers (S3, the delay timer),
        which the plant's tick must not move."""
        me = config.node_id
        self.config, self.wire, self.hil, self.net = config, wire, hil_bus, net_bus
        self.clock, self.store = clock, store
        self._receive = Receiver([hil_bus] if hil_bus is net_bus else [hil_bus, net_bus])
        self.bank = GainBank(store)
        self.probation = Probation(config.confirm_after_s)
        self.boot_note = ""
        self.logic = NodeLogic(me, wire_limits(wire, me), telemetry)
        self.secoc = SecOC(wire, config.secret)
        self._refusals_seen = _tally(self.secoc.rejects)
        self._sync_id = wire.frame_id("PlantSync")
        self._plant_status_auth_id = wire.frame_id("PlantStatusAuth")
        self._meas_id = wire.frame_id(wire.dg_message("Measurement", me))
        self._diag_id = wire.frame_id(wire.dg_message("DiagRequest", me))
        self._consensus_sender = {
            wire.frame_id(wire.dg_message("Consensus", j)): j for j in range(1, wire.max_nodes() + 1)
        }
        """Frame id → the node that sends it, built once from the DBC."""
        self._send = {"hil": _sender(hil_bus), "net": _sender(net_bus)}
        self._fast = self._fast_paths()
        """Frame id → its handler, for the frames of every tick and round (the measurement,
        PlantSync, the neighbours' consensus frames)."""
        self.diag: DiagServer | None = None
        self._diag_busy = False
        """A diagnostic request was fed and the server has not been idle since (only feeding
        a frame starts a transfer: an idle server needs no look every poll)."""
        if config.secret is not None:
            self.diag = DiagServer(
                node_id=me,
                request_id=self._diag_id,
                response_id=wire.frame_id(wire.dg_message("DiagResponse", me)),
                bus=net_bus,
                security=SecurityAccess(node_key(config.secret, me), store.sibling("uds"), wall),
                hooks=NodeHooks(
                    activate=self.activate,
                    confirm=self.confirm,
                    active=lambda: self.logic.gains,
                    pending=lambda: self.probation.active,
                    reset=self.reset,
                    trust=config.trust,
                ),
                wall=wall,
            )
        self.driver: Driver = (
            LockstepDriver(self, config.consensus_wait_s)
            if config.mode == "lockstep"
            else RealtimeDriver(self)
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
        driver_counters = getattr(self.driver, "counters", None)
        return {
            "node_id": logic.node_id,
            "state": logic.state.name,
            "faults": [f.name for f in Fault if f and logic.faults & f],
            "counters": {
                **{f.name: getattr(logic.counters, f.name) for f in fields(logic.counters)},
                **{
                    f.name: getattr(driver_counters, f.name)
                    for f in (fields(driver_counters) if driver_counters else ())
                },
            },
            "authenticated": self.secoc.authenticated,
            "refused_frames": {**self.secoc.rejects.by_message(), **self.wire.rejects.by_reason()},
            "gain_version": logic.gains.version if logic.gains else 0,
            "gain_bank": {"on_probation": self.probation.active, "reverts": self.bank.reverts},
            "uds": self._uds_report(),
        }

    def _uds_report(self) -> dict:
        d = self.diag
        if d is None:
            return {"enabled": False}
        return {
            "enabled": True,
            "refused": d.refused,
            "wrong_keys": d.wrong_keys,
            "s3_timeouts": d.s3_timeouts,
            "tester_present": d.tester_present,
        }

    # --- boot and gains ----------------------------------------------------------------------
    def boot(self) -> None:
        """Load the gain set from the bank (the previous set if the active one was never
        confirmed) and enter WaitingForGains or Ready."""
        result, self.boot_note = self.bank.boot(self.config.node_id, self.config.trust)
        self.logic.load(result, self.clock.now())
        self._configure_acceptance()
        self._prepare_codecs()
        self._flush()

    def _prepare_codecs(self) -> None:
        """Generate the codecs of every frame this node reads or sends, and the sealers of
        those it sends, now, at boot, not at its first frame (a real-time node's first
        consensus tick waited ≈ 1 ms for them)."""
        w, ids = self.wire, self.accepted_ids()
        sent = [w.dg_message(kind, self.config.node_id) for kind in _SENT_KINDS]
        fids = [w.frame_id(name) for name in sent]
        auths = [self.secoc.auth_of[f] for f in fids if f in self.secoc.auth_of]
        w.prepare([*ids["hil"], *ids["net"], *fids, *auths])
        self.secoc.prepare(sent)

    def activate(self, request: Activation) -> str:
        """Take a verified gain set (from the diagnostic server): refuse while running unless
        a hot swap is asked for, which is bumpless; store the blob atomically first, so a
        crash leaves the old or the new set. A set that replaces a good one is on probation
        (:meth:`check_probation`). Returns the refusal, "" when activated."""
        refusal = self.logic.activation_refusal(request.gains, request.hot_swap)
        if refusal:
            return refusal
        on_probation = self.logic.gains is not None
        self.bank.stage(request.blob, on_probation)
        if on_probation:
            self.probation.start()
        else:
            self.probation.end()
        self._take(request.gains)
        return ""

    def confirm(self) -> str:
        """Confirm the set on probation now (UDS routine FF01); the refusal, or ""."""
        if not self.probation.active:
            return "no gain set on probation"
        self.bank.confirm()
        self.probation.end()
        return ""

    def reset(self) -> str:
        """UDS hard reset: reload the gain set from the bank as at power-on (a set still on
        probation is reverted); refused while the converter runs. The refusal, or ""."""
        if self.logic.state == NodeState.RUNNING:
            return "converter running: reset refused"
        self.probation.end()
        self.boot()
        return ""

    def check_probation(self) -> None:
        """After a tick: confirm the set on probation once it has run long enough without a
        gain fault, or go back to the previous set when one occurs."""
        verdict = self.probation.step(self.logic.state, self.logic.faults, self.logic.period_s)
        if verdict == "confirm":
            self.bank.confirm()
        elif verdict == "revert":
            self._revert()

    def _revert(self) -> None:
        failed = self.logic.gains.version if self.logic.gains else 0
        previous = check_blob(self.bank.revert(), self.config.node_id, self.config.trust)
        self.probation.end()
        if previous.gains is None:
            self.logic.load(previous, self.clock.now())
            return
        self._take(previous.gains)
        self.logic.gain_refusal = f"gain set version {failed} faulted on probation: reverted"

    def _take(self, gains: GainSet) -> None:
        self.logic.activate(gains, self.clock.now())
        self._configure_acceptance()
        self._flush()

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
        """Handle one received python-can frame (any bus)."""
        self.on_record(record_of(raw))

    def on_record(self, record: Record) -> None:
        """Handle one received frame (any bus), as a record (:data:`~dcmg.contract.bus.Record`)."""
        fid = record[0]
        if self.diag is not None and fid == self._diag_id:
            self.diag.feed(message_of(record))
            self._diag_busy = True
            return
        fast = self._fast.get(fid)
        if fast is not None:
            fast(record)
            return
        decoded = self.wire.decode_record(record)
        frame = self._authentic(record, decoded) if decoded is not None else None
        if frame is None:
            if decoded is None:
                self.logic.counters.wire_refused += 1
            if fid == self._meas_id:
                self.logic.on_rejected(Fault.MEAS_REJECTED, self.clock.now())
            elif self._consensus_sender.get(fid) in self.logic.listen_ids:
                self.logic.on_rejected(Fault.NEIGHBOUR_REJECTED, self.clock.now())
            return
        self._on_frame(fid, frame)

    def _authentic(self, record: Record, frame: Frame) -> Frame | None:
        """``frame`` if its MAC and freshness hold (with its full tick or round), else None
        (counted). A status frame waits for its authenticator: None, but not refused."""
        fid = record[0]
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
        rejects = self.secoc.rejects
        before = rejects.refused
        checked = self.secoc.verify_data(fid, record[3], frame, reference, window)
        if rejects.refused == before:
            return _WAITING if checked is None else checked
        self._count_refusals()
        return checked

    def _fast_paths(self) -> dict[int, Callable[[Record], None]]:
        """The handlers of the measurement, PlantSync and other nodes' consensus frames, which
        decode into a tuple and authenticate without a ``Frame`` (:meth:`Wire.decoder`,
        :meth:`SecOC.checker`: the same checks and counts as :meth:`on_record`'s general
        path), for the DBC's layouts that have them: compiled codecs and their own MAC."""
        w, out = self.wire, {}
        meas, sync = self.secoc.carries_own_mac(self._meas_id), self.secoc.carries_own_mac(self._sync_id)
        if meas is not None and self._meas_id in w.codecs:
            names = w.codecs[self._meas_id].names
            self._meas_at = (w.decoder(self._meas_id), self.secoc.checker(meas))
            self._meas_at += (names.index("Voltage"), names.index("Current"))
            out[self._meas_id] = self._measurement_record
        if sync is not None and self._sync_id in w.codecs:
            names = w.codecs[self._sync_id].names
            self._sync_at = (w.decoder(self._sync_id), self.secoc.checker(sync))
            self._sync_at += (names.index("Tick"), names.index("Running"))
            out[self._sync_id] = self._sync_record
        self._consensus_at = {}
        for fid, sender in self._consensus_sender.items():
            lay = self.secoc.carries_own_mac(fid)
            if sender == self.config.node_id or lay is None or fid not in w.codecs:
                continue
            at = w.codecs[fid].names.index("PerUnitCurrent")
            self._consensus_at[fid] = (w.decoder(fid), self.secoc.checker(lay), at, sender)
            out[fid] = self._consensus_record
        return out

    def _measurement_record(self, record: Record) -> None:
        """This node's measurement: checked, authenticated against the plant's tick, ticked on."""
        decode, check, at_V, at_I = self._meas_at
        values = decode(record)
        fv = None if values is None else check(record[3], self.logic.plant_tick.reference, None)
        if fv is None:
            if values is None:
                self.logic.counters.wire_refused += 1
            else:
                self._count_refusals()
            self.logic.on_rejected(Fault.MEAS_REJECTED, self.clock.now())
            return
        self._on_measurement(values[at_V], values[at_I], fv)  # type: ignore[index]

    def _sync_record(self, record: Record) -> None:
        """PlantSync: checked, authenticated within the tick window (the first one sets the time)."""
        decode, check, at_tick, at_running = self._sync_at
        values = decode(record)
        if values is None:
            self.logic.counters.wire_refused += 1
            return
        ticks = self.logic.plant_tick
        reference = ticks.reference
        known = reference > 0
        if check(record[3], reference if known else None, TICK_WINDOW if known else None) is None:
            self._count_refusals()
            return
        ticks.sync(int(values[at_tick]))
        self.logic.on_plant_sync(bool(values[at_running]))

    def _consensus_record(self, record: Record) -> None:
        """A neighbour's consensus frame: checked, authenticated against the current round."""
        decode, check, at_value, sender = self._consensus_at[record[0]]
        values = decode(record)
        fv = None if values is None else check(record[3], self.logic.current_round(), None)
        if fv is None:
            if values is None:
                self.logic.counters.wire_refused += 1
            else:
                self._count_refusals()
            if sender in self.logic.listen_ids:
                self.logic.on_rejected(Fault.NEIGHBOUR_REJECTED, self.clock.now())
            return
        self.logic.on_consensus(sender, values[at_value], fv, self.clock.now())  # type: ignore[index]

    def _count_refusals(self) -> None:
        """Carry what authentication refused since the last call into the node's counters."""
        now, seen = _tally(self.secoc.rejects), self._refusals_seen
        counters = self.logic.counters
        counters.mac_refused += now[0] + now[3] - seen[0] - seen[3]
        counters.replay_refused += now[1] - seen[1]
        counters.tick_refused += now[2] - seen[2]
        self._refusals_seen = now

    def _on_frame(self, fid: int, frame: Frame) -> None:
        sender = self._consensus_sender.get(fid)
        now = self.clock.now()
        if frame is _WAITING:
            return
        if fid == self._meas_id:
            assert frame.freshness is not None
            self._on_measurement(frame.signals["Voltage"], frame.signals["Current"], frame.freshness)
        elif sender is not None:
            assert frame.freshness is not None
            self.logic.on_consensus(sender, frame.signals["PerUnitCurrent"], frame.freshness, now)
        elif frame.name == "PlantStatus":
            self.logic.on_plant_status(int(frame.signals["GridHash"]), now)
        elif frame.name == "PlantSync":
            self.logic.plant_tick.sync(int(frame.signals["Tick"]))
            self.logic.on_plant_sync(bool(frame.signals["Running"]))

    def _on_measurement(self, V_V: float, I_A: float, tick: int) -> None:
        """An authentic measurement of the plant's tick ``tick`` (full value): voltage [V],
        current [A]."""
        self.clock.follow_tick(self.logic.plant_tick.update(tick), self.logic.period_s)
        self.logic.on_measurement(V_V, I_A, tick, self.clock.now())
        self.driver.on_measurement()

    def poll(self, timeout: float) -> int:
        """Receive and handle every frame available within ``timeout`` seconds; returns the
        number handled. Reads both buses (once if they are the same object). A driver that
        :meth:`~dcmg.firmware_sim.drivers.Driver.answers_first` gets this node's PlantSync
        and measurements first (in their order: PlantSync carries the full tick a
        measurement's freshness is checked against) and ticks before the other frames are
        handled (consensus, status, diagnostics: in real time they had delayed the command
        by tens of µs each)."""
        driver = self.driver
        records = self._receive.records(driver.poll_timeout(timeout), driver.wakes_on_hil_only())
        answer_at = -1
        if len(records) > 1 and driver.answers_first():
            first = (self._meas_id, self._sync_id)  # PlantSync with them: its full tick comes first
            mine = [r for r in records if r[0] in first]
            records = mine + [r for r in records if r[0] not in first]
            answer_at = max((k for k, r in enumerate(mine) if r[0] == self._meas_id), default=-1)
        for k, record in enumerate(records):
            self.on_record(record)
            if k == answer_at:
                driver.after_poll()
        driver.after_poll()
        if self.diag is not None:
            if self._diag_busy:
                if not self.diag.idle:
                    self.diag.process()
                self._diag_busy = not self.diag.idle
            self.diag.check_timers()
        return len(records)

    # --- ticks and outputs ---------------------------------------------------------------------
    def run_tick(self, k: int, snapshot: dict[int, Received] | None, status_only: bool = False) -> None:
        """One control tick of the logic now (the driver says which and with what);
        ``status_only`` sends only the status frame (a watchdog tick: no command)."""
        self.logic.tick(self.clock.now(), k, snapshot)
        if self.probation.active:
            self.check_probation()
        if status_only:
            status = self.wire.dg_message("Status", self.config.node_id)
            dropped = [o for o in self.logic.outbox if o.name != status]
            self.logic.outbox[:] = [o for o in self.logic.outbox if o.name == status]
            self.logic.counters.commands_sent -= sum(o.bus == "hil" for o in dropped)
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
            send = self._send[out.bus]
            for fid, data in self.secoc.payloads(out.name, out.signals, out.freshness):
                send(fid, data)
        self.logic.outbox.clear()
