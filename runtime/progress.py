"""Progress a user sees on a terminal: the run's simulated time as the plant reports it, and
each post-processing step by name. Nothing at all when stderr is not a terminal (CI, pipes,
log files), so scripted output stays what it was.

The run's bar follows the PlantStatus frames (simulated time [s], every 100 ms of it) on the
microgrid bus through a client of its own: it reads what the plant says, not a guess.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

import can
from tqdm import tqdm

from dcmg.contract.wire import Wire
from dcmg.runtime.bus_open import BusOpenError, open_bus


def on_terminal() -> bool:
    return sys.stderr.isatty()


class RunProgress(can.Listener):
    """A bar of simulated seconds out of ``duration_s`` while a run goes (a context manager;
    :meth:`watch` attaches it to the run's microgrid bus once that exists)."""

    def __init__(self, duration_s: float, enabled: bool | None = None) -> None:
        self.duration_s = duration_s
        self.enabled = on_terminal() if enabled is None else enabled
        self._wire = Wire()
        self._status_id = self._wire.frame_id("PlantStatus")
        self._bar: tqdm | None = None
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None

    def __enter__(self) -> RunProgress:
        return self

    @property
    def shown_s(self) -> float | None:
        """The simulated time the bar shows [s]; None when no bar is shown."""
        return None if self._bar is None else float(self._bar.n)

    def after(self, announce: Callable) -> Callable:
        """An ``on_buses`` callback for the launcher: ``announce(buses)``, then :meth:`watch`
        the microgrid bus of that setup."""

        def on_buses(buses) -> None:
            announce(buses)
            self.watch(buses.interface, buses.can_channel)

        return on_buses

    def watch(self, interface: str, channel: str | None) -> None:
        """Follow the PlantStatus frames on this bus (python-can arguments)."""
        if not self.enabled:
            return
        try:
            self._bus = open_bus(interface, channel)
        except BusOpenError:
            return  # the bar is a courtesy: a run goes on without it
        self._bus.set_filters([{"can_id": self._status_id, "can_mask": 0x7FF, "extended": False}])
        self._bar = tqdm(
            total=self.duration_s, unit="s", desc="run (simulated time)", file=sys.stderr, leave=True
        )
        self._bar.bar_format = (
            "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s [{elapsed}<{remaining}]"
        )
        self._notifier = can.Notifier(self._bus, [self], timeout=0.2)

    def on_message_received(self, msg: can.Message) -> None:
        frame = self._wire.decode(msg) if msg.arbitration_id == self._status_id else None
        if frame is not None and self._bar is not None:
            self._bar.update(min(frame.signals["SimTime"], self.duration_s) - self._bar.n)

    def __exit__(self, *_exc) -> None:
        if self._notifier is not None:
            self._notifier.stop()
        if self._bus is not None:
            with contextlib.suppress(can.CanError, OSError):
                self._bus.shutdown()
        if self._bar is not None:
            self._bar.close()


@contextlib.contextmanager
def step(name: str) -> Iterator[None]:
    """``name …`` then ``done in N s`` on a terminal around one post-processing step."""
    if not on_terminal():
        yield
        return
    with tqdm(total=1, desc=name, file=sys.stderr, bar_format="{desc} … {elapsed}", leave=True) as bar:
        yield
        bar.update(1)
