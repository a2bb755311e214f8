"""Keeping idle CPUs out of deep sleep while a run goes: the kernel's CPU latency QoS request.

An idle CPU enters an idle state (on a virtual machine it halts and the host deschedules
the virtual CPU), and a process woken on it waits until the CPU is back. A tick of a run is
a chain of such wake-ups (the plant's frames wake the hub, the hub wakes the nodes, their
commands wake the hub and then the plant), so the idle states' exit latency is paid several
times a tick. Linux lets a process ask that no CPU enter an idle state slower to leave than
N µs (``/dev/cpu_dma_latency``, the PM QoS CPU latency interface): the request holds while
the file stays open and ends when it is closed, also when the process dies. Real-time
test tools hold it at 0 (``cyclictest`` does by default); with 0 an idle CPU polls instead
of halting.

Measured on this project's 2-core virtual machine (``benchmarks/wakeup.py``): a round trip
between two processes on different CPUs 97 µs p50 / 233 µs p99 with idle CPUs halting,
18 / 47 µs while 0 is held. The price is power: the CPUs do not sleep while the run goes.
Writing the file needs root (the device is mode 0600) or a udev rule that opens it to a
group.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from types import TracebackType

from dcmg.errors import DcmgError

DEVICE = Path("/dev/cpu_dma_latency")
"""The kernel's CPU latency QoS interface (the name is historical)."""
MAX_LATENCY_US = 2_000_000_000
"""The largest request the interface takes [µs] (a signed 32-bit value)."""


class CpuLatencyRefused(DcmgError, PermissionError):
    """The OS does not take the CPU latency request (no such interface, or no right to it)."""


class CpuLatencyRequest:
    """A held CPU latency request of ``latency_us`` [µs]: :meth:`close` (or leaving the
    ``with`` block) ends it."""

    def __init__(self, latency_us: int, device: Path = DEVICE) -> None:
        """Raises :class:`CpuLatencyRefused` naming the device and the reason, and
        :class:`DcmgError` for a value outside 0 … :data:`MAX_LATENCY_US`."""
        if not 0 <= latency_us <= MAX_LATENCY_US:
            raise DcmgError(f"--cpu-latency-us: expected 0 … {MAX_LATENCY_US}, found {latency_us}")
        self.latency_us = latency_us
        self.device = device
        try:
            self._fd: int | None = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            raise CpuLatencyRefused(
                f"CPU latency request of {latency_us} µs: cannot open {device} ({exc.strerror}); it "
                "needs Linux and root, or a udev rule giving this user write access"
            ) from None
        try:
            os.write(self._fd, struct.pack("=i", latency_us))
        except OSError as exc:
            self.close()
            raise CpuLatencyRefused(
                f"CPU latency request of {latency_us} µs: {device} refused it ({exc.strerror})"
            ) from None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        """End the request (closing the file is how the interface is told)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> CpuLatencyRequest:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def check_request(latency_us: int | None, device: Path = DEVICE) -> None:
    """Raise what :class:`CpuLatencyRequest` would for ``latency_us`` (None: nothing asked
    for, nothing to check): a run refuses an explicit request it cannot hold before anything
    starts (the request is taken and released at once)."""
    if latency_us is not None:
        CpuLatencyRequest(latency_us, device).close()


def request_for_run(
    mode: str, latency_us: int | None, allowed: bool = True, device: Path = DEVICE
) -> tuple[CpuLatencyRequest | None, str]:
    """The request a run holds, and what to say of it. ``allowed`` False: none.
    ``latency_us`` None: the default, 0 µs in real time if the OS takes it (otherwise none,
    and the reason said), none in lockstep (its ticks wait for each other, not for a
    clock); a value: that request, or :class:`CpuLatencyRefused`."""
    if not allowed or (latency_us is None and mode != "realtime"):
        return None, "not requested"
    if latency_us is not None:
        return CpuLatencyRequest(latency_us, device), f"{latency_us} µs held"
    try:
        return CpuLatencyRequest(0, device), "0 µs held (the real-time default)"
    except CpuLatencyRefused as exc:
        return None, f"not held: {exc}"
