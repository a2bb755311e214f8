"""Which nodes a lockstep plant still waits for.

A node that leaves a whole tick's wait (``lockstep_timeout_s``) unanswered is absent —
dead, stopped or cut off: the plant stops waiting for it, applies its missing-command
policy every tick at no wall-clock cost, and counts the misses. A late command of an
absent node (one for an earlier tick: a restarted node answering again) makes the plant
wait for it at the next tick; it is present again once its command for the current tick
arrives. Each absence is kept as a span of ticks for the summary; given a spool path, the
closed spans go to disk (:mod:`dcmg.runtime.chunk_spool`, a chunk of 1024 spans in RAM):
in real time every late or missing command closes a span, hundreds a second on a loaded
machine, and a list of them grew the plant by ≈ 144 B each.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field
from pathlib import Path

from dcmg.runtime.chunk_spool import ChunkSpool, SpoolColumn, SpoolError, SpoolLayout, read_chunks

SPANS = ("node_id", "from_tick", "to_tick")


class AbsenceSpoolError(SpoolError):
    """The plant's absence spool is missing, truncated or corrupt."""


LAYOUT = SpoolLayout(
    "absence spool", b"DCMGABS1", b"ABSC", tuple(SpoolColumn(c, "<i8") for c in SPANS), AbsenceSpoolError
)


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
    spool_path: str | Path | None = None
    """Where closed spans are spooled (None: kept in :attr:`spans`); an earlier process's
    spool there is set aside (``NAME.K``)."""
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
        self._spool = None if self.spool_path is None else ChunkSpool(self.spool_path, LAYOUT)
        self.kept = None if self._spool is None else self._spool.kept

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
                    self._closed(Absence(node_id, self._since.pop(k), tick))
                    self.absent[k] = False
                continue
            self.missed[k] += 1
            self.hint[k], self._heard[k] = self._heard[k], False
            if not self.absent[k]:
                self.absent[k] = True
                self._since[k] = tick

    def _closed(self, span: Absence) -> None:
        spool = self._spool
        if spool is None:
            self.spans.append(span)
            return
        for name, value in zip(SPANS, (span.node_id, span.from_tick, span.to_tick), strict=True):
            spool.blocks[name][spool.n] = value
        spool.commit(span.from_tick)

    def _spooled(self) -> list[Absence]:
        """The closed spans on disk and in the chunk being filled."""
        spool = self._spool
        if spool is None:
            return []
        columns = [spool.blocks[name][: spool.n] for name in SPANS]
        held = [Absence(int(i), int(a), int(b)) for i, a, b in zip(*columns, strict=True)]
        if not spool.ticks_written:
            return held
        on_disk = [
            Absence(int(i), int(a), int(b))
            for batch in read_chunks(spool.path, LAYOUT)
            for i, a, b in zip(*(batch.values[name] for name in SPANS), strict=True)
        ]
        return on_disk + held

    def absences(self) -> list[Absence]:
        """Every span of absence, the open ones (until the end) last."""
        opened = [Absence(self.node_ids[k], t, None) for k, t in sorted(self._since.items())]
        return [*self._spooled(), *self.spans, *opened]

    def close(self) -> None:
        """Close the spool (its last chunk written) and remove it; idempotent. Call it once
        the report is written."""
        if self._spool is not None:
            self._spool.close()
            Path(self._spool.path).unlink(missing_ok=True)

    def report(self) -> dict:
        """For the plant's report: misses per node id, spans as [id, from, to]."""
        return {
            "missed_by_node": {str(i): m for i, m in zip(self.node_ids, self.missed, strict=True)},
            "absences": [[a.node_id, a.from_tick, a.to_tick] for a in self.absences()],
        }
