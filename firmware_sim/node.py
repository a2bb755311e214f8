"""One DG controller node as firmware: tick order, state machine, gain store, CAN I/O.

Every control tick runs in a fixed order:

1. consensus inputs — in lockstep, a consensus tick uses the values every neighbour (and
   this node) published at the *previous* consensus round, identified by the frame's Seq
   (the round number mod 256); the tick waits for them (``consensus_wait_s``), because the
   consensus bus and the HIL bus are not ordered with each other. So every node works on
   the same snapshot one consensus period old, whatever the arrival order — deterministic,
   and the reference simulation's semantics. In real time the latest values are used and
   those older than ``stale_consensus_periods`` consensus periods are dropped (flag
   NeighbourStale);
2. safety checks and watchdog — measurement age, gain and grid identity;
3. state machine;
4. control law (:func:`dcmg.firmware_sim.control_law.step`) or the safe command;
5. command limits (inside the law);
6. publish — the consensus frame *before* the command frame (the ordering rule that makes
   lockstep runs deterministic), then the command, then the heartbeat when due.

In lockstep the tick is the arrival of this node's measurement frame and time is the
tick count; in real time the node keeps its own absolute-deadline timer and uses the
latest measurement with its age.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import can
import numpy as np

from dcmg.contract.bus import BusPort, accept_only, recv_any
from dcmg.contract.faults import FAULT_INFO, Fault
from dcmg.contract.gainfile import GainSet, short_checksum
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Frame, Wire
from dcmg.firmware_sim.control_law import LawOutput, LawParams, LawState, safe_command, step, warm_up
from dcmg.firmware_sim.diagnostics import Activation, DiagServer
from dcmg.firmware_sim.gain_store import grid_matches, load_gains
from dcmg.firmware_sim.hal import Clock, ParameterStore
from dcmg.firmware_sim.state_machine import next_state

Telemetry = Callable[[int, dict], None]


@dataclass(frozen=True)
class NodeConfig:
    node_id: int
    mode: Literal["lockstep", "realtime"] = "lockstep"
    stale_consensus_periods: int = 3
    """A neighbour value older than this many consensus periods is stale."""
    meas_timeout_periods: int = 5
    """Real time: no measurement for this many control periods is a fatal fault."""
    status_period_s: float = 0.1
    default_period_s: float = 1e-3
    """Control period used before a gain set is loaded."""
    uds_secret: bytes | None = None
    """Deployment secret for UDS security access; None disables the diagnostic server."""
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


@dataclass
class NodeCounters:
    ticks: int = 0
    commands_sent: int = 0
    consensus_sent: int = 0
    status_sent: int = 0
    meas_rejected: int = 0
    consensus_rejected: int = 0
    deadline_misses: int = 0


@dataclass
class _Input:
    value: float
    received_s: float


@dataclass
class _Measurement:
    V_V: float
    I_A: float
    tick16: int
    received_s: float


@dataclass
class NodeView:
    """What a test or a recorder may look at after a tick (read-only by convention)."""

    state: NodeState
    faults: Fault
    output: LawOutput | None
    law_state: LawState
    neighbour_ages_s: dict[int, float] = field(default_factory=dict)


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
        self.config = config
        self.wire = wire
        self.hil = hil_bus
        self.net = net_bus
        self.clock = clock
        self.store = store
        self.telemetry = telemetry
        self.counters = NodeCounters()
        self.state = NodeState.BOOT
        self.faults = Fault.NONE
        self.gains: GainSet | None = None
        self.params: LawParams | None = None
        self.gain_refusal = ""
        self.law_state = LawState()
        self.output: LawOutput | None = None
        self._meas: _Measurement | None = None
        self._neighbours: dict[int, _Input] = {}
        self._rounds: dict[int, dict[int, _Input]] = {}
        """sender → Seq → value (the last few rounds)."""
        self._usable: dict[int, _Input] = {}
        self._pending_since: float | None = None
        """Lockstep: wall time at which a measurement arrived whose tick has not run yet."""
        self.wall_clock: Callable[[], float] = time.monotonic
        self._meas_arrival_s: float | None = None
        self._announced_grid: int | None = None
        self._plant_running = True
        self._stop = False
        self._seq = 0
        self._last_status_s = -1e9
        self._tick_unwrapped = 0
        self._last_tick16: int | None = None
        me = config.node_id
        self.diag: DiagServer | None = None
        if config.uds_secret is not None:
            self.diag = DiagServer(
                node_id=me,
                request_id=wire.frame_id(wire.dg_message("DiagRequest", me)),
                response_id=wire.frame_id(wire.dg_message("DiagResponse", me)),
                bus=net_bus,
                clock=clock,
                secret=lambda: config.uds_secret,
                activate=self.activate,
                active=lambda: self.gains,
            )
            self._diag_id = wire.frame_id(wire.dg_message("DiagRequest", me))
        self._consensus_ticks = 10
        self._listen_ids: tuple[int, ...] = ()
        self._names = {
            "meas": wire.dg_message("Measurement", me),
            "cmd": wire.dg_message("Command", me),
            "cons": wire.dg_message("Consensus", me),
            "status": wire.dg_message("Status", me),
        }

    # --- boot and gains ------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        return self.params.control_period_s if self.params else self.config.default_period_s

    @property
    def consensus_ticks(self) -> int:
        if not self.gains:
            return 10
        return self._consensus_ticks

    def _derive_timing(self) -> None:
        """Quantities of the gain set the tick uses (computed once per gain set)."""
        if self.gains and self.params:
            t = self.gains.timing
            self._consensus_ticks = max(1, round(t.consensus_period_s / t.control_period_s))
            self._listen_ids = self.params.listen_ids

    def boot(self) -> None:
        """Load the gain set from the parameter store and enter WaitingForGains or Ready."""
        warm_up()
        result = load_gains(self.store, self.config.node_id)
        self.gains = result.gains
        self.params = LawParams.from_gains(result.gains) if result.gains else None
        self.gain_refusal = result.reason
        self.faults = (self.faults & ~(Fault.NO_GAINS | Fault.BAD_GAINS | Fault.FOREIGN_NODE)) | result.fault
        self.law_state = LawState()
        self._derive_timing()
        self._configure_acceptance()
        self._update_state()

    def accepted_ids(self) -> dict[str, list[int]]:
        """Frame IDs this node reads, per bus ("hil", "net"): its measurement and PlantSync;
        PlantStatus, its diagnostic requests and its in-neighbours' consensus frames."""
        w, me = self.wire, self.config.node_id
        hil = [w.frame_id(self._names["meas"]), w.frame_id("PlantSync")]
        net = [w.frame_id("PlantStatus"), w.frame_id(w.dg_message("DiagRequest", me))]
        if self.params:
            net += [w.frame_id(w.dg_message("Consensus", j)) for j in self.params.listen_ids if j != me]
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

    def _update_state(self) -> None:
        previous = self.state
        self.state = next_state(
            self.state, self.faults, self.gains is not None, self._plant_running, self._stop
        )
        if self.state != previous:
            self._publish_status()

    # --- inputs ----------------------------------------------------------------------------
    def on_raw(self, raw: can.Message) -> None:
        """Handle one received frame (any bus)."""
        if self.diag is not None and raw.arbitration_id == self._diag_id:
            self.diag.feed(raw)
            return
        frame = self.wire.decode(raw)
        if frame is None:
            if raw.arbitration_id == self.wire.frame_id(self._names["meas"]):
                self.counters.meas_rejected += 1
                self.faults |= Fault.MEAS_REJECTED
            elif self._is_neighbour_consensus_id(raw.arbitration_id):
                self.counters.consensus_rejected += 1
                self.faults |= Fault.NEIGHBOUR_REJECTED
            return
        self.on_frame(frame)

    def _is_neighbour_consensus_id(self, frame_id: int) -> bool:
        if not self.params:
            return False
        return any(
            frame_id == self.wire.frame_id(self.wire.dg_message("Consensus", j)) for j in self._listen_ids
        )

    def _pu_on_wire(self, y_pu: float) -> float:
        """The per-unit current as the consensus frame carries it (clipped to the DBC's
        range and rounded to its resolution), so this node's own snapshot equals what its
        neighbours decode."""
        sig = self.wire.message(self._names["cons"]).get_signal_by_name("PerUnitCurrent")
        return float(np.rint(_clip_pu(y_pu, sig) / sig.scale) * sig.scale)

    def on_frame(self, frame: Frame) -> None:
        name = frame.name
        if name == self._names["meas"]:
            self._on_measurement(frame)
        elif name.endswith("_Consensus"):
            sender = int(name[2 : name.index("_")])
            if self.params and sender in self._listen_ids:
                inp = _Input(frame.signals["PerUnitCurrent"], self.clock.now())
                self._neighbours[sender] = inp
                self._remember(sender, int(frame.signals["Seq"]), inp)
        elif name == "PlantStatus":
            self._announced_grid = int(frame.signals["GridHash"])
        elif name == "PlantSync":
            self._plant_running = bool(frame.signals["Running"])

    def _on_measurement(self, frame: Frame) -> None:
        tick16 = int(frame.signals["Tick"])
        if self._last_tick16 is not None:
            self._tick_unwrapped += (tick16 - self._last_tick16) % 65536
        else:
            self._tick_unwrapped = tick16
        self._last_tick16 = tick16
        if self.config.mode == "lockstep" and hasattr(self.clock, "tick"):
            self.clock.tick = self._tick_unwrapped  # type: ignore[attr-defined]
        self._meas = _Measurement(
            frame.signals["Voltage"], frame.signals["Current"], tick16, self.clock.now()
        )
        if self.config.mode == "lockstep":
            self._pending_since = self.wall_clock()
            self.try_tick()
        else:
            self._meas_arrival_s = self._meas.received_s

    def _remember(self, sender: int, seq: int, inp: _Input) -> None:
        rounds = self._rounds.setdefault(sender, {})
        rounds[seq] = inp
        for old in [q for q in rounds if (seq - q) % 256 > 4]:
            del rounds[old]

    def _previous_round(self) -> int | None:
        """Seq of the round a lockstep consensus tick uses, or None if this tick is not one."""
        if not self.gains:
            return None
        n_c = self.consensus_ticks
        k = self._tick_unwrapped
        return (k // n_c - 1) % 256 if k % n_c == 0 else None

    def _missing_inputs(self) -> list[int]:
        """Live neighbours (heard within the stale limit) whose previous-round value is not in."""
        seq = self._previous_round()
        if seq is None or self.params is None or self.gains is None or self._tick_unwrapped == 0:
            return []
        limit = self.config.stale_consensus_periods * self.gains.timing.consensus_period_s
        now = self.clock.now()
        return [
            j
            for j in self._listen_ids
            if j in self._neighbours
            and now - self._neighbours[j].received_s <= limit + 1e-12
            and seq not in self._rounds.get(j, {})
        ]

    def try_tick(self) -> None:
        """Lockstep: run the pending tick once its consensus inputs are in (or waited for)."""
        if self._pending_since is None:
            return
        if self._missing_inputs() and self.wall_clock() - self._pending_since < self.config.consensus_wait_s:
            return
        self._pending_since = None
        self.control_tick()

    # --- the tick ----------------------------------------------------------------------------
    def control_tick(self) -> None:
        """One control tick in the fixed order of the module docstring."""
        now = self.clock.now()
        self.counters.ticks += 1
        lockstep = self.config.mode == "lockstep"
        k = self._tick_unwrapped if lockstep else self.counters.ticks
        n_c = self.consensus_ticks if self.gains else 1
        # 1. consensus inputs, then expire stale ones
        seq = self._previous_round()
        if lockstep and seq is not None:
            self._usable = {j: r[seq] for j, r in self._rounds.items() if seq in r}
        elif not lockstep:
            self._usable = dict(self._neighbours)
        ages: dict[int, float] = {}
        fresh: dict[int, float] = {}
        stale = False
        if self.params and self.gains:
            limit = self.config.stale_consensus_periods * self.gains.timing.consensus_period_s
            own = self._usable.get(self.config.node_id)
            if own is not None:
                fresh[self.config.node_id] = own.value
            for j in self._listen_ids:
                heard = self._neighbours.get(j)  # staleness: when this neighbour was last heard
                age = now - heard.received_s if heard else float("inf")
                ages[j] = age
                if age > limit + 1e-12:
                    stale = True
                elif j in self._usable:
                    fresh[j] = self._usable[j].value
        self.faults = (
            (self.faults | Fault.NEIGHBOUR_STALE) if stale else (self.faults & ~Fault.NEIGHBOUR_STALE)
        )
        # 2. safety checks and watchdog
        meas = self._meas
        if meas is None or now - meas.received_s > self.config.meas_timeout_periods * self.period_s + 1e-12:
            self.faults |= Fault.MEAS_TIMEOUT
        else:
            self.faults &= ~Fault.MEAS_TIMEOUT
        if (
            self.gains is not None
            and self._announced_grid is not None
            and not grid_matches(self.gains, self._announced_grid)
        ):
            self.faults |= Fault.FOREIGN_GRID
        # 3. state machine
        self._update_state()
        if meas is None:
            if now - self._last_status_s >= self.config.status_period_s - 1e-12:
                self._publish_status()
            return
        # 4.–5. control law with its limits, or the safe command
        if self.state == NodeState.RUNNING and self.params is not None:
            self.output, self.law_state = step(self.params, self.law_state, meas.V_V, meas.I_A, fresh)
            self._check_region(meas.V_V)
            command, saturated, safe = self.output.command_V, self.output.saturated, False
        else:
            self.output = None
            lim = self.gains.limits if self.gains else None
            command = safe_command(meas.V_V, lim.vsc_min_V, lim.vsc_max_V) if lim else safe_command(meas.V_V)
            saturated, safe = False, True
        # 6. publish: consensus before command
        if self.state == NodeState.RUNNING and self.params is not None and k % n_c == 0:
            sent = self._pu_on_wire(self.output.per_unit_current)
            # lockstep: Seq is the consensus round, so receivers can pick the right snapshot
            self._seq = (k // n_c) % 256 if lockstep else (self._seq + 1) % 256
            if lockstep:
                self._remember(self.config.node_id, self._seq, _Input(sent, now))
            self._send(self.net, self._names["cons"], {"PerUnitCurrent": sent, "Seq": self._seq})
            self.counters.consensus_sent += 1
        self._send(
            self.hil,
            self._names["cmd"],
            {
                "Command": command,
                "Tick": meas.tick16,
                "Saturated": int(saturated),
                "Safe": int(safe),
            },
        )
        self.counters.commands_sent += 1
        if now - self._last_status_s >= self.config.status_period_s - 1e-12:
            self._publish_status()
        if self.telemetry is not None:
            self.telemetry(self._tick_unwrapped, self._telemetry_row(ages))

    def _check_region(self, V: float) -> None:
        g = self.gains
        assert g is not None and self.output is not None
        lo, hi = g.certificate.voltage_band_V
        u_tilde = self.output.unlimited_V - g.operating_point.u_S_V
        outside = not (lo <= V <= hi) or abs(u_tilde) > g.certificate.command_region_V
        self.faults = (
            (self.faults | Fault.OUTSIDE_CERTIFIED_REGION)
            if outside
            else (self.faults & ~Fault.OUTSIDE_CERTIFIED_REGION)
        )

    def _telemetry_row(self, ages: dict[int, float]) -> dict:
        o = self.output
        return {
            "state": int(self.state),
            "faults": int(self.faults),
            "integrator_Vs": self.law_state.integrator_Vs,
            "u_L": o.u_L_V if o else 0.0,
            "u_G": o.u_G_V if o else 0.0,
            "u_unlimited": o.unlimited_V if o else float("nan"),
            "u_S": self.gains.operating_point.u_S_V if self.gains else 0.0,
            "saturated": bool(o.saturated) if o else False,
            "neighbour_ages_s": ages,
            "rejected": self.counters.meas_rejected + self.counters.consensus_rejected,
        }

    # --- outputs -------------------------------------------------------------------------------
    def _send(self, bus: BusPort, name: str, signals: dict) -> None:
        bus.send(self.wire.encode(name, signals))

    def _publish_status(self) -> None:
        signals = {"State": int(self.state), "SatActive": int(bool(self.output and self.output.saturated))}
        for flag, (suffix, _cause, _remedy) in FAULT_INFO.items():
            signals[f"Fault{suffix}"] = int(bool(self.faults & flag))
        signals["GainVersion"] = self.gains.version if self.gains else 0
        signals["GainChecksum"] = short_checksum(self.gains) if self.gains else 0
        self._send(self.net, self._names["status"], signals)
        self.counters.status_sent += 1
        self._last_status_s = self.clock.now()

    def heartbeat(self) -> None:
        """Publish the status frame now (the process calls this while idle, before the
        first tick, so supervisors see the node before the plant starts)."""
        self._publish_status()

    def view(self) -> NodeView:
        now = self.clock.now()
        return NodeView(
            state=self.state,
            faults=self.faults,
            output=self.output,
            law_state=self.law_state,
            neighbour_ages_s={j: now - inp.received_s for j, inp in self._neighbours.items()},
        )

    # --- run loops -------------------------------------------------------------------------------
    def stop(self) -> None:
        """Enter Stopped and say so on the bus (called on SIGTERM/SIGINT)."""
        self._stop = True
        self._update_state()

    def poll(self, timeout: float) -> int:
        """Receive and handle every frame available within ``timeout`` seconds; returns the
        number handled. Reads both buses (once if they are the same object)."""
        buses = [self.hil] if self.hil is self.net else [self.hil, self.net]
        handled = 0
        for raw in recv_any(buses, timeout if self._pending_since is None else min(timeout, 1e-3)):
            self.on_raw(raw)
            handled += 1
        self.try_tick()
        if self.diag is not None and not self.diag.idle:
            self.diag.process()
        return handled

    # --- gain activation (from the diagnostic server) ------------------------------------------
    def activate(self, request: Activation) -> str:
        """Take a verified gain set: refuse while running unless a hot swap is asked for, in
        which case the integrator is re-initialised so the command does not jump; store the
        blob atomically first, so a crash leaves the old or the new set."""
        running = self.state == NodeState.RUNNING
        if running and not request.hot_swap:
            return "converter running: activation refused (request a bumpless hot swap)"
        new = LawParams.from_gains(request.gains)
        if self._announced_grid is not None and not grid_matches(request.gains, self._announced_grid):
            return "gain set is for another grid than the plant announces"
        self.store.write(request.blob)
        if running and self.output is not None and self._meas is not None and new.k_I_per_s != 0.0:
            meas = self._meas
            u_keep = self.output.unlimited_V - self.output.u_G_V
            e = meas.V_V - (new.V_ref_V + self.law_state.delta_V)
            v = (u_keep - new.u_S_V - new.k_V * e - new.k_C_ohm * (meas.I_A - new.I_t_ref_A)) / new.k_I_per_s
            self.law_state = LawState(integrator_Vs=v, delta_V=self.law_state.delta_V)
        else:
            self.law_state = LawState()
        self.gains, self.params, self.gain_refusal = request.gains, new, ""
        self.faults &= ~(Fault.NO_GAINS | Fault.BAD_GAINS | Fault.FOREIGN_NODE | Fault.FOREIGN_GRID)
        self._derive_timing()
        self._configure_acceptance()
        self._update_state()
        self._publish_status()
        return ""

    def run_realtime_step(self, deadline_s: float) -> float:
        """Real time: handle frames until ``deadline_s``, run one tick, return the next deadline
        (absolute deadlines, so jitter does not accumulate into drift)."""
        scale = getattr(self.clock, "scale", 1.0)
        while True:
            remaining = deadline_s - self.clock.now()
            if remaining <= 0:
                break
            self.poll(min(remaining / scale, 0.01))
        late = self.clock.now() - deadline_s
        if late > 0.5 * self.period_s:
            self.counters.deadline_misses += 1
            self.faults |= Fault.DEADLINE_MISSED
        self.control_tick()
        if self._meas_arrival_s is None:
            return deadline_s + self.period_s
        # phase lock: the next tick is sync_offset after the next expected measurement
        nxt = self._meas_arrival_s + self.config.sync_offset * self.period_s
        now = self.clock.now()
        while nxt <= now:
            nxt += self.period_s
        return nxt


def _clip_pu(value: float, signal) -> float:
    return min(max(value, signal.minimum), signal.maximum)
