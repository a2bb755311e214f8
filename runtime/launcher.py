"""The launcher and supervisor of a virtual microgrid run.

Starts, as separate OS processes: the loopback hub (when that transport is chosen), one
``dcmg node`` per DG and one ``dcmg plant``; logs every frame of both buses to a candump
file with python-can's writer; watches the processes — a process that dies early is
reported with its exit code, everything else is stopped and the run fails; Ctrl-C stops
everything. No process outlives the launcher.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

from dcmg.errors import DcmgError


class RunFailed(DcmgError, RuntimeError):
    """A process of the virtual microgrid died or the run could not start."""


@dataclass(frozen=True)
class BusSetup:
    """How every process opens its two buses (python-can arguments)."""

    interface: str = "dcmg-loopback"
    can_channel: str | None = None
    hil_channel: str | None = None
    bitrate: int | None = None

    def args(self) -> list[str]:
        out = ["--interface", self.interface]
        if self.can_channel:
            out += ["--channel", self.can_channel]
        if self.hil_channel and self.hil_channel != self.can_channel:
            out += ["--hil-channel", self.hil_channel]
        if self.bitrate:
            out += ["--bitrate", str(self.bitrate)]
        return out

    def channels(self) -> list[str]:
        return [c for c in dict.fromkeys([self.hil_channel, self.can_channel]) if c]


@dataclass
class Supervisor:
    """Owns the child processes of a run."""

    run_dir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.run_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        proc._dcmg_log = log  # type: ignore[attr-defined]
        self.procs[name] = proc
        return proc

    def dead(self, except_: set[str] = frozenset()) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if n not in except_ and p.poll() is not None]

    def stop_all(self, grace_s: float = 5.0, only: set[str] | None = None) -> None:
        """Stop the processes (all, or those named in ``only``): SIGTERM, then SIGKILL."""
        procs = {n: p for n, p in self.procs.items() if only is None or n in only}
        for p in procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        end = time.monotonic() + grace_s
        for p in procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, end - time.monotonic()))
        for p in procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            p._dcmg_log.close()  # type: ignore[attr-defined]

    def tail(self, name: str, lines: int = 8) -> str:
        path = self.run_dir / f"{name}.log"
        try:
            return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return ""


def default_loopback(run_dir: Path) -> tuple[BusSetup, Path]:
    """Two loopback channels in a short temporary folder (unix socket paths are limited)."""
    sock_dir = Path(tempfile.mkdtemp(prefix="dcmg-"))
    return BusSetup("dcmg-loopback", str(sock_dir / "can.sock"), str(sock_dir / "hil.sock")), sock_dir


def run_microgrid(
    *,
    grid_spec: str | None,
    gains_dir: Path,
    scenario: str,
    run_dir: Path,
    node_ids: list[int],
    buses: BusSetup | None = None,
    mode: str = "lockstep",
    time_scale: float = 1.0,
    duration_s: float | None = None,
    kill_node_after_s: tuple[int, float] | None = None,
    recording_id: str | None = None,
) -> dict:
    """Run one virtual microgrid to completion; returns what the plant reported.

    ``kill_node_after_s = (id, seconds)`` kills that node's process mid-run (for tests of
    the supervisor).

    Raises
    ------
    RunFailed
        Naming the process that died and its exit code.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    parts = run_dir / "rrd_parts"
    parts.mkdir(exist_ok=True)
    rec_args = ["--recording-id", recording_id] if recording_id else []
    sock_dir = None
    if buses is None:
        buses, sock_dir = default_loopback(run_dir)
    sup = Supervisor(run_dir)
    py = [sys.executable, "-m"]
    logger = notifier = None
    log_buses: list[can.BusABC] = []
    try:
        if buses.interface == "dcmg-loopback":
            sup.start("hub", [*py, "dcmg.runtime.loopback", *buses.channels()])
        for ch in buses.channels():
            log_buses.append(
                can.Bus(interface=buses.interface, channel=ch, connect_timeout=10.0)
                if buses.interface == "dcmg-loopback"
                else can.Bus(interface=buses.interface, channel=ch)
            )
        logger = can.Logger(str(run_dir / "can.log"))
        notifier = can.Notifier(log_buses, [logger], timeout=0.05)
        for i in node_ids:
            sup.start(
                f"node{i}",
                [
                    *py,
                    "dcmg",
                    "node",
                    "--id",
                    str(i),
                    "--gains",
                    str(gains_dir / f"node{i}.json"),
                    "--mode",
                    mode,
                    "--time-scale",
                    str(time_scale),
                    *buses.args(),
                    *([*rec_args, "--rrd", str(parts / f"node{i}.rrd")] if recording_id else []),
                ],
            )
        plant_argv = [
            *py,
            "dcmg",
            "plant",
            *([grid_spec] if grid_spec else []),
            "--scenario",
            scenario,
            "--mode",
            mode,
            "--time-scale",
            str(time_scale),
            "--out",
            str(run_dir),
            *buses.args(),
        ]
        if duration_s is not None:
            plant_argv += ["--duration", str(duration_s)]
        if recording_id:
            plant_argv += [*rec_args, "--rrd", str(parts / "plant.rrd")]
        plant = sup.start("plant", plant_argv)
        t0 = time.monotonic()
        killed = False
        while plant.poll() is None:
            time.sleep(0.05)
            if kill_node_after_s and not killed and time.monotonic() - t0 > kill_node_after_s[1]:
                sup.procs[f"node{kill_node_after_s[0]}"].kill()
                killed = True
            dead = sup.dead(except_={"plant"})
            if dead:
                name, code = dead[0]
                raise RunFailed(f"{name} exited with code {code} during the run:\n{sup.tail(name)}")
        if plant.returncode != 0:
            raise RunFailed(f"plant exited with code {plant.returncode}:\n{sup.tail('plant')}")
        return {"wall_s": time.monotonic() - t0}
    finally:
        # Nodes and plant first, then the logger, the hub last: nobody loses its bus early.
        sup.stop_all(only={n for n in sup.procs if n != "hub"})
        if notifier is not None:
            notifier.stop()
        if logger is not None:
            logger.stop()
        for b in log_buses:
            with contextlib.suppress(Exception):
                b.shutdown()
        sup.stop_all()
        if sock_dir is not None:
            with contextlib.suppress(OSError):
                for p in sock_dir.iterdir():
                    p.unlink()
                sock_dir.rmdir()
