"""Signals of a CAN log over simulated time, for ``dcmg log plot``.

A lockstep run's wall clock says nothing about the scenario (its events land wherever the
processes happened to be), so each frame is placed at the simulated time of the PlantSync
before it: tick × control period. The period is given, or read from the log itself — the
PlantStatus frames carry the simulated time [s] at a PlantSync tick.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.runtime.log_formats import read_log


class LogSeriesError(DcmgError, ValueError):
    """A signal to plot is not in the DBC, or the log has no simulated time to plot it on."""


@dataclass(frozen=True)
class SignalSeries:
    message: str
    signal: str
    unit: str
    time_s: np.ndarray
    """Simulated time of each sample [s]."""
    values: np.ndarray


@dataclass(frozen=True)
class LogSeries:
    period_s: float
    """Control period the ticks were scaled by [s]."""
    signals: tuple[SignalSeries, ...]


def _wanted(wire: Wire, specs: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        if "." not in spec:
            raise LogSeriesError(f"log plot: expected MESSAGE.SIGNAL, found {spec!r}")
        name, sig = spec.split(".", 1)
        names = [s.name for s in wire.message(name).signals]
        if sig not in names:
            raise LogSeriesError(f"log plot: message {name} has no signal {sig!r}; it has {names}")
        out.append((name, sig))
    return out


def _period_from_status(status: list[tuple[int, float]]) -> float:
    """Period [s] from the (PlantSync tick, PlantStatus simulated time) pair of the largest
    tick, rounded to 1 µs (SimTime has 1 ms resolution; over ≥ 1000 ticks that is ≤ 1 µs)."""
    usable = [(k, t) for k, t in status if k > 0 and t > 0]
    if not usable:
        raise LogSeriesError(
            "log plot: the log has no PlantStatus after a PlantSync to read the control period from; "
            "give --period-s"
        )
    tick, sim_s = max(usable)
    return round(sim_s / tick, 6)


def signal_series(path: Path, specs: Sequence[str], period_s: float | None = None) -> LogSeries:
    """The signals ``specs`` (MESSAGE.SIGNAL) of the log at ``path`` over simulated time."""
    wire = Wire()
    wanted = _wanted(wire, specs)
    names = {name for name, _ in wanted}
    samples: dict[tuple[str, str], list[tuple[int, float]]] = {w: [] for w in wanted}
    status: list[tuple[int, float]] = []
    tick = None
    for msg in read_log(path):
        frame = wire.decode(msg)
        if frame is None:
            continue
        if frame.name == "PlantSync":
            tick = int(frame.signals["Tick"])
        elif frame.name == "PlantStatus" and tick is not None:
            status.append((tick, frame.signals["SimTime"]))
        if frame.name in names and tick is not None:
            for name, sig in wanted:
                if name == frame.name:
                    samples[(name, sig)].append((tick, frame.signals[sig]))
    if tick is None:
        raise LogSeriesError(f"log plot: {path} has no PlantSync frame, so no simulated time to plot on")
    period = period_s if period_s is not None else _period_from_status(status)
    return LogSeries(
        period_s=period,
        signals=tuple(
            SignalSeries(
                message=name,
                signal=sig,
                unit=wire.message(name).get_signal_by_name(sig).unit or "",
                time_s=np.array([k for k, _ in samples[(name, sig)]], dtype=float) * period,
                values=np.array([v for _, v in samples[(name, sig)]], dtype=float),
            )
            for name, sig in wanted
        ),
    )
