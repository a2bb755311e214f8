"""The launcher and supervisor of a virtual microgrid run.

Starts, as separate OS processes: the loopback hub (when that transport is chosen), one
``dcmg node`` per DG and one ``dcmg plant``; logs every frame of both buses to a candump
file with python-can's writer; watches the processes — a process that dies early is
reported with its exit code, everything else is stopped and the run fails; Ctrl-C stops
everything. No process outlives the launcher. Afterwards it reads what every process
reported (:mod:`dcmg.runtime.run_result`), exports the log as ASC/BLF and merges the
processes' recordings into ``run.rrd``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can

from dcmg.contract.gainfile import GainSet
from dcmg.contract.secrets import installation_secret, new_secret_file
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid, resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.can_log import HIL, MICROGRID, SHARED, export_vector_logs, vector_channels
from dcmg.runtime.gain_files import control_period_s, load_gain_dir
from dcmg.runtime.loopback import channel_label
from dcmg.runtime.run_result import RunFolder, RunResult, read_run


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

    def label(self, channel: str) -> str:
        """The name this channel's frames carry in the CAN log."""
        return channel_label(channel) if self.interface == "dcmg-loopback" else channel

    def roles(self) -> dict[str, str]:
        """Bus label in the CAN log → the bus's role."""
        hil = self.hil_channel or self.can_channel
        if hil == self.can_channel:
            return {self.label(hil): SHARED} if hil else {}
        return {
            **({self.label(self.can_channel): MICROGRID} if self.can_channel else {}),
            **({self.label(hil): HIL} if hil else {}),
        }

    def open(self, channel: str) -> can.BusABC:
        """A bus of this setup for the launcher's own logger.

        Raises
        ------
        RunFailed
            Naming the interface, the channel and python-can's reason.
        """
        try:
            if self.interface == "dcmg-loopback":
                return can.Bus(interface=self.interface, channel=channel, connect_timeout=10.0)
            return can.Bus(interface=self.interface, channel=channel)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise RunFailed(
                f"cannot open CAN bus {channel!r} with python-can interface {self.interface!r}: {exc}"
            ) from exc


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

    def stop_all(self, grace_s: float = 30.0, only: set[str] | None = None) -> None:
        """Stop the processes (all, or those named in ``only``): SIGTERM, then SIGKILL after
        ``grace_s`` — long enough for a node to write its report and recording on a loaded
        machine (a killed node reports nothing)."""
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


def default_loopback() -> tuple[BusSetup, Path]:
    """Two loopback channels in a short temporary folder (unix socket paths are limited)."""
    sock_dir = Path(tempfile.mkdtemp(prefix="dcmg-"))
    return BusSetup("dcmg-loopback", str(sock_dir / "can.sock"), str(sock_dir / "hil.sock")), sock_dir


@dataclass(frozen=True)
class RunPlan:
    """What to run: resolved and checked before any process starts."""

    grid_spec: str | None
    grid: Grid
    gains_dir: Path
    gains: tuple[GainSet, ...]
    control_period_s: float
    scenario: str
    folder: RunFolder
    buses: BusSetup
    mode: str
    time_scale: float
    duration_s: float | None
    recording_id: str | None
    secret_file: Path
    """The installation secret every process of the run shares (a fresh one per run unless
    the caller names one)."""

    def node_argv(self, node_id: int) -> list[str]:
        rec = (
            ["--recording-id", self.recording_id, "--rrd", str(self.folder.node_rrd(node_id))]
            if self.recording_id
            else []
        )
        trust = self.gains_dir / "trust.pub"  # written by `dcmg design --signing-key`
        signed = ["--trust", str(trust)] if trust.is_file() else []
        return [
            *(sys.executable, "-m", "dcmg", "node", "--id", str(node_id)),
            *("--gains", str(self.gains_dir / f"node{node_id}.json")),
            *("--mode", self.mode, "--time-scale", str(self.time_scale)),
            *("--report", str(self.folder.node_report(node_id))),
            *("--secret-file", str(self.secret_file)),
            *signed,
            *self.buses.args(),
            *rec,
        ]

    def plant_argv(self) -> list[str]:
        argv = [sys.executable, "-m", "dcmg", "plant", *([self.grid_spec] if self.grid_spec else [])]
        argv += ["--gains", str(self.gains_dir), "--scenario", self.scenario]
        argv += ["--mode", self.mode, "--time-scale", str(self.time_scale), "--out", str(self.folder.path)]
        argv += ["--secret-file", str(self.secret_file), *self.buses.args()]
        if self.duration_s is not None:
            argv += ["--duration", str(self.duration_s)]
        if self.recording_id:
            argv += ["--recording-id", self.recording_id, "--rrd", str(self.folder.rrd_parts / "plant.rrd")]
        return argv

    def hub_argv(self) -> list[str]:
        return [
            *(sys.executable, "-m", "dcmg.runtime.loopback", *self.buses.channels()),
            *("--stats", str(self.folder.hub_stats)),
        ]


def run_microgrid(
    *,
    grid_spec: str | None,
    gains_dir: Path,
    scenario: str,
    run_dir: Path,
    buses: BusSetup | None = None,
    mode: str = "lockstep",
    time_scale: float = 1.0,
    duration_s: float | None = None,
    kill_node_after_s: tuple[int, float] | None = None,
    recording_id: str | None = None,
    bitrate_bps: int = 500_000,
    on_buses: Callable[[BusSetup], None] | None = None,
    secret_file: Path | None = None,
) -> RunResult:
    """Run one virtual microgrid to completion; returns what every process reported.

    ``bitrate_bps`` is the nominal bitrate of the bus-load figures. ``on_buses`` is told the
    buses once they are up (before any node starts), e.g. to say where to attach a logger.
    ``secret_file`` is the installation secret; without one the run makes its own, fresh,
    in the run folder (``secret``, mode 0600). ``kill_node_after_s = (id, seconds)`` kills that node's process mid-run (for tests of
    the supervisor).

    Raises
    ------
    RunFailed
        Naming the process that died and its exit code, or the bus that would not open.
    """
    grid = resolve_grid(grid_spec)
    gains = load_gain_dir(grid, gains_dir)
    period_s = control_period_s(grid, gains)  # refuse a mismatch before anything starts
    full = load_scenario(scenario)
    sock_dir = None
    if buses is None:
        buses, sock_dir = default_loopback()
    elif not buses.channels():
        raise RunFailed(
            f"python-can interface {buses.interface!r}: expected a microgrid bus channel "
            "(--channel, e.g. vcan1), found none"
        )
    folder = RunFolder(run_dir)
    if secret_file is not None:
        installation_secret(str(secret_file))  # a bad secret fails before any process starts
    plan = RunPlan(
        *(grid_spec, grid, gains_dir, gains, period_s, scenario, folder, buses),
        *(mode, time_scale, duration_s, recording_id, secret_file or folder.secret),
    )
    try:
        _launch(plan, kill_node_after_s, on_buses)
    finally:
        if sock_dir is not None:
            with contextlib.suppress(OSError):
                for p in sock_dir.iterdir():
                    p.unlink()
                sock_dir.rmdir()
    full = load_scenario(scenario)
    result = read_run(
        plan.folder,
        grid=grid,
        scenario=full.truncated(duration_s) if duration_s is not None else full,
        gains=gains,
        control_period_s=period_s,
        roles=buses.roles(),
        bitrate_bps=bitrate_bps,
        hub=buses.interface == "dcmg-loopback",
    )
    _finish(plan, result, bitrate_bps)
    return result


def _launch(
    plan: RunPlan,
    kill_node_after_s: tuple[int, float] | None,
    on_buses: Callable[[BusSetup], None] | None,
) -> None:
    """Start the hub, the logger, the nodes and the plant; supervise until the plant ends."""
    buses, folder = plan.buses, plan.folder
    log_buses: list[can.BusABC] = []
    if buses.interface != "dcmg-loopback":  # a bus that will not open fails before any file is made
        log_buses = [buses.open(ch) for ch in buses.channels()]
    folder.path.mkdir(parents=True, exist_ok=True)
    if plan.secret_file == folder.secret:  # the run's own: fresh every time
        folder.secret.unlink(missing_ok=True)
        new_secret_file(folder.secret)
    sup = Supervisor(folder.path)
    logger = notifier = None
    try:
        if buses.interface == "dcmg-loopback":
            sup.start("hub", plan.hub_argv())
            log_buses = [buses.open(ch) for ch in buses.channels()]
        if plan.recording_id:
            folder.rrd_parts.mkdir(exist_ok=True)
        logger = can.Logger(str(folder.can_log))
        notifier = can.Notifier(log_buses, [logger], timeout=0.05)
        if on_buses is not None:
            on_buses(buses)
        for i in plan.grid.dg_ids:
            sup.start(f"node{i}", plan.node_argv(i))
        _supervise(sup, sup.start("plant", plan.plant_argv()), kill_node_after_s)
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


def _supervise(sup: Supervisor, plant: subprocess.Popen, kill_node_after_s: tuple[int, float] | None) -> None:
    t0 = time.monotonic()
    killed = False
    while plant.poll() is None:
        time.sleep(0.05)  # polling the children's exit status, not synchronising with them
        if kill_node_after_s and not killed and time.monotonic() - t0 > kill_node_after_s[1]:
            sup.procs[f"node{kill_node_after_s[0]}"].kill()
            killed = True
        dead = sup.dead(except_={"plant"})
        if dead:
            name, code = dead[0]
            raise RunFailed(f"{name} exited with code {code} during the run:\n{sup.tail(name)}")
    if plant.returncode != 0:
        raise RunFailed(f"plant exited with code {plant.returncode}:\n{sup.tail('plant')}")


def _finish(plan: RunPlan, result: RunResult, bitrate_bps: int) -> None:
    """The log as ASC/BLF; with a recording, the bus statistics and topologies joined to the
    processes' recordings in ``run.rrd`` (with its blueprint ``run.rbl``)."""
    export_vector_logs(plan.folder.can_log, vector_channels(plan.buses.roles()))
    if plan.recording_id:
        from dcmg.runtime.recording import merge, record_bus_and_topology

        record_bus_and_topology(
            plan.folder.rrd_parts / "bus.rrd", plan.recording_id, result, plan.folder.can_log, bitrate_bps
        )
        merge(sorted(plan.folder.rrd_parts.glob("*.rrd")), plan.folder.run_rrd, plan.recording_id)
