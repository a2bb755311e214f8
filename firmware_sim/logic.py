"""The node's logic as firmware runs it: inputs in, command and status out, no bus and no clock.

Every input carries the node time at which it arrived and every call gets the time it runs
at, so the same logic runs in lockstep (time = plant tick × control period) and in real
time (the wall clock). What the node sends goes into :attr:`NodeLogic.outbox` as
(bus, message name, signals), in the order it must reach the bus; the driver sends it.

One control tick (:meth:`NodeLogic.tick`) runs in a fixed order: expire stale consensus
inputs → safety checks and watchdog → state machine → control law with its limits (or the
safe command) → publish (the consensus frame before the command, then the status when due).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

from dcmg.contract.faults import FAULT_INFO, HEALING, Fault, FaultMemory
from dcmg.contract.gainfile import GainSet, short_checksum
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.control_law import (
    LawOutput,
    LawParams,
    LawState,
    bumpless_state,
    safe_command,
    start_state,
    step,
)
from dcmg.firmware_sim.gain_store import LoadResult, grid_matches
from dcmg.firmware_sim.inputs import SEQ_MODULO, ConsensusInbox, Measurement, PlantTick, Received
from dcmg.firmware_sim.state_machine import GAIN_FAULTS, Action, next_state, transition_actions

Bus = Literal["hil", "net"]
_AGEING = Fault(sum(f for f, rule in HEALING.items() if rule.age_s != float("inf")))
"""The flags that clear by ageing."""
Telemetry = Callable[[int, dict], None]
EPS_S = 1e-12
"""Slack of every time comparison [s], so a timeout of exactly n periods is not missed by
rounding."""
BOOT_MEASUREMENT_TIMEOUT_PERIODS = 5
"""Without a gain set (the node sends the safe command and waits for gains), a measurement
older than this many measurement cycle times is missing."""


@dataclass
class NodeCounters:
    ticks: int = 0
    commands_sent: int = 0
    consensus_sent: int = 0
    status_sent: int = 0
    meas_rejected: int = 0
    consensus_rejected: int = 0
    deadline_misses: int = 0
    # The *_refused counts overlap meas_rejected / consensus_rejected (a refused measurement
    # is counted in both): they say why, the *_rejected ones which input.
    mac_refused: int = 0
    """Frames whose MAC did not verify (spoofed, corrupted, or replayed from another time)."""
    replay_refused: int = 0
    """Authentic frames not newer than the last one accepted (replays, duplicates)."""
    tick_refused: int = 0
    """Authentic PlantSync frames whose tick jumped beyond the window."""
    wire_refused: int = 0
    """Frames of this node's inputs with a wrong DLC, out-of-range values or unknown ids."""


@dataclass(frozen=True)
class Outgoing:
    bus: Bus
    name: str
    signals: dict
    freshness: int | None = None
    """The full freshness value (tick, round) whose low bits the frame carries."""


@dataclass(frozen=True)
class WireLimits:
    """What the node knows before it has a gain set, from the DBC."""

    period_s: float
    """The measurement frame's cycle time: the control period before a gain set is loaded."""
    status_period_s: float
    """The status frame's cycle time."""
    command_min_V: float
    command_max_V: float
    """The Command signal's range: the safe command's limits without a gain set."""
    pu_on_wire: Callable[[float], float]
    """A per-unit current as the consensus frame carries it (clipped and rounded)."""


@dataclass
class NodeLogic:
    """One DG node's state, faults, gains and control law."""

    node_id: int
    dbc: WireLimits
    telemetry: Telemetry | None = None
    state: NodeState = NodeState.BOOT
    faults: Fault = Fault.NONE
    gains: GainSet | None = None
    params: LawParams | None = None
    gain_refusal: str = ""
    law_state: LawState = field(default_factory=LawState)
    law_started: bool = False
    """False until the first control tick with the current gains: that tick starts the law
    at the operating point (:func:`start_state`)."""
    output: LawOutput | None = None
    counters: NodeCounters = field(default_factory=NodeCounters)
    meas: Measurement | None = None
    plant_tick: PlantTick = field(default_factory=PlantTick)
    inbox: ConsensusInbox = field(default_factory=ConsensusInbox)
    outbox: list[Outgoing] = field(default_factory=list)
    usable: dict[int, Received] = field(default_factory=dict)
    """The consensus values the law uses until the next consensus tick."""
    announced_grid: int | None = None
    plant_running: bool = True
    plant_synced: bool = False
    """An authentic PlantSync has arrived: the plant ticks, so time is its ticks."""
    stopping: bool = False
    last_status_s: float = -1e9
    fault_memory: FaultMemory = field(default_factory=FaultMemory)
    last_round: int = -1
    """The last consensus round this node published."""
    _steady_inputs: tuple | None = field(default=None, repr=False, compare=False)
    """The state machine's last inputs if they left the state as it was (the next tick with
    the same inputs needs no step)."""

    # --- gains ---------------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        return self.gains.timing.control_period_s if self.gains else self.dbc.period_s

    @property
    def listen_ids(self) -> tuple[int, ...]:
        return self.params.listen_ids if self.params else ()

    def load(self, result: LoadResult, now_s: float) -> None:
        """Take the gain store's result at boot: a gain set, or the reason there is none."""
        self.gains = result.gains
        self.params = LawParams.from_gains(result.gains) if result.gains else None
        self.gain_refusal = result.reason
        self.faults = (self.faults & ~GAIN_FAULTS) | result.fault
        self.law_state, self.law_started = LawState(), False
        self.inbox.since_s = now_s
        self.update_state(now_s)

    def activation_refusal(self, gains: GainSet, hot_swap: bool) -> str:
        """Why a verified gain set may not be activated now ("" if it may)."""
        if self.state == NodeState.RUNNING and not hot_swap:
            return "converter running: activation refused (request a bumpless hot swap)"
        if self.announced_grid is not None and not grid_matches(gains, self.announced_grid):
            return "gain set is for another grid than the plant announces"
        return ""

    def activate(self, gains: GainSet, now_s: float) -> None:
        """Run with ``gains`` from now on; while running, bumplessly: the integrator is solved
        so the new law continues the last local command."""
        new = LawParams.from_gains(gains)
        listened = self.listen_ids
        if self.state == NodeState.RUNNING and self.output is not None and self.meas is not None:
            u_local = self.output.unlimited_V - self.output.u_G_V
            self.law_state = bumpless_state(new, self.law_state, self.meas.V_V, self.meas.I_A, u_local)
        else:
            self.law_state, self.law_started = LawState(), False
        self.gains, self.params, self.gain_refusal = gains, new, ""
        if self.listen_ids != listened:  # new neighbours: silent since now (a hot swap of the
            self.inbox.since_s = now_s  # same ones keeps a never-heard neighbour stale)
        self.faults &= ~(GAIN_FAULTS | Fault.FOREIGN_GRID)
        self.update_state(now_s)
        self.publish_status(now_s)

    def update_state(self, now_s: float) -> None:
        """Step the state machine and run the transition's exit and entry actions."""
        previous = self.state
        inputs = (previous, self.faults, self.gains is not None, self.plant_running, self.stopping)
        if inputs == self._steady_inputs:  # the state machine is a function of these: no change
            return
        self.state = next_state(*inputs)
        self._steady_inputs = inputs if self.state == previous else None
        actions = transition_actions(previous, self.state)
        if actions & Action.RELEASE_OUTPUT:
            self.output = None
        if actions & Action.PUBLISH_STATUS:
            self.publish_status(now_s)

    def stop(self, now_s: float) -> None:
        self.stopping = True
        self.update_state(now_s)

    # --- inputs --------------------------------------------------------------------------
    def on_measurement(self, V_V: float, I_A: float, tick: int, now_s: float) -> None:
        self.meas = Measurement(V_V, I_A, tick, now_s)

    def on_consensus(self, sender: int, value: float, round_: int, now_s: float) -> None:
        if sender in self.listen_ids:
            self.inbox.heard(sender, round_ % SEQ_MODULO, Received(value, now_s))

    def on_plant_status(self, grid_hash32: int, now_s: float) -> None:
        """An authenticated grid announcement: ForeignGrid is confirmed after a debounce and
        clears as soon as the plant announces this node's grid again."""
        self.announced_grid = grid_hash32
        if self.gains is None or grid_matches(self.gains, grid_hash32):
            self.fault_memory.passed(Fault.FOREIGN_GRID)
            self.faults &= ~Fault.FOREIGN_GRID
        elif self.fault_memory.failed(Fault.FOREIGN_GRID, now_s):
            self.faults |= Fault.FOREIGN_GRID

    def current_round(self) -> int | None:
        """The consensus round of the plant's tick (the reference for neighbours' rounds)."""
        return self.plant_tick.reference // self.gains.timing.consensus_ticks if self.gains else None

    def on_plant_sync(self, running: bool) -> None:
        self.plant_running = running
        self.plant_synced = True

    def on_rejected(self, fault: Fault, now_s: float) -> None:
        """A frame of this node's inputs failed a check (counted; the flag ages out)."""
        if fault == Fault.MEAS_REJECTED:
            self.counters.meas_rejected += 1
        else:
            self.counters.consensus_rejected += 1
        if self.fault_memory.failed(fault, now_s):
            self.faults |= fault

    def consensus_round(self, k: int) -> int | None:
        """Seq of the round consensus tick ``k`` uses (the previous round), or None if ``k``
        is not a consensus tick (or there are no gains)."""
        if not self.gains:
            return None
        n_c = self.gains.timing.consensus_ticks
        return (k // n_c - 1) % SEQ_MODULO if k % n_c == 0 else None

    def missing_inputs(self, k: int, now_s: float) -> list[int]:
        """Live neighbours (heard within the stale timeout) whose previous-round value for
        tick ``k`` is not in yet."""
        seq = self.consensus_round(k)
        if seq is None or self.gains is None or k == 0:
            return []
        limit = self.gains.timeouts.stale_link_s
        return [
            j
            for j in self.listen_ids
            if self.inbox.age_s(j, now_s) <= limit + EPS_S and not self.inbox.has(j, seq)
        ]

    # --- the tick ------------------------------------------------------------------------
    def tick(self, now_s: float, k: int, snapshot: Mapping[int, Received] | None) -> None:
        """One control tick at node time ``now_s``; ``k`` numbers the ticks for the
        consensus schedule; ``snapshot``: the consensus values to use from this tick on
        (None keeps the current ones)."""
        self.counters.ticks += 1
        if snapshot is not None:
            self.usable = dict(snapshot)
        fresh, ages = self._expire(now_s)
        self.faults &= ~self.fault_memory.aged(self.faults & _AGEING, now_s)
        self._watchdog(now_s)
        self.update_state(now_s)
        meas = self.meas
        if meas is None:
            self._status_if_due(now_s)
            return
        running = self.state == NodeState.RUNNING and self.params is not None
        command, saturated = self._control(meas, fresh) if running else self._safe(meas)
        if running and k % self.gains.timing.consensus_ticks == 0:  # type: ignore[union-attr]
            self._publish_consensus(now_s)
        signals = {
            "Command": command,
            "Tick": meas.tick,
            "Saturated": int(saturated),
            "Safe": int(not running),
        }
        self.outbox.append(Outgoing("hil", Wire.dg_message("Command", self.node_id), signals, meas.tick))
        self.counters.commands_sent += 1
        self._status_if_due(now_s)
        if self.telemetry is not None:
            self.telemetry(self.plant_tick.value, self._telemetry_row(ages))

    def _expire(self, now_s: float) -> tuple[dict[int, float], dict[int, float]]:
        """The fresh consensus values (this node's own snapshot included) and every
        neighbour's age; flags NeighbourStale when one has not been heard for too long."""
        fresh: dict[int, float] = {}
        ages: dict[int, float] = {}
        stale = False
        if self.params and self.gains:
            limit = self.gains.timeouts.stale_link_s
            own = self.usable.get(self.node_id)
            if own is not None:
                fresh[self.node_id] = own.value
            for j in self.listen_ids:
                ages[j] = self.inbox.age_s(j, now_s)
                if ages[j] > limit + EPS_S:
                    stale = True
                elif j in self.usable:
                    fresh[j] = self.usable[j].value
        self.faults = (
            (self.faults | Fault.NEIGHBOUR_STALE) if stale else (self.faults & ~Fault.NEIGHBOUR_STALE)
        )
        return fresh, ages

    def _watchdog(self, now_s: float) -> None:
        """Measurement age (the grid's announcement is checked when it arrives)."""
        meas = self.meas
        timeout = (
            self.gains.timeouts.measurement_s
            if self.gains
            else BOOT_MEASUREMENT_TIMEOUT_PERIODS * self.dbc.period_s
        )
        if meas is None or now_s - meas.received_s > timeout + EPS_S:
            self.faults |= Fault.MEAS_TIMEOUT
        else:
            self.faults &= ~Fault.MEAS_TIMEOUT

    def _control(self, meas: Measurement, fresh: dict[int, float]) -> tuple[float, bool]:
        assert self.params is not None
        if not self.law_started:
            self.law_state, self.law_started = start_state(self.params, meas.V_V, meas.I_A), True
        self.output, self.law_state = step(self.params, self.law_state, meas.V_V, meas.I_A, fresh)
        self._check_region(meas.V_V, self.output)
        return self.output.command_V, self.output.saturated

    def _safe(self, meas: Measurement) -> tuple[float, bool]:
        self.output = None
        if self.gains:
            return safe_command(meas.V_V, self.gains.limits.vsc_min_V, self.gains.limits.vsc_max_V), False
        return safe_command(meas.V_V, self.dbc.command_min_V, self.dbc.command_max_V), False

    def _check_region(self, V_V: float, out: LawOutput) -> None:
        g = self.gains
        assert g is not None
        lo, hi = g.certificate.voltage_band_V
        u_tilde = out.unlimited_V - g.operating_point.u_S_V
        outside = not (lo <= V_V <= hi) or abs(u_tilde) > g.certificate.command_region_V
        flag = Fault.OUTSIDE_CERTIFIED_REGION
        self.faults = (self.faults | flag) if outside else (self.faults & ~flag)

    # --- outputs -------------------------------------------------------------------------
    def _publish_consensus(self, now_s: float) -> None:
        """This node's per-unit current as its neighbours will decode it; Seq is the round
        number (the plant's tick over the consensus period, strictly increasing), so a
        lockstep receiver picks the right snapshot, and this node keeps its own value of the
        round for both ends of a sharing link to compare the same snapshots."""
        assert self.output is not None and self.gains is not None
        sent = self.dbc.pu_on_wire(self.output.per_unit_current)
        round_ = max(self.last_round + 1, self.plant_tick.value // self.gains.timing.consensus_ticks)
        self.last_round = round_
        self.inbox.remember(self.node_id, round_ % SEQ_MODULO, Received(sent, now_s))
        name = Wire.dg_message("Consensus", self.node_id)
        self.outbox.append(Outgoing("net", name, {"PerUnitCurrent": sent, "Seq": round_}, round_))
        self.counters.consensus_sent += 1

    def _status_if_due(self, now_s: float) -> None:
        if now_s - self.last_status_s >= self.dbc.status_period_s - EPS_S:
            self.publish_status(now_s)

    def publish_status(self, now_s: float) -> None:
        signals = {"State": int(self.state), "SatActive": int(bool(self.output and self.output.saturated))}
        for flag, (suffix, _cause, _remedy) in FAULT_INFO.items():
            signals[f"Fault{suffix}"] = int(bool(self.faults & flag))
        signals["GainVersion"] = self.gains.version if self.gains else 0
        signals["GainChecksum"] = short_checksum(self.gains) if self.gains else 0
        self.outbox.append(Outgoing("net", Wire.dg_message("Status", self.node_id), signals))
        self.counters.status_sent += 1
        self.last_status_s = now_s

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
            # a neighbour never heard has an infinite age (its silence counts from the
            # activation only for the stale check)
            "neighbour_ages_s": {j: a if j in self.inbox.latest else math.inf for j, a in ages.items()},
            "rejected": self.counters.meas_rejected + self.counters.consensus_rejected,
        }
