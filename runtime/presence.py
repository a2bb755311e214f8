"""Which nodes a lockstep plant still waits for.

A node that leaves a whole tick's wait (``lockstep_timeout_s``) unanswered is absent —
dead, stopped or cut off: the plant stops waiting for it, applies its missing-command
policy every tick at no wall-clock cost, and counts the misses. A late command of an
absent node (one for an earlier tick: a restarted node answering again) makes the plant
wait for it at the next tick; it is present again once its command for the current tick
arrives. Each absence is kept as a span of ticks for the summary.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Absence:
    """Node ``node_id`` sent no command in time from tick ``from_tick`` to ``to_tick`` (excl.;
    None: until the end of the run)."""

    node_id: int
    from_tick: int
    to_tick: int | None


@dataclass
class Presence:
    """Per node (by column index): absent or not, commands missed, spans of absence."""

    node_ids: tuple[int, ...]
    absent: list[bool] = field(init=False)
    hint: list[bool] = field(init=False)
    """Absent, but a late command of it came: waited for at the next tick."""
    missed: list[int] = field(init=False)
    spans: list[Absence] = field(init=False, default_factory=list)
    _since: dict[int, int] = field(init=False, default_factory=dict)
    _heard: list[bool] = field(init=False)

    def __post_init__(self) -> None:
        self.absent = [False] * len(self.node_ids)
        self.hint = [False] * len(self.node_ids)
        self._heard = [False] * len(self.node_ids)
        self.missed = [0] * len(self.node_ids)

    def complete(self, got: Container[int]) -> bool:
        """Every node the plant still waits for has answered."""
        return all(k in got or (gone and not self.hint[k]) for k, gone in enumerate(self.absent))

    def heard(self, k: int) -> None:
        """A command of node column ``k`` arrived for an earlier tick: if it is absent, wait for it
        again from the next tick on (it stays absent should it not answer in time)."""
        self._heard[k] = self.absent[k]

    def update(self, tick: int, got: Container[int]) -> None:
        """After tick ``tick``'s wait: who answered (column indices in ``got``)."""
        for k, node_id in enumerate(self.node_ids):
            if k in got:
                if self.absent[k]:
                    self.spans.append(Absence(node_id, self._since.pop(k), tick))
                    self.absent[k] = False
                continue
            self.missed[k] += 1
            self.hint[k], self._heard[k] = self._heard[k], False
            if not self.absent[k]:
                self.absent[k] = True
                self._since[k] = tick

    def absences(self) -> list[Absence]:
        """Every span of absence, the open ones (until the end) last."""
        return [*self.spans, *(Absence(self.node_ids[k], t, None) for k, t in sorted(self._since.items()))]

    def report(self) -> dict:
        """For the plant's report: misses per node id, spans as [id, from, to]."""
        return {
            "missed_by_node": {str(i): m for i, m in zip(self.node_ids, self.missed, strict=True)},
            "absences": [[a.node_id, a.from_tick, a.to_tick] for a in self.absences()],
        }
