"""The plant process: emulates every VSC, line and load, and talks only DBC frames.

Per control tick: apply due scenario events, send PlantSync and one DGn_Measurement per
DG (HIL bus), collect one DGn_Command per DG, integrate one period (lockstep semantics of
:mod:`dcmg.physics.lockstep`). When ticks run and which command each applies is
:mod:`dcmg.runtime.pacing`'s: in lockstep the plant waits for every command of the tick; in
real time it paces itself on the monotonic clock (time-scale factor), applies a late
command one tick later and holds (or zeroes, by policy) a missing one, and counts both.
PlantStatus (simulated time, grid hash) goes out every 100 ms.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import can
import numpy as np

from dcmg.contract.bus import BusPort, Receiver, Record, accept_only
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid, grid_hash
from dcmg.physics.lockstep import LockstepPlant, Quantiser
from dcmg.physics.model import grid_arrays
from dcmg.physics.operating_point import solve_operating_point
from dcmg.physics.scenario import Scenario
from dcmg.runtime import pacing
from dcmg.runtime.plant_trace import PlantTrace, latency_percentiles_s
from dcmg.runtime.presence import Presence
from dcmg.runtime.tick_counter import TICK_FILE, TickCounter

ABSENCES_NAME = "plant_absences.spool"
"""The presence's spans of absence, spooled beside the trace while the plant runs."""


@dataclass(frozen=True)
class PlantConfig:
    control_period_s: float
    """The nodes' control period, from their gain files
    (:func:`dcmg.runtime.gain_files.control_period_s`)."""
    mode: Literal["lockstep", "realtime"] = "lockstep"
    time_scale: float = 1.0
    """Real time: simulated seconds per wall second (0.1 = ten times slower than real time)."""
    substeps: int = 4
    missing_policy: Literal["hold", "zero"] = "hold"
    lockstep_timeout_s: float = 5.0
    """Lockstep: wall time to wait for a tick's commands before counting them missing."""
    hold_before_ticks: tuple[int, ...] = ()
    """Lockstep: ticks before which the plant stops itself (SIGSTOP) until its supervisor
    continues it, so a process fault of the scenario happens at exactly its tick."""
    status_period_s: float = 0.1
    spin_s: float = 2e-4
    """Real time: the plant spins (zero-timeout polls) this long before each tick's start
    instead of sleeping [s, wall clock]."""
    secret: bytes | None = field(default=None, repr=False)
    """The installation secret (:mod:`dcmg.contract.secrets`) the plant's keys derive from;
    None runs the frames unauthenticated (the CLI allows that only with --insecure)."""


@dataclass
class PlantRecord:
    """What the plant saw: the per-tick trace (spooled to disk as the run goes) and the
    run's counts."""

    trace: PlantTrace
    events: list = field(default_factory=list)
    """(tick, scenario event index) of every event applied."""
    missed: int = 0
    late: int = 0
    duplicate: int = 0
    stale: int = 0
    missed_by_dg: tuple[int, ...] = ()
    """Missed commands by DG index (the latch's count: late ones are not missed)."""
    skipped_ticks: int = 0
    """Real time: schedule slots lost to plant overruns (simulated time lags by them)."""
    latency_s: dict = field(default_factory=dict)
    """p50, p99, max of the time from a tick's measurements to each command [s, wall]."""
    wall_s: float = 0.0
    loop_cpu_s: float = 0.0
    """CPU time of this process during the tick loop [s] (``time.process_time``)."""
    scheduling: str = ""
    """The OS's scheduling policy of the tick loop (``"SCHED_FIFO 10"`` with ``--rt-priority``)."""
    refused: dict = field(default_factory=dict)
    """Frames not used, by reason: bad_mac, replayed, unpaired (authentication), wire
    (DLC, range, unknown id)."""

    @property
    def ticks(self) -> int:
        """Whole ticks in the trace."""
        return len(self.trace)


def send_all(bus: BusPort, frames: list) -> None:
    """Send frames in order, in one write when the bus can (the loopback transport)."""
    many = getattr(bus, "send_many", None)
    if many is not None:
        many(frames)
    else:
        for frame in frames:
            bus.send(frame)


Frames = list[tuple[int, bytes]]
"""Standard data frames as (frame id, payload) pairs, in the order they go out."""


def frame_sender(bus: BusPort) -> Callable[[Frames], None]:
    """How to send :data:`Frames` on ``bus`` in order: the loopback transport's
    ``send_records`` (one write, no ``can.Message`` built), else each as the python-can
    message :meth:`SecOC.protect` would have made (:func:`send_all`)."""
    send_records = getattr(bus, "send_records", None)
    if send_records is not None:
        return send_records

    def send(frames: Frames) -> None:
        send_all(
            bus, [can.Message(arbitration_id=fid, data=data, is_extended_id=False) for fid, data in frames]
        )

    return send


class CommandPath(NamedTuple):
    """What the plant needs to take one DG's command record without a ``Frame``: the DG's
    index, the compiled decoder (:meth:`Wire.decoder`) and freshness check
    (:meth:`SecOC.checker`) of its frame, and where Command and Saturated sit in the values."""

    index: int
    decode: Callable[[Record], tuple[float, ...] | None]
    check: Callable[[bytes, int | None, int | None], int | None]
    at_command: int
    at_saturated: int


def initial_commands(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """(V_r, u_S) of the grid's operating point: the plant's initial state and command."""
    op = solve_operating_point(grid_arrays(grid), grid.voltage.min_V, grid.voltage.max_V)
    return op.V_ref_V, op.u_S_V


class NodesSilent(DcmgError, TimeoutError):
    """Some nodes sent no status frame before the run was to start."""


class PlantProcess:
    def __init__(
        self,
        grid: Grid,
        scenario: Scenario,
        wire: Wire,
        hil: BusPort,
        net: BusPort,
        config: PlantConfig,
        trace_path: str | Path,
    ) -> None:
        """``trace_path``: where the per-tick trace is spooled while the plant runs, and beside
        it the absences (:data:`ABSENCES_NAME`) and the tick counter its supervisor reads
        (:data:`dcmg.runtime.tick_counter.TICK_FILE`); an earlier plant's spool found there
        is set aside (``record.trace.kept``)."""
        self.grid, self.scenario, self.wire, self.hil, self.net, self.config = (
            grid,
            scenario,
            wire,
            hil,
            net,
            config,
        )
        V_r, u_S = initial_commands(grid)
        self.lockstep = LockstepPlant(
            grid=grid,
            scenario=scenario,
            period_s=config.control_period_s,
            u_S_V=u_S,
            V_start_V=V_r,
            substeps=config.substeps,
            quantiser=Quantiser.from_dbc(wire),
        )
        self.ids = list(grid.dg_ids)
        self.cmd_names = {wire.dg_message("Command", i): k for k, i in enumerate(self.ids)}
        self.meas_names = [wire.dg_message("Measurement", i) for i in self.ids]
        self.status_names = {wire.dg_message("Status", i): i for i in self.ids}
        self.hash32 = int(grid_hash(grid)[:8], 16)
        self.node_states: dict[int, int] = {}
        self.last_cmd = u_S.copy()
        self.presence = Presence(tuple(self.ids), Path(trace_path).with_name(ABSENCES_NAME))
        self.counter = TickCounter(Path(trace_path).with_name(TICK_FILE))
        self.secoc = SecOC(wire, config.secret)
        self._receive = Receiver([hil] if hil is net else [hil, net])
        self._send_hil, self._send_net = frame_sender(hil), frame_sender(net)
        self._seal_sync = self.secoc.sealer("PlantSync")
        self._seal_meas = [self.secoc.sealer(name) for name in self.meas_names]
        self._command_paths = self._fast_commands()
        self._configure_acceptance()
        sent = ["PlantSync", "PlantStatus", *self.meas_names]
        cmd, status = self._accepted_ids()
        self.wire.prepare([*cmd, *status, *(wire.frame_id(n) for n in sent)])
        self.record = PlantRecord(PlantTrace(trace_path, len(self.ids), len(grid.line)))
        self._tick = 0

    def _accepted_ids(self) -> tuple[list[int], list[int]]:
        """The ids the plant reads: the commands (HIL link), the status frames and their
        authenticators (microgrid bus)."""
        cmd = [self.wire.frame_id(n) for n in self.cmd_names]
        status = [self.wire.frame_id(n) for n in self.status_names]
        status += [self.wire.frame_id(f"{n}Auth") for n in self.status_names]
        return cmd, status

    def _configure_acceptance(self) -> None:
        """The plant reads the nodes' commands (HIL link) and status frames (microgrid bus)."""
        cmd, status = self._accepted_ids()
        if self.hil is self.net:
            accept_only(self.hil, cmd + status)
        else:
            accept_only(self.hil, cmd)
            accept_only(self.net, status)

    def _fast_commands(self) -> dict[int, CommandPath]:
        """Frame id → the fast path of each DG's command whose layout has one (a compiled
        codec and its own MAC: the same checks and counts as :meth:`_on_frame`'s general
        path, ``tests/runtime/test_plant_records.py``); any other id takes the general path."""
        out = {}
        for name, k in self.cmd_names.items():
            fid = self.wire.frame_id(name)
            lay = self.secoc.carries_own_mac(fid)
            if lay is None or fid not in self.wire.codecs:
                continue
            names = self.wire.codecs[fid].names
            at = (names.index("Command"), names.index("Saturated"))
            out[fid] = CommandPath(k, self.wire.decoder(fid), self.secoc.checker(lay), *at)
        return out

    # --- frames ---------------------------------------------------------------------------
    def _announce(self) -> None:
        signals = {"SimTime": self.lockstep.time_s, "GridHash": self.hash32}
        self._send_net(self.secoc.payloads("PlantStatus", signals))

    def drain(self, timeout: float, latch: pacing.CommandLatch | None) -> None:
        """Handle the frames that arrive within ``timeout`` [s]: commands (authenticated,
        one per node and tick: a second one is a replay) go to ``latch`` (None: before the
        run), status frames, once authenticated, update the nodes' states."""
        tick = max(latch.tick, 0) if latch is not None else 0
        paths = self._command_paths
        for record in self._receive.records(timeout):
            path = paths.get(record[0])
            if path is not None:
                self._on_command(path, record, tick, latch)
            else:
                self._on_frame(record, tick, latch)

    def _on_command(
        self, path: CommandPath, record: Record, tick: int, latch: pacing.CommandLatch | None
    ) -> None:
        """A DG's command record: decoded and authenticated against ``tick`` (refusals counted
        by the decoder and the check), then offered to ``latch``."""
        values = path.decode(record)
        if values is None:
            return
        fv = path.check(record[3], tick, None)
        if fv is None or latch is None:
            return
        self._offer(latch, path.index, fv, values[path.at_command], values[path.at_saturated])

    def _offer(self, latch: pacing.CommandLatch, k: int, fv: int, command_V: float, saturated: float) -> None:
        """DG ``k``'s authentic command of freshness ``fv`` (its full tick) to ``latch``."""
        kind = latch.offer(k, fv % pacing.TICK_MOD, command_V, bool(saturated), time.perf_counter())
        if kind in ("late", "stale"):  # an absent node answering again
            self.presence.heard(k)

    def _on_frame(self, record: Record, tick: int, latch: pacing.CommandLatch | None) -> None:
        """Any other frame (status frames, their authenticators, a command without a fast
        path): decoded into a ``Frame`` and verified against ``tick``."""
        decoded = self.wire.decode_record(record)
        frame = self.secoc.verify_data(record[0], record[3], decoded, tick) if decoded is not None else None
        if frame is None:
            return
        k = self.cmd_names.get(frame.name)
        if k is not None:
            if latch is not None:
                assert frame.freshness is not None  # a command carries its own MAC and tick
                s = frame.signals
                self._offer(latch, k, frame.freshness, s["Command"], s["Saturated"])
        elif frame.name in self.status_names:
            self.node_states[self.status_names[frame.name]] = int(frame.signals["State"])

    def refused(self) -> dict[str, dict[str, int] | int]:
        """Frames refused so far: reason → message name → count."""
        return {**self.secoc.rejects.by_message(), **self.wire.rejects.by_reason()}

    def wait_for_nodes(self, timeout_s: float = 30.0) -> None:
        """Announce the grid and wait until every node has reported a status."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and len(self.node_states) < len(self.ids):
            self._announce()
            self.drain(0.1, None)
        missing = sorted(set(self.ids) - set(self.node_states))
        if missing:
            raise NodesSilent(
                f"plant: expected a status frame from every node {self.ids} within {timeout_s:g} s, "
                f"none from node(s) {missing}"
            )

    # --- the run ---------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> PlantRecord:
        cfg = self.config
        ticks = round((duration_s or self.scenario.duration_s) / cfg.control_period_s)
        t0, cpu0 = time.monotonic(), time.process_time()
        if cfg.mode == "lockstep":
            latch = pacing.run_lockstep(self, ticks)
        else:
            latch, self.record.skipped_ticks = pacing.run_realtime(self, ticks)
        self.record.wall_s = time.monotonic() - t0
        self.record.loop_cpu_s = time.process_time() - cpu0
        account = latch.account()
        self.record.missed, self.record.late = account.missed, account.late
        self.record.duplicate, self.record.stale = account.duplicate, account.stale
        self.record.missed_by_dg = account.missed_by_dg
        end = {"Tick": ticks, "Mode": self._mode, "Running": 0}  # first: the nodes stop waiting now
        self._send_hil(self._seal_sync(end, ticks))
        self.counter.close()
        trace = self.record.trace
        trace.close()
        self.record.latency_s = latency_percentiles_s(trace.path, trace.layout)
        self.record.refused = self.refused()
        return self.record

    @property
    def _mode(self) -> int:
        return 0 if self.config.mode == "lockstep" else 1

    def send_tick(self, k: int) -> float:
        """Sample tick ``k`` and send its frames; returns when they went out [s, perf_counter]."""
        V, I = self._sample(k)
        self.counter.set(k)
        frames = self._seal_sync({"Tick": k, "Mode": self._mode, "Running": 1}, k)
        for seal, v, i in zip(self._seal_meas, V.tolist(), I.tolist(), strict=True):
            frames += seal({"Voltage": v, "Current": i, "Tick": k}, k)
        self._send_hil(frames)
        sent_s = time.perf_counter()
        # PlantStatus after the tick's frames: before them, it woke every node (and had it
        # authenticate the announcement) just ahead of its measurement
        if k % max(1, round(self.config.status_period_s / self.config.control_period_s)) == 0:
            self._announce()
        return sent_s

    def _sample(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        V, I, events = self.lockstep.sample()
        self.record.events += [(k, e) for e in events]
        trace = self.record.trace
        trace.put("V_V", V)
        trace.put("I_t_A", I)
        trace.put("I_line_A", self.lockstep.state.I_line_A)
        self._tick = k
        return V, I

    def end_tick(
        self, commands: list[tuple[float, bool] | None], latency_s: np.ndarray | None = None
    ) -> None:
        """Apply each DG's command (None: the missing-command policy) and integrate; the
        tick is then whole in the trace. ``latency_s``: the closed window's latencies
        (:attr:`pacing.CommandLatch.closed_latency_s`; None: none recorded)."""
        cmds = self.last_cmd.copy() if self.config.missing_policy == "hold" else np.zeros(len(self.ids))
        sat = np.zeros(len(self.ids), dtype=bool)
        for idx, got in enumerate(commands):
            if got is not None:
                cmds[idx], sat[idx] = got
        self.last_cmd = cmds
        trace = self.record.trace
        trace.put("command_V", cmds)
        trace.put("saturated", sat)
        self.lockstep.advance(cmds)
        trace.put("applied_V", self.lockstep.applied)
        on_time, late = (np.nan, np.nan) if latency_s is None else latency_s
        trace.put("latency_on_time_s", on_time)
        trace.put("latency_late_s", late)
        trace.commit(self._tick)
