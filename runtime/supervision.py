"""What the launcher's supervision did during a run: deaths, restarts, executed faults.

Kept as it happens (:class:`SupervisionLog`) and written as ``supervision.json``
(:class:`SupervisionReport`), which the run's summary reads.
"""

from __future__ import annotations

import signal
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Death:
    """``process`` ended with ``code`` at simulated tick ``tick``; ``asked``: by a fault event."""

    process: str
    code: int
    tick: int
    asked: bool = False


@dataclass(frozen=True)
class Restart:
    process: str
    tick: int
    asked: bool = False


@dataclass(frozen=True)
class ActionDone:
    """A process fault: due at ``due_tick``, executed when the launcher saw ``tick``."""

    kind: str
    process: str
    due_tick: int
    tick: int
    stop_wall_s: float = 0.0


@dataclass(frozen=True)
class InjectionDone:
    label: str
    tick: int
    frames: int


@dataclass(frozen=True)
class SupervisionReport:
    deaths: tuple[Death, ...] = ()
    restarts: tuple[Restart, ...] = ()
    actions: tuple[ActionDone, ...] = ()
    injections: tuple[InjectionDone, ...] = ()
    gone: tuple[str, ...] = ()
    """Processes that died and were not restarted."""
    interrupted: str | None = None
    """The signal that stopped the run (e.g. ``SIGTERM``), None if it ran to its end."""
    plant_code: int | None = None
    problems: tuple[str, ...] = ()
    cpu_s: float | None = None
    """The launcher's CPU time while the run's processes ran [s]: its supervision and tick
    watch, and on other interfaces than the loopback its logger client (on the loopback the
    hub captures the buses; the CAN log is written from that afterwards, not counted here)."""
    cpu_latency: str = ""
    """The CPU latency QoS request the launcher held while the processes ran
    (:mod:`dcmg.runtime.cpu_latency`): ``"0 µs held …"``, ``"not requested"``, ``"not held: …"``."""

    @classmethod
    def from_dict(cls, data: dict) -> SupervisionReport:
        return cls(
            deaths=tuple(Death(**d) for d in data["deaths"]),
            restarts=tuple(Restart(**r) for r in data["restarts"]),
            actions=tuple(ActionDone(**a) for a in data["actions"]),
            injections=tuple(InjectionDone(**i) for i in data["injections"]),
            gone=tuple(str(g) for g in data["gone"]),
            interrupted=data["interrupted"],
            plant_code=data["plant_code"],
            problems=tuple(str(p) for p in data["problems"]),
            cpu_s=None if data.get("cpu_s") is None else float(data["cpu_s"]),
            cpu_latency=str(data.get("cpu_latency", "")),
        )


@dataclass
class SupervisionLog:
    """The launcher's running account; ``restart_limit`` restarts per node at most."""

    restart_limit: int = 0
    deaths: list[Death] = field(default_factory=list)
    restarts: list[Restart] = field(default_factory=list)
    actions: list[ActionDone] = field(default_factory=list)
    injections: list[InjectionDone] = field(default_factory=list)
    gone: set[str] = field(default_factory=set)
    interrupted: int | None = None
    plant_code: int | None = None
    problems: list[str] = field(default_factory=list)
    cpu_s: float | None = None
    """The launcher's CPU time over the run [s] (set when the processes have stopped)."""

    def death(self, process: str, code: int, tick: int, asked: bool = False) -> None:
        self.deaths.append(Death(process, code, tick, asked))
        self.gone.add(process)

    def may_restart(self, process: str) -> bool:
        used = sum(1 for r in self.restarts if r.process == process and not r.asked)
        return process.startswith("node") and used < self.restart_limit

    def restarted(self, process: str, tick: int, asked: bool = False) -> None:
        self.restarts.append(Restart(process, tick, asked))
        self.gone.discard(process)

    def report(self) -> SupervisionReport:
        return SupervisionReport(
            deaths=tuple(self.deaths),
            restarts=tuple(self.restarts),
            actions=tuple(self.actions),
            injections=tuple(self.injections),
            gone=tuple(sorted(self.gone)),
            interrupted=None if self.interrupted is None else signal.Signals(self.interrupted).name,
            plant_code=self.plant_code,
            problems=tuple(self.problems),
            cpu_s=self.cpu_s,
        )
