"""The node's logic as firmware runs it: inputs in, command and status out, no bus and no clock.

Every input carries the node time at which it arrived and every call gets the time it runs
at, so the same logic runs in lockstep (time = plant tick × control period) and in real
time (the wall clock). What the node sends goes into :attr:`NodeLogic.outbox` as
(bus, message name, signals), in the order it must reach the bus; the driver sends it.

One control tick (:meth:`NodeLogic.tick`) runs in a fixed order: expire stale consensus
inputs → safety checks and watchdog → state machine → control law with its limits (or the
safe command) → publish (the command, then the consensus frame, then the status: on a change
of state or when due).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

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
_NOT_STALE, _NOT_TIMEOUT = ~Fault.NEIGHBOUR_STALE, ~Fault.MEAS_TIMEOUT
_NOT_OUTSIDE = ~Fault.OUTSIDE_CERTIFIED_REGION
"""The complements a tick clears flags with, built once (``~`` on a flag runs enum's code).
A tick tests a flag on the integer value (``int(faults)``) and combines flags only to
change one: each ``&`` or ``|`` of a Fault is a Python call (an int's too: Fault's reflected
operators come first), hence these as ints."""
_AGEING_BITS, _STALE_BIT = int(_AGEING), int(Fault.NEIGHBOUR_STALE)
_TIMEOUT_BIT, _OUTSIDE_BIT = int(Fault.MEAS_TIMEOUT), int(Fault.OUTSIDE_CERTIFIED_REGION)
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


class Outgoing(NamedTuple):
    """One frame for the driver to send (a tuple: one is made every tick)."""

    bus: Bus
    name: str
    signals: dict
    freshness: int | None = None
    """The full freshness value (tick, round) whose low bits the frame carries."""


def held_rounds(stale_link_s: float, consensus_period_s: float) -> int:
    """The m of the stale-link timeout (m + 1.5) T_c (``dcmg.design.sampled.stale_link_timeout_s``),
    rounded up for other timeouts: a neighbour heard but missing from more rounds in a row is
    stale. Rounded up, a silent neighbour still goes stale by its age first (the round rule
    would drop it at (m + 2) T_c after its last frame)."""
    return max(0, math.ceil(stale_link_s / consensus_period_s - 1.5 - 1e-9))


@dataclass(frozen=True)
class TickConstants:
    """What every tick reads from a gain set, read from it once (each is a chain of lookups,
    some through properties, in the gain set's models)."""

    consensus_ticks: int
    stale_limit_s: float
    """A neighbour heard longer ago than this is stale: the stale-link timeout + EPS_S [s]."""
    held_rounds: int
    """Consecutive consensus rounds a link's value may miss (its difference held) before the
    neighbour is stale even if heard (:func:`held_rounds`). A neighbour whose frames always
    come just after the round's snapshot is heard all the time and would be held forever."""
    measurement_limit_s: float
    """A measurement older than this is missing: the measurement timeout + EPS_S [s]."""
    band_V: tuple[float, float]
    """The certified voltage band [V]."""
    command_region_V: float
    """The certified region of the command around u_S [V]."""
    u_S_V: float

    @classmethod
    def of(cls, gains: GainSet) -> TickConstants:
        lo, hi = gains.certificate.voltage_band_V
        return cls(
            consensus_ticks=gains.timing.consensus_ticks,
            stale_limit_s=gains.timeouts.stale_link_s + EPS_S,
            held_rounds=held_rounds(gains.timeouts.stale_link_s, gains.timing.consensus_period_s),
            measurement_limit_s=gains.timeouts.measurement_s + EPS_S,
            band_V=(lo, hi),
            command_region_V=gains.certificate.command_region_V,
            u_S_V=gains.operating_point.u_S_V,
        )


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
    law_ran_last_tick: bool = False
    """The law ran at the last tick: a node that resumes RUNNING after a fault holds no
    difference from before it."""
    output: LawOutput | None = None
    counters: NodeCounters = field(default_factory=NodeCounters)
    meas: Measurement | None = None
    plant_tick: PlantTick = field(default_factory=PlantTick)
    inbox: ConsensusInbox = field(default_factory=ConsensusInbox)
    outbox: list[Outgoing] = field(default_factory=list)
    usable: dict[int, Received] = field(default_factory=dict)
    missed_rounds: dict[int, int] = field(default_factory=dict)
    """Per listened neighbour: consecutive consensus rounds whose snapshot lacked its value."""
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
    _constants: tuple[GainSet, TickConstants] | None = field(default=None, repr=False, compare=False)
    """The gain set the tick constants were read from, and they."""
    _names: tuple[str, str, str] = field(default=("", "", ""), init=False, repr=False, compare=False)
    """This node's Command, Consensus and Status message names."""

    def __post_init__(self) -> None:
        self._names = tuple(Wire.dg_message(k, self.node_id) for k in ("Command", "Consensus", "Status"))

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
        c = self.tick_constants()
        return self.plant_tick.reference // c.consensus_ticks if c is not None else None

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
        c = self.tick_constants()
        if c is None:
            return None
        n_c = c.consensus_ticks
        return (k // n_c - 1) % SEQ_MODULO if k % n_c == 0 else None

    def missing_inputs(self, k: int, now_s: float) -> list[int]:
        """Live neighbours (heard within the stale timeout) whose previous-round value for
        tick ``k`` is not in yet."""
        seq = self.consensus_round(k)
        c = self.tick_constants()
        if seq is None or c is None or k == 0:
            return []
        limit = c.stale_limit_s
        return [
            j for j in self.listen_ids if self.inbox.age_s(j, now_s) <= limit and not self.inbox.has(j, seq)
        ]

    # --- the tick ------------------------------------------------------------------------
    def tick(self, now_s: float, k: int, snapshot: Mapping[int, Received] | None) -> None:
        """One control tick at node time ``now_s``; ``k`` numbers the ticks for the
        consensus schedule; ``snapshot``: the consensus values to use from this tick on
        (None keeps the current ones)."""
        self.counters.ticks += 1
        if snapshot is not None:
            self.usable = dict(snapshot)
            missed, heard = self.missed_rounds, self.inbox.latest
            for j in self.listen_ids:  # counted once heard (a silent one goes stale by its age)
                missed[j] = 0 if j in snapshot or j not in heard else missed.get(j, 0) + 1
        c = self.tick_constants()
        fresh, stale = self._expire(now_s, c)
        if int(self.faults) & _AGEING_BITS:  # (nothing ages out of no flag)
            self.faults &= ~self.fault_memory.aged(self.faults & _AGEING, now_s)
        self._watchdog(now_s, c)
        mark = len(self.outbox)
        self.update_state(now_s)
        meas = self.meas
        if meas is None:
            self._status_if_due(now_s)
            return
        transition = self.outbox[mark:]  # a change of state's status: after the command
        del self.outbox[mark:]
        running = self.state == NodeState.RUNNING and self.params is not None
        if running and not self.law_ran_last_tick and self.law_state.held_pu:
            self.law_state = self.law_state._replace(held_pu=())  # nothing held from before a stop
        self.law_ran_last_tick = running
        command, saturated = self._control(meas, fresh, stale, c) if running else self._safe(meas)  # type: ignore[arg-type]
        signals = {
            "Command": command,
            "Tick": meas.tick,
            "Saturated": int(saturated),
            "Safe": int(not running),
        }
        # the converter's command goes out first: a consensus or status frame sent before it
        # would wake the neighbours, the plant and the other bus while commands are owed
        self.outbox.append(Outgoing("hil", self._names[0], signals, meas.tick))
        self.counters.commands_sent += 1
        if running and k % c.consensus_ticks == 0:  # type: ignore[union-attr]
            self._publish_consensus(now_s)
        self.outbox += transition
        self._status_if_due(now_s)
        if self.telemetry is not None:
            self.telemetry(self.plant_tick.value, self._telemetry_row(now_s))

    def tick_constants(self) -> TickConstants | None:
        """:class:`TickConstants` of the current gain set (None without one)."""
        gains, kept = self.gains, self._constants
        if gains is None:
            return None
        if kept is None or kept[0] is not gains:
            kept = self._constants = (gains, TickConstants.of(gains))
        return kept[1]

    def _expire(self, now_s: float, c: TickConstants | None) -> tuple[dict[int, float], list[int]]:
        """(the consensus values of the round, this node's own snapshot included; the
        neighbours not heard for too long or missing from more rounds in a row than
        :attr:`TickConstants.held_rounds`, whose held differences the law drops); flags
        NeighbourStale for the latter."""
        fresh: dict[int, float] = {}
        gone: list[int] = []
        if self.params and c is not None:
            usable, latest, since_s = self.usable, self.inbox.latest, self.inbox.since_s
            missed, most = self.missed_rounds, c.held_rounds
            own = usable.get(self.node_id)
            if own is not None:
                fresh[self.node_id] = own.value
            for j in self.listen_ids:
                heard = latest.get(j)  # the age as ConsensusInbox.age_s, without its call
                silent = now_s - (heard.received_s if heard else since_s) > c.stale_limit_s
                if silent or missed.get(j, 0) > most:  # (or heard, never in time for its round)
                    gone.append(j)
                elif j in usable:
                    fresh[j] = usable[j].value
        if gone:
            self.faults |= Fault.NEIGHBOUR_STALE
        elif int(self.faults) & _STALE_BIT:
            self.faults &= _NOT_STALE
        return fresh, gone

    def _watchdog(self, now_s: float, c: TickConstants | None) -> None:
        """Measurement age (the grid's announcement is checked when it arrives)."""
        meas = self.meas
        limit = c.measurement_limit_s if c is not None else self._boot_measurement_limit_s()
        if meas is None or now_s - meas.received_s > limit:
            self.faults |= Fault.MEAS_TIMEOUT
        elif int(self.faults) & _TIMEOUT_BIT:
            self.faults &= _NOT_TIMEOUT

    def _boot_measurement_limit_s(self) -> float:
        return BOOT_MEASUREMENT_TIMEOUT_PERIODS * self.dbc.period_s + EPS_S

    def _control(
        self, meas: Measurement, fresh: dict[int, float], stale: list[int], c: TickConstants
    ) -> tuple[float, bool]:
        params = self.params
        assert params is not None
        if not self.law_started:
            self.law_state, self.law_started = start_state(params, meas.V_V, meas.I_A), True
        out, self.law_state = step(params, self.law_state, meas.V_V, meas.I_A, fresh, stale)
        self.output = out
        self._check_region(meas.V_V, out, c)
        return out.command_V, out.saturated

    def _safe(self, meas: Measurement) -> tuple[float, bool]:
        self.output = None
        if self.gains:
            return safe_command(meas.V_V, self.gains.limits.vsc_min_V, self.gains.limits.vsc_max_V), False
        return safe_command(meas.V_V, self.dbc.command_min_V, self.dbc.command_max_V), False

    def _check_region(self, V_V: float, out: LawOutput, c: TickConstants) -> None:
        lo, hi = c.band_V
        outside = not (lo <= V_V <= hi) or abs(out.unlimited_V - c.u_S_V) > c.command_region_V
        if outside:
            self.faults |= Fault.OUTSIDE_CERTIFIED_REGION
        elif int(self.faults) & _OUTSIDE_BIT:
            self.faults &= _NOT_OUTSIDE

    # --- outputs -------------------------------------------------------------------------
    def _publish_consensus(self, now_s: float) -> None:
        """This node's per-unit current as its neighbours will decode it; Seq is the round
        number (the plant's tick over the consensus period, strictly increasing), so a
        lockstep receiver picks the right snapshot, and this node keeps its own value of the
        round for both ends of a sharing link to compare the same snapshots."""
        assert self.output is not None and self.gains is not None
        sent = self.dbc.pu_on_wire(self.output.per_unit_current)
        round_ = max(self.last_round + 1, self.plant_tick.value // self.tick_constants().consensus_ticks)  # type: ignore[union-attr]
        self.last_round = round_
        self.inbox.remember(self.node_id, round_ % SEQ_MODULO, Received(sent, now_s))
        self.outbox.append(Outgoing("net", self._names[1], {"PerUnitCurrent": sent, "Seq": round_}, round_))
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
        self.outbox.append(Outgoing("net", self._names[2], signals))
        self.counters.status_sent += 1
        self.last_status_s = now_s

    def _telemetry_row(self, now_s: float) -> dict:
        o = self.output
        ages = {j: self.inbox.age_s(j, now_s) for j in self.listen_ids} if self.params and self.gains else {}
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
