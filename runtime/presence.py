"""Which nodes a lockstep plant still waits for.

A node that leaves a whole tick's wait (``lockstep_timeout_s``) unanswered is absent —
dead, stopped or cut off: the plant stops waiting for it, applies its missing-command
policy every tick, and counts the misses. Every :data:`PROBE_EVERY` ticks the plant
looks for absent nodes for :data:`PROBE_S` (a dead node costs that much wall time per
probe, nothing in between); a node is present again as soon as a command of it for the
current tick arrives (a restarted node rejoins by answering the measurements). Each
absence is kept as a span of ticks for the summary.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field

#: Ticks between two looks for absent nodes.
PROBE_EVERY = 10
#: How long one look waits for absent nodes' commands [s, wall clock].
PROBE_S = 0.005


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
    missed: list[int] = field(init=False)
    spans: list[Absence] = field(init=False, default_factory=list)
    _since: dict[int, int] = field(init=False, default_factory=dict)

    def __post_init__(self) -> None:
        self.absent = [False] * len(self.node_ids)
        self.missed = [0] * len(self.node_ids)

    def complete(self, got: Container[int]) -> bool:
        """Every node the plant still waits for has answered."""
        return all(k in got or gone for k, gone in enumerate(self.absent))

    def probe_s(self, tick: int, got: Container[int]) -> float:
        """How long tick ``tick`` looks for absent nodes that have not answered [s]."""
        if tick % PROBE_EVERY or all(k in got or not gone for k, gone in enumerate(self.absent)):
            return 0.0
        return PROBE_S

    def update(self, tick: int, got: Container[int]) -> None:
        """After tick ``tick``'s wait: who answered (column indices in ``got``)."""
        for k, node_id in enumerate(self.node_ids):
            if k in got:
                if self.absent[k]:
                    self.spans.append(Absence(node_id, self._since.pop(k), tick))
                    self.absent[k] = False
                continue
            self.missed[k] += 1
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
