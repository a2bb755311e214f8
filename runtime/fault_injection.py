"""Fault injection for ``dcmg up``: a scenario's fault events turned into what executes them.

Bus faults that act on frames in flight (drop, delay, duplicate, corrupt) run in the
loopback hub — the only place that sees every frame before its receivers — as
:class:`BusRule` records the hub reads from a JSON file (``--faults``). Frames that a
sender puts on the bus (a babbling sender, a replay of captured frames) and the process
faults (kill, stop for a while, restart a node) are executed by the launcher at the
simulated time of the event: the plant's tick (``dcmg.runtime.tick_counter``). In
lockstep the plant stops itself before each process fault's tick (``--hold-before``) and
the launcher continues it once the fault is done, so the fault lands on exactly its tick
whatever the machine's load; in real time it lands within the launcher's 50 ms poll. Every rule counts what it did; the counts go to the run's summary.
"""

from __future__ import annotations

import fnmatch
import json
import random
import threading
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.physics.scenario import BUS_FAULTS, Event, Scenario

#: Frames that travel on the HIL I/O link; every other message is on the microgrid bus.
HIL_KINDS = ("_Measurement", "_Command", "PlantSync")
#: Frame bytes a "corrupt" fault flips (XOR) in the first data byte.
CORRUPT_MASK = 0xFF


class FaultPlanError(DcmgError, ValueError):
    """A fault event names no DBC message or cannot be executed on this run."""


@dataclass(frozen=True)
class BusRule:
    """A fault on frames in flight: ``kind`` on the IDs ``ids`` during ticks [from, to)."""

    kind: str
    ids: tuple[int, ...]
    from_tick: int
    to_tick: int
    probability: float = 1.0
    delay_ticks: int = 0
    seed: int = 0
    label: str = ""


@dataclass(frozen=True)
class Injection:
    """Frames the launcher puts on the bus at ``tick``: a babbling sender or a replay."""

    kind: str
    ids: tuple[int, ...]
    tick: int
    frames: int
    hil: bool
    label: str


@dataclass(frozen=True)
class ProcessAction:
    """What the launcher does to a process at ``tick``: kill, stop (for ``stop_wall_s``), restart."""

    kind: str
    process: str
    """``plant`` or ``node<N>``."""
    tick: int
    stop_wall_s: float = 0.0


@dataclass(frozen=True)
class FaultPlan:
    """A scenario's fault events, resolved against the DBC and the control period."""

    bus_rules: tuple[BusRule, ...] = ()
    injections: tuple[Injection, ...] = ()
    actions: tuple[ProcessAction, ...] = ()

    def rules_json(self) -> str:
        return json.dumps([asdict(r) for r in self.bus_rules])


def message_ids(wire: Wire, pattern: str) -> tuple[tuple[int, ...], bool]:
    """IDs of the DBC messages ``pattern`` names (``*``/``?`` wildcards) and whether they
    travel on the HIL link.

    Raises
    ------
    FaultPlanError
        When no message matches, or the matches lie on both buses.
    """
    names = [m.name for m in wire.db.messages if fnmatch.fnmatchcase(m.name, pattern)]
    if not names:
        raise FaultPlanError(f"fault event: message {pattern!r} names no message of the DBC")
    on_hil = {any(k in n for k in HIL_KINDS) for n in names}
    if len(on_hil) > 1:
        raise FaultPlanError(
            f"fault event: message {pattern!r} matches frames of both buses ({', '.join(names[:6])}, …); "
            "expected messages of one bus"
        )
    return tuple(sorted(wire.frame_id(n) for n in names)), on_hil.pop()


def _tick(t_s: float, period_s: float) -> int:
    return round(t_s / period_s)


def _bus_rule(ev: Event, ids: tuple[int, ...], period_s: float) -> BusRule:
    start = _tick(ev.t_s, period_s)
    return BusRule(
        kind=ev.fault,
        ids=ids,
        from_tick=start,
        to_tick=start + max(1, _tick(ev.fault_s, period_s)),
        probability=1.0 if ev.probability is None else ev.probability,
        delay_ticks=_tick(ev.delay_s, period_s) if ev.delay_s is not None else 0,
        seed=ev.seed,
        label=f"{ev.fault} {ev.message} at {ev.t_s:g} s",
    )


def _actions(ev: Event, period_s: float, dg_ids: Iterable[int]) -> list[ProcessAction]:
    targets = (
        ["plant"] if ev.process == "plant" else [f"node{i}" for i in (dg_ids if ev.dgs == "all" else ev.dgs)]
    )
    tick = _tick(ev.t_s, period_s)
    return [ProcessAction(ev.fault, p, tick, ev.stop_wall_s or 0.0) for p in targets]


def fault_plan(scenario: Scenario, wire: Wire, period_s: float, dg_ids: Iterable[int]) -> FaultPlan:
    """The scenario's fault events as hub rules, injections and process actions."""
    rules, injections, actions = [], [], []
    for ev in scenario.event:
        if ev.fault is None:
            continue
        if ev.fault not in BUS_FAULTS:
            actions += _actions(ev, period_s, list(dg_ids))
            continue
        ids, hil = message_ids(wire, ev.message)
        if ev.fault in ("babble", "replay"):
            label = f"{ev.fault} {ev.message} at {ev.t_s:g} s"
            injections.append(Injection(ev.fault, ids, _tick(ev.t_s, period_s), ev.frames, hil, label))
        else:
            rules.append(_bus_rule(ev, ids, period_s))
    return FaultPlan(tuple(rules), tuple(injections), tuple(actions))


# --- in the hub -----------------------------------------------------------------------------


class SimClock:
    """The plant's tick as the hub sees it: the number of PlantSync frames forwarded − 1."""

    def __init__(self, sync_id: int) -> None:
        self.sync_id = sync_id
        self.tick = -1


@dataclass
class RuleCount:
    label: str
    kind: str
    matched: int = 0
    acted: int = 0


@dataclass
class HubFaults:
    """The bus rules one hub applies to the frames it forwards (thread-safe)."""

    rules: tuple[BusRule, ...]
    clock: SimClock
    counts: list[RuleCount] = field(init=False)
    _held: list[tuple[int, bytes]] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.counts = [RuleCount(r.label, r.kind) for r in self.rules]
        self._rng = [random.Random(r.seed) for r in self.rules]
        self._lock = threading.Lock()

    @classmethod
    def from_json(cls, text: str, clock: SimClock) -> HubFaults:
        """Rules as :meth:`FaultPlan.rules_json` wrote them.

        Raises
        ------
        FaultPlanError
            Naming what the file holds instead of a list of rules.
        """
        try:
            rules = tuple(BusRule(**{**r, "ids": tuple(r["ids"])}) for r in json.loads(text))
        except (ValueError, TypeError, KeyError) as exc:
            raise FaultPlanError(f"hub fault rules: expected a JSON list of rules, found {exc}") from exc
        return cls(rules, clock)

    def apply(self, records: bytes, size: int, id_of) -> bytes:
        """The records to forward: after drops, duplicates, corruption, held and released frames."""
        with self._lock:
            out = bytearray()
            for k in range(0, len(records), size):
                rec = records[k : k + size]
                arb = id_of(rec)
                if arb == self.clock.sync_id:
                    self.clock.tick += 1
                    out += self._release()
                out += self._one(rec, arb)
            return bytes(out)

    def _release(self) -> bytes:
        due = [r for t, r in self._held if t <= self.clock.tick]
        self._held = [(t, r) for t, r in self._held if t > self.clock.tick]
        return b"".join(due)

    def _one(self, rec: bytes, arb: int) -> bytes:
        tick = self.clock.tick
        for rule, count, rng in zip(self.rules, self.counts, self._rng, strict=True):
            if arb not in rule.ids or not rule.from_tick <= tick < rule.to_tick:
                continue
            count.matched += 1
            if rng.random() >= rule.probability:
                continue
            count.acted += 1
            if rule.kind == "drop":
                return b""
            if rule.kind == "duplicate":
                return rec + rec
            if rule.kind == "corrupt":
                return rec[:6] + bytes([rec[6] ^ CORRUPT_MASK]) + rec[7:]
            if rule.kind == "delay":
                self._held.append((tick + rule.delay_ticks, rec))
                return b""
        return rec

    def stats(self) -> list[dict]:
        with self._lock:
            return [asdict(c) | {"held": len(self._held)} for c in self.counts]
