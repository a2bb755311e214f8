"""The launcher and supervisor of a virtual microgrid run.

Starts, as separate OS processes: the loopback hub (when that transport is chosen), one
``dcmg node`` per DG and one ``dcmg plant``; logs every frame of both buses to a candump
file with python-can's writer; watches the processes — a process that dies early is
restarted by policy (or the run goes on without it), the plant's death ends the run;
the scenario's fault events are executed at their simulated times; SIGTERM/SIGINT stop
everything and flush the logs. No process outlives the launcher (process groups and
PDEATHSIG). Afterwards it reads what every process
reported (:mod:`dcmg.runtime.run_result`), exports the log as ASC/BLF and merges the
processes' recordings into ``run.rrd``.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import heapq
import json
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

from dcmg.atomic import open_atomic, write_atomic
from dcmg.contract.bus import accept_only
from dcmg.contract.gainfile import GainSet
from dcmg.contract.secrets import installation_secret, new_secret_file
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid, resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.bus_open import BusOpenError, open_all, open_bus
from dcmg.runtime.can_log import (
    HIL,
    MICROGRID,
    SHARED,
    export_and_window,
    export_vector_logs,
    vector_channels,
)
from dcmg.runtime.cpu_latency import check_request, request_for_run
from dcmg.runtime.fault_injection import FaultPlan, ProcessAction, fault_plan
from dcmg.runtime.gain_files import control_period_s, load_gain_dir
from dcmg.runtime.injector import Injector, TickWatch
from dcmg.runtime.loopback import LoopbackBus, candump_lines, capture_path, channel_label
from dcmg.runtime.priority import ROLE_PRIORITY_OFFSET, PriorityRefused, check_priority
from dcmg.runtime.run_result import RunFolder, RunFolderError, RunResult, read_run
from dcmg.runtime.supervision import ActionDone, SupervisionLog, SupervisionReport
from dcmg.runtime.tick_counter import TickReader


class RunFailed(DcmgError, RuntimeError):
    """A process of the virtual microgrid died or the run could not start."""


class RunInterrupted(Exception):
    """SIGTERM or SIGINT reached the launcher; the run stops, writing what it has."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


PR_SET_PDEATHSIG = 1
#: Lockstep: the longest the plant is held while a restarted node boots [s, wall clock].
BOOT_HOLD_S = 60.0
#: How long the logger may take to read the frames still queued for it at the end [s].
SYNC_WAIT_S = 60.0
LOG_WRITE_LINES = 4096
"""Lines of can.log joined into one write when the captures are turned into it."""
_LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None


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

    def open(self, channel: str, lossless: bool = False) -> can.BusABC:
        """A bus of this setup for the launcher's own logger.

        Raises
        ------
        RunFailed
            Naming the interface, the channel and python-can's reason.
        """
        extra = {"connect_timeout": 10.0, "lossless": lossless} if self.interface == "dcmg-loopback" else {}
        try:
            return open_bus(self.interface, channel, **extra)
        except BusOpenError as exc:
            raise RunFailed(str(exc)) from None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    """PR_SET_PDEATHSIG: the child gets SIGTERM when the launcher dies, even by SIGKILL."""
    _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


@dataclass
class Supervisor:
    """Owns the child processes of a run: each in its own process group, each told to stop
    when the launcher dies (PDEATHSIG); a stopped (SIGSTOP) process is continued before it
    is asked to end."""

    run_dir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    argv: dict[str, list[str]] = field(default_factory=dict)
    stopped: dict[str, float] = field(default_factory=dict)
    """Process → monotonic time [s] at which it is to be continued."""
    booting: dict[str, int] = field(default_factory=dict)
    """Restarted node → status frames seen of it before the restart."""
    stopped_for_boot: bool = False

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.run_dir / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent if _LIBC is not None else None,
        )
        log.close()  # the child holds its own descriptor
        self.procs[name], self.argv[name] = proc, argv
        return proc

    def restart(self, name: str) -> subprocess.Popen:
        return self.start(name, self.argv[name])

    def signal(self, name: str, signum: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.procs[name].pid, signum)

    def pause(self, name: str, wall_s: float) -> None:
        self.signal(name, signal.SIGSTOP)
        self.stopped[name] = time.monotonic() + wall_s

    def resume_due(self) -> None:
        for name, until in list(self.stopped.items()):
            if time.monotonic() >= until:
                self.signal(name, signal.SIGCONT)
                del self.stopped[name]

    def dead(self, except_: set[str] = frozenset()) -> list[tuple[str, int]]:
        return [(n, p.returncode) for n, p in self.procs.items() if n not in except_ and p.poll() is not None]

    def stop_all(self, grace_s: float = 30.0, only: set[str] | None = None) -> None:
        """Stop the processes (all, or those named in ``only``): SIGTERM (and SIGCONT, should
        one be stopped), then SIGKILL after ``grace_s`` — long enough for a node to write its
        report and recording on a loaded machine (a killed node reports nothing)."""
        procs = {n: p for n, p in self.procs.items() if only is None or n in only}
        for name, p in procs.items():
            if p.poll() is None:
                self.signal(name, signal.SIGTERM)
                self.signal(name, signal.SIGCONT)
                self.stopped.pop(name, None)
        end = time.monotonic() + grace_s
        for p in procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, end - time.monotonic()))
        for name, p in procs.items():
            if p.poll() is None:
                self.signal(name, signal.SIGKILL)
                p.wait()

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
    faults: FaultPlan
    rt_priority: int | None = None
    """SCHED_FIFO priority of the nodes' loops, the hub's one above, the plant's two above
    (:mod:`dcmg.runtime.priority`); None: the OS's ordinary scheduling."""

    def _priority_args(self, role: str) -> list[str]:
        if self.rt_priority is None:
            return []
        return ["--rt-priority", str(self.rt_priority + ROLE_PRIORITY_OFFSET[role])]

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
            *("--mode", self.mode, "--time-scale", str(self.time_scale), *self._priority_args("node")),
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
        argv += ["--secret-file", str(self.secret_file), *self.buses.args(), *self._priority_args("plant")]
        if self.duration_s is not None:
            argv += ["--duration", str(self.duration_s)]
        if self.mode == "lockstep" and self.faults.actions:
            argv += ["--hold-before", *(str(t) for t in sorted({a.tick for a in self.faults.actions}))]
        if self.recording_id:
            argv += ["--recording-id", self.recording_id, "--rrd", str(self.folder.rrd_parts / "plant.rrd")]
        return argv

    def hub_argv(self) -> list[str]:
        return [
            *(sys.executable, "-m", "dcmg.runtime.loopback", *self.buses.channels()),
            *("--stats", str(self.folder.hub_stats)),
            *("--capture-dir", str(self.folder.capture_dir)),
            *self._priority_args("hub"),
            *(
                ("--faults", str(self.folder.fault_rules), "--sync-id", str(Wire().frame_id("PlantSync")))
                if self.faults.bus_rules
                else ()
            ),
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
    restart_nodes: int = 0,
    recording_id: str | None = None,
    bitrate_bps: int = 500_000,
    on_buses: Callable[[BusSetup], None] | None = None,
    secret_file: Path | None = None,
    keep_rrd_parts: bool = False,
    rt_priority: int | None = None,
    cpu_latency_us: int | None = None,
    cpu_latency_request: bool = True,
) -> RunResult:
    """Run one virtual microgrid to completion; returns what every process reported.

    A node that dies is restarted up to ``restart_nodes`` times; beyond that the run goes on
    without it (the plant holds its last command). The scenario's fault events are executed
    (:mod:`dcmg.runtime.fault_injection`). SIGTERM/SIGINT stop every process, the logs are
    flushed and the result says which signal ended the run. ``bitrate_bps`` is the nominal
    bitrate of the bus-load figures. ``on_buses`` is told the buses once they are up (before
    any node starts). ``secret_file`` is the installation secret; without one the run makes
    its own, fresh, in the run folder (``secret``, mode 0600). With a recording the
    processes' parts are merged into ``run.rrd`` and removed, unless ``keep_rrd_parts``;
    ``rt_priority``: the tick loops at SCHED_FIFO (:mod:`dcmg.runtime.priority`); the CPU
    latency request held meanwhile: :func:`dcmg.runtime.cpu_latency.request_for_run`'s.

    Raises
    ------
    RunFailed
        The plant died (what could be written is in the run folder), or a bus would not open.
    PriorityRefused, CpuLatencyRefused
        ``rt_priority`` in lockstep or beyond what the OS allows; a latency it does not take.
    """
    _check_scheduling(rt_priority, mode, cpu_latency_us)  # refused before anything starts
    grid = resolve_grid(grid_spec)
    gains = load_gain_dir(grid, gains_dir)
    period_s = control_period_s(grid, gains)  # refuse a mismatch before anything starts
    full = load_scenario(scenario, grid)
    run_scenario = full.truncated(duration_s) if duration_s is not None else full
    faults = fault_plan(run_scenario, Wire(), period_s, grid.dg_ids)
    buses, sock_dir = _buses_for(buses, faults, full.name)
    folder = RunFolder(run_dir)
    if secret_file is not None:
        installation_secret(str(secret_file))  # a bad secret fails before any process starts
    plan = RunPlan(
        *(grid_spec, grid, gains_dir, gains, period_s, scenario, folder, buses),
        *(mode, time_scale, duration_s, recording_id, secret_file or folder.secret, faults),
        rt_priority=rt_priority,
    )
    latency = (cpu_latency_us, cpu_latency_request)
    supervision = _launch_holding(latency, plan, restart_nodes, on_buses, sock_dir)
    write_atomic(folder.supervision, (json.dumps(dataclasses.asdict(supervision), indent=2) + "\n").encode())
    try:
        result = read_run(
            plan.folder,
            grid=grid,
            scenario=run_scenario,
            gains=gains,
            control_period_s=period_s,
            roles=buses.roles(),
            bitrate_bps=bitrate_bps,
            hub=buses.interface == "dcmg-loopback",
            recorded=bool(plan.recording_id),
        )
    except RunFolderError as exc:
        raise RunFailed(
            f"{'; '.join(supervision.problems) or _early(supervision)}: {exc}; the CAN log, the node "
            f"reports and supervision.json are in {folder.path}"
        ) from exc
    _finish(plan, result, bitrate_bps)
    if plan.recording_id and not keep_rrd_parts:
        _remove_merged_parts(folder)
    return result


def _launch_holding(
    latency: tuple[int | None, bool],
    plan: RunPlan,
    restart_nodes: int,
    on_buses: Callable[[BusSetup], None] | None,
    sock_dir: Path | None,
) -> SupervisionReport:
    """:func:`_launch` while the CPU latency request ``latency`` asks for (µs or None, and
    whether any) is held: ended with the run, said in the report. The loopback's sockets
    are removed after, whatever happened."""
    try:
        held, said = request_for_run(plan.mode, *latency)
        try:
            supervision = _launch(plan, restart_nodes, on_buses)
        finally:
            if held is not None:
                held.close()
    finally:
        _remove_sockets(sock_dir)
    return dataclasses.replace(supervision, cpu_latency=said)


def _remove_sockets(sock_dir: Path | None) -> None:
    """The loopback's socket folder of the run, once every process has left it."""
    if sock_dir is not None:
        with contextlib.suppress(OSError):
            for p in sock_dir.iterdir():
                p.unlink()
            sock_dir.rmdir()


def _remove_merged_parts(folder: RunFolder) -> None:
    """The per-process recordings run.rrd now holds; anything else there (a telemetry spool
    a restarted node kept from its predecessor) stays, and so does the folder then."""
    for part in folder.rrd_parts.glob("*.rrd"):
        part.unlink()
    with contextlib.suppress(OSError):
        folder.rrd_parts.rmdir()


def _check_scheduling(rt_priority: int | None, mode: str, cpu_latency_us: int | None) -> None:
    """Raise :class:`PriorityRefused` or :class:`CpuLatencyRefused` unless the OS grants the
    priority and the CPU latency request the run asks for (None: not asked for)."""
    check_request(cpu_latency_us)
    _check_priority(rt_priority, mode)


def _check_priority(rt_priority: int | None, mode: str) -> None:
    """Raise :class:`PriorityRefused` unless the run may use ``rt_priority`` (None: no check)."""
    if rt_priority is None:
        return
    if mode != "realtime":
        raise PriorityRefused(
            f"--rt-priority: expected --mode realtime, found {mode!r} (a lockstep run never waits for "
            "the clock: at FIFO it would only take both cores from everything else)"
        )
    top = rt_priority + max(ROLE_PRIORITY_OFFSET.values())
    try:
        check_priority(rt_priority, top)
    except PriorityRefused as exc:
        raise PriorityRefused(f"--rt-priority {rt_priority} (the plant at {top}): {exc}") from None


def _launch(
    plan: RunPlan, restart_nodes: int, on_buses: Callable[[BusSetup], None] | None
) -> SupervisionReport:
    """Start the hub, the logger, the nodes and the plant; supervise until the plant ends."""
    buses, folder = plan.buses, plan.folder
    log_buses = _open_and_prepare(plan)
    sup = Supervisor(folder.path)
    log = SupervisionLog(restart_limit=restart_nodes)
    logger = notifier = None
    cpu0 = time.process_time()
    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        wire = Wire()
        status_ids = {wire.frame_id(wire.dg_message("Status", i)): i for i in plan.grid.dg_ids}
        watch = TickWatch(TickReader(folder.tick_counter), plan.faults.injections, status_ids)
        if buses.interface == "dcmg-loopback":  # the hub captures the buses: the watch reads its frames only
            _fresh_capture(folder)
            sup.start("hub", plan.hub_argv())
            log_buses = open_all(lambda ch: buses.open(ch, lossless=True), buses.channels())
            for bus in log_buses:
                accept_only(bus, watch.frame_ids())
        if plan.recording_id:
            folder.rrd_parts.mkdir(exist_ok=True)
        logger = None if buses.interface == "dcmg-loopback" else can.Logger(str(folder.can_log))
        notifier = can.Notifier(log_buses, [watch] + ([logger] if logger else []), timeout=0.05)
        if on_buses is not None:
            on_buses(buses)
        for i in plan.grid.dg_ids:
            sup.start(f"node{i}", plan.node_argv(i))
        sup.start("plant", plan.plant_argv())
        with Injector(plan, watch) as injector:
            _supervise(sup, plan, watch, injector, log)
    except RunInterrupted as exc:
        log.interrupted = exc.signum
    finally:
        _stop(sup, log_buses, notifier, logger)
        log.cpu_s = time.process_time() - cpu0
        for s, h in previous.items():
            signal.signal(s, h)
    if buses.interface == "dcmg-loopback":  # the hub has stopped: its captures are whole
        _capture_to_log(folder, buses)
    return log.report()


def _buses_for(buses: BusSetup | None, faults: FaultPlan, scenario: str) -> tuple[BusSetup, Path | None]:
    """The run's buses (a fresh loopback pair when none is given) and the loopback's folder.

    Raises
    ------
    RunFailed
        No microgrid channel, or faults in flight without the loopback hub.
    """
    sock_dir = None
    if buses is None:
        buses, sock_dir = default_loopback()
    elif not buses.channels():
        raise RunFailed(
            f"python-can interface {buses.interface!r}: expected a microgrid bus channel "
            "(--channel, e.g. vcan1), found none"
        )
    if faults.bus_rules and buses.interface != "dcmg-loopback":
        raise RunFailed(
            f"scenario {scenario!r}: faults on frames in flight ({faults.bus_rules[0].label}) need the "
            f"loopback hub; found python-can interface {buses.interface!r}"
        )
    return buses, sock_dir


def _early(supervision: SupervisionReport) -> str:
    if supervision.interrupted:
        return f"interrupted by {supervision.interrupted} before the plant's first tick"
    return "the run ended early"


def _open_and_prepare(plan: RunPlan) -> list[can.BusABC]:
    """The launcher's own buses on SocketCAN and the like (a bus that will not open fails
    before any file is made), then the run folder; a folder that cannot be prepared closes
    the buses first. On the loopback hub the buses open once the hub runs: none here."""
    if plan.buses.interface == "dcmg-loopback":
        _prepare_folder(plan)
        return []
    log_buses = open_all(plan.buses.open, plan.buses.channels())
    try:
        _prepare_folder(plan)
    except BaseException:
        for bus in log_buses:
            bus.shutdown()
        raise
    return log_buses


def _prepare_folder(plan: RunPlan) -> None:
    """The run folder without a previous run's results, with this run's secret and fault rules."""
    folder = plan.folder
    folder.path.mkdir(parents=True, exist_ok=True)
    outputs = (
        folder.plant_report,
        folder.plant_trace,
        folder.supervision,
        folder.run_rrd,
        folder.tick_counter,
    )
    # run.png and run.rbl too: a run without plot or recording must not show an earlier one's
    for stale in (*outputs, folder.run_rrd.with_suffix(".rbl"), folder.path / "run.png"):
        stale.unlink(missing_ok=True)
    stale_spools = [*folder.rrd_parts.glob("*"), *folder.path.glob("plant_*.spool*")]
    for part in stale_spools:  # an earlier run's: a spool a restarted process keeps is this run's
        if part.is_file():
            part.unlink()
    if plan.secret_file == folder.secret:  # the run's own: fresh every time
        folder.secret.unlink(missing_ok=True)
        new_secret_file(folder.secret)
    if plan.faults.bus_rules:
        write_atomic(folder.fault_rules, plan.faults.rules_json().encode())


def _fresh_capture(folder: RunFolder) -> None:
    """An empty capture folder for the hub (a previous run's capture removed)."""
    folder.capture_dir.mkdir(exist_ok=True)
    for old in folder.capture_dir.glob("*.cap"):
        old.unlink()


def _capture_to_log(folder: RunFolder, buses: BusSetup) -> None:
    """The hub's captures, merged by receive time, as the run's candump log ``can.log``
    (python-can's writer, as a logger client would have written it); the captures are
    removed once the log is whole."""
    paths = {buses.label(ch): capture_path(folder.capture_dir, ch) for ch in buses.channels()}
    streams = [candump_lines(p, label) for label, p in paths.items() if p.exists()]
    with open_atomic(folder.can_log) as out:  # can.log whole or not there; the captures kept until then
        lines: list[str] = []
        for _, line in heapq.merge(*streams, key=lambda stamped: stamped[0]):
            lines.append(line)
            if len(lines) == LOG_WRITE_LINES:
                out.write("".join(lines).encode("ascii"))
                lines.clear()
        out.write("".join(lines).encode("ascii"))
    for p in paths.values():
        p.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        folder.capture_dir.rmdir()


def _on_signal(signum: int, _frame) -> None:
    for s in (signal.SIGTERM, signal.SIGINT):  # the stop itself is not to be interrupted
        signal.signal(s, signal.SIG_IGN)
    raise RunInterrupted(signum)


def _stop(sup: Supervisor, log_buses: list[can.BusABC], notifier, logger) -> None:
    """Nodes and plant first, then the logger once it holds every frame, the hub last."""
    sup.stop_all(only={n for n in sup.procs if n != "hub"})
    for b in log_buses:
        if isinstance(b, LoopbackBus):
            with contextlib.suppress(can.CanError):
                b.sync()
    end = time.monotonic() + SYNC_WAIT_S
    while notifier is not None and time.monotonic() < end:
        if all(b.synced for b in log_buses if isinstance(b, LoopbackBus)):
            break
        time.sleep(0.01)  # polling the logger thread's progress, not synchronising with a child
    if notifier is not None:
        notifier.stop()
    if logger is not None:
        logger.stop()
    for b in log_buses:
        with contextlib.suppress(Exception):
            b.shutdown()
    sup.stop_all()


def _supervise(
    sup: Supervisor, plan: RunPlan, watch: TickWatch, injector: Injector, log: SupervisionLog
) -> None:
    """Until the plant ends: execute due faults, restart or give up dead nodes."""
    actions = sorted(plan.faults.actions, key=lambda a: a.tick)
    plant = sup.procs["plant"]
    while plant.poll() is None:
        time.sleep(0.05)  # polling the children's exit status, not synchronising with them
        tick = watch.tick
        _due_actions(sup, plan, watch, actions, log)
        injector.due(tick, log)
        sup.resume_due()
        for name, code in sup.dead(except_={"plant", *log.gone}):
            if name == "hub":
                raise RunFailed(f"the loopback hub exited with code {code} during the run:\n{sup.tail(name)}")
            log.death(name, code, tick)
            if log.may_restart(name):
                _restart(sup, plan, watch, name)
                log.restarted(name, tick)
        _release_after_boot(sup, watch)
    log.plant_code = plant.returncode
    if plant.returncode not in (0, None) and log.interrupted is None:
        log.death("plant", plant.returncode, watch.tick, asked=any(a.process == "plant" for a in log.actions))
        log.problems.append(f"plant exited with code {plant.returncode}:\n{sup.tail('plant')}")


def _restart(sup: Supervisor, plan: RunPlan, watch: TickWatch, name: str) -> None:
    """Start node ``name`` again. In lockstep the plant is held (SIGSTOP) until the new
    process's first status frame, at most :data:`BOOT_HOLD_S`: a reboot takes the host's
    wall time, not simulated time, and the simulated world waits for it."""
    if plan.mode == "lockstep" and sup.procs["plant"].poll() is None:
        sup.pause("plant", BOOT_HOLD_S)
        sup.stopped_for_boot = True
        sup.booting[name] = watch.statuses[int(name.removeprefix("node"))]
    sup.restart(name)


def _release_after_boot(sup: Supervisor, watch: TickWatch) -> None:
    """Continue the plant once every restarted node has sent a status frame."""
    for name, seen in list(sup.booting.items()):
        if watch.statuses[int(name.removeprefix("node"))] > seen:
            del sup.booting[name]
    if not sup.booting and "plant" in sup.stopped and sup.stopped_for_boot:
        sup.stopped["plant"] = time.monotonic()
        sup.stopped_for_boot = False


def _due_actions(
    sup: Supervisor, plan: RunPlan, watch: TickWatch, actions: list[ProcessAction], log: SupervisionLog
) -> None:
    """Execute the process faults that are due (and drop them from ``actions``). In lockstep
    the plant stops itself before the tick of each (``--hold-before``): whenever it stands
    still with the next one due — whoever stopped it last (a restart's boot hold may have
    paused it while it was already holding) — they are executed at that tick, and the plant
    is continued unless a pause of the launcher's own still runs."""
    if plan.mode != "lockstep":
        tick = watch.tick
        while actions and actions[0].tick <= tick:
            _act(sup, plan, watch, actions.pop(0), log)
        return
    if not _stopped(sup.procs["plant"].pid):
        return
    held = watch.tick + 1  # read while the plant stands still
    while actions and actions[0].tick <= held:
        _act(sup, plan, watch, actions.pop(0), log, at=held)
    if "plant" not in sup.stopped:  # held by itself (its action may have run under a boot hold)
        sup.signal("plant", signal.SIGCONT)


def _stopped(pid: int) -> bool:
    """Process ``pid`` is stopped (SIGSTOP): state T in /proc/PID/stat."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2 :].startswith("T")


def _act(
    sup: Supervisor,
    plan: RunPlan,
    watch: TickWatch,
    action: ProcessAction,
    log: SupervisionLog,
    at: int | None = None,
) -> None:
    """Execute one process fault now (``at``: the tick the held lockstep plant is at; else
    the tick it has sent last)."""
    name, tick = action.process, watch.tick if at is None else at
    if action.kind == "stop":
        sup.pause(name, action.stop_wall_s)
    elif action.kind == "kill":
        sup.signal(name, signal.SIGKILL)
    else:  # restart: kill, then start anew at once (outside the restart policy)
        sup.signal(name, signal.SIGKILL)
        sup.procs[name].wait()
        log.death(name, sup.procs[name].returncode, tick, asked=True)
        _restart(sup, plan, watch, name)
        log.restarted(name, tick, asked=True)
    log.actions.append(ActionDone(action.kind, name, action.tick, tick, action.stop_wall_s))


def _finish(plan: RunPlan, result: RunResult, bitrate_bps: int) -> None:
    """The log as ASC/BLF; with a recording, the bus statistics and topologies joined to the
    processes' recordings in ``run.rrd`` (with its blueprint ``run.rbl``)."""
    channels = vector_channels(plan.buses.roles())
    if not plan.recording_id:
        export_vector_logs(plan.folder.can_log, channels)
    else:
        from dcmg.runtime.recording import merge, record_bus_and_topology

        windows = export_and_window(plan.folder.can_log, channels, result.control_period_s, bitrate_bps)
        record_bus_and_topology(
            plan.folder.rrd_parts / "bus.rrd",
            plan.recording_id,
            result,
            plan.folder.can_log,
            bitrate_bps,
            windows,
        )
        merge(sorted(plan.folder.rrd_parts.glob("*.rrd")), plan.folder.run_rrd, plan.recording_id)
