"""The node's inputs with their age: the latest measurement, the plant's tick count, and the
consensus values by sender and by round.

Ticks and rounds here are full values: the wire carries only their low bits, and
:mod:`dcmg.contract.secoc` rebuilds them when it authenticates the frame."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple


class Received(NamedTuple):
    """One consensus value and when this node received it [s, node time] (a tuple: cheap to
    make, as one is for every consensus frame)."""

    value: float
    received_s: float


class Measurement(NamedTuple):
    """The latest sample of the node's PCC: voltage [V], converter current [A], the plant's
    tick it belongs to, and when it was received [s, node time] (a tuple: one is made every
    tick)."""

    V_V: float
    I_A: float
    tick: int
    received_s: float


@dataclass
class PlantTick:
    """The plant's tick number: of the latest authenticated measurement, or of PlantSync
    (which carries it in full) if that is newer."""

    value: int = 0
    synced: int = 0

    def update(self, tick: int) -> int:
        self.value = tick
        return self.value

    def sync(self, tick: int) -> None:
        self.synced = max(self.synced, tick)

    @property
    def reference(self) -> int:
        """The tick the next measurement should carry, as well as this node knows it."""
        return max(self.value, self.synced)


ROUNDS_KEPT = 4
"""Consensus rounds kept per sender (older ones are dropped): enough for the frames of the
previous round that arrive after the next one."""
SEQ_MODULO = 16
"""The consensus frame's Seq is the round number modulo this (its low 4 bits)."""


@dataclass
class ConsensusInbox:
    """Consensus values: the latest heard from each neighbour (for its age and for real
    time), and the last few rounds by Seq (for lockstep, this node's own included)."""

    latest: dict[int, Received] = field(default_factory=dict)
    rounds: dict[int, dict[int, Received]] = field(default_factory=dict)
    """sender → Seq → value."""
    since_s: float = 0.0
    """When this node began to listen to its neighbours (its gains' activation) [s, node
    time]: a neighbour never heard has been silent since then, not forever. A lockstep
    node so waits for the first round's values like any other (with "never heard" counted
    as stale, the first consensus tick ran without a neighbour whose frame was merely late,
    and two lockstep runs differed)."""

    def heard(self, sender: int, seq: int, inp: Received) -> None:
        """A neighbour's frame: its latest value and its value of round ``seq``."""
        self.latest[sender] = inp
        self.remember(sender, seq, inp)

    def remember(self, sender: int, seq: int, inp: Received) -> None:
        rounds = self.rounds.setdefault(sender, {})
        rounds[seq] = inp
        for old in [q for q in rounds if (seq - q) % SEQ_MODULO > ROUNDS_KEPT]:
            del rounds[old]

    def round(self, seq: int) -> dict[int, Received]:
        """Every sender's value of round ``seq`` that is in."""
        return {j: r[seq] for j, r in self.rounds.items() if seq in r}

    def has(self, sender: int, seq: int) -> bool:
        return seq in self.rounds.get(sender, {})

    def age_s(self, sender: int, now_s: float) -> float:
        """How long ago ``sender`` was last heard, or since :attr:`since_s` if never [s]."""
        heard = self.latest.get(sender)
        return now_s - (heard.received_s if heard else self.since_s)
