"""Opening a python-can bus, with one clear error when it cannot be opened.

Every process of the microgrid opens its buses here (``can.Bus`` and python-can's normal
interface selection: arguments, then ``CAN_INTERFACE``/``CAN_CHANNEL``, then ``~/.canrc``).
What a failure looks like on a real stack, and why this module exists: SocketCAN's ``bind``
on an interface that does not exist raises ``OSError: [Errno 19] No such device``, and
python-can logs it (``Could not access SocketCAN device …``) before it raises, then warns
from the half-built bus's finaliser (``SocketcanBus was not properly shut down``). Those two
lines would come before the project's ``error: …`` line, so while a bus is being opened
python-can's log records are held back: dropped when the bus cannot be opened (the error
says the same, once), passed on unchanged when it can.
"""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from typing import TypeVar

import can

from dcmg.errors import DcmgError

#: What python-can raises for a bus it cannot open: its own errors, the OS's (no such
#: device, permission), a bad argument, a missing optional driver.
OPEN_FAILURES = (can.CanError, OSError, ValueError, ImportError)


T = TypeVar("T")


class BusOpenError(DcmgError, RuntimeError):
    """A CAN bus could not be opened; the message names the interface, the channel and
    python-can's reason."""


_OPENING = threading.Lock()
"""One bus opens at a time: the hold below changes the ``can`` logger for the process."""


class _Held(logging.Handler):
    """Keeps the records the opening thread logs, for :func:`_python_can_logs_held`; those
    of other threads (a Notifier of a bus already open) go on at once."""

    def __init__(self) -> None:
        super().__init__(logging.NOTSET)
        self.records: list[logging.LogRecord] = []
        self.thread = threading.get_ident()

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            self.records.append(record)
        elif (parent := logging.getLogger("can").parent) is not None:
            parent.handle(record)  # where it would have propagated to


@contextmanager
def _python_can_logs_held() -> Iterator[_Held]:
    """While inside, records of the ``can`` loggers go to the yielded handler only."""
    root = logging.getLogger("can")
    with _OPENING:
        held, propagate = _Held(), root.propagate
        root.addHandler(held)
        root.propagate = False
        try:
            yield held
        finally:
            root.removeHandler(held)
            root.propagate = propagate


def describe(interface: str | None, channel: str | None) -> str:
    """``'vcan0' with python-can interface 'socketcan'``, or what python-can will choose."""
    where = repr(channel) if channel is not None else "(python-can's default channel)"
    how = repr(interface) if interface is not None else "(python-can's default)"
    return f"{where} with python-can interface {how}"


def open_bus(
    interface: str | None, channel: str | None, bitrate: int | None = None, **extra: object
) -> can.BusABC:
    """``can.Bus`` with the given arguments (``None`` ones left to python-can's selection).

    Raises
    ------
    BusOpenError
        ``cannot open CAN bus 'vcan9' with python-can interface 'socketcan': [Errno 19] No
        such device`` — and nothing else on stderr.
    """
    kwargs = {
        k: v
        for k, v in {"interface": interface, "channel": channel, "bitrate": bitrate, **extra}.items()
        if v is not None
    }
    reason = None
    with _python_can_logs_held() as held:
        try:
            bus = can.Bus(**kwargs)
        except OPEN_FAILURES as exc:
            reason = str(exc) or type(exc).__name__
        if reason is not None:
            # The half-built bus lives as long as the exception's traceback does: the
            # except clause dropped its own reference, python-can's log record of the
            # failure holds another (the OSError among its arguments). Dropping the records
            # frees the bus here, so its finaliser's warning is held as well (and a cycle
            # is collected now rather than later, outside).
            held.records.clear()
            gc.collect()
    if reason is not None:
        raise BusOpenError(f"cannot open CAN bus {describe(interface, channel)}: {reason}")
    for record in held.records:
        logging.getLogger(record.name).handle(record)
    return bus


def open_all(open_one: Callable[[T], can.BusABC], items: Iterable[T]) -> list[can.BusABC]:
    """``open_one(item)`` for each item, in order. When one fails, the buses already open
    are shut down before the error goes on: a process whose second bus is missing must not
    leave its first one open (python-can would warn "… was not properly shut down" when it
    is collected, after the error was printed)."""
    opened: list[can.BusABC] = []
    try:
        for item in items:
            opened.append(open_one(item))
    except BaseException:
        for bus in opened:
            with suppress(Exception):
                bus.shutdown()
        raise
    return opened
