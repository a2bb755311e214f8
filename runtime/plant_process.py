"""The plant process: emulates every VSC, line and load, and talks only DBC frames.

Per control tick: apply due scenario events, send PlantSync and one DGn_Measurement per
DG (HIL bus), collect one DGn_Command per DG, integrate one period (lockstep semantics of
:mod:`dcmg.physics.lockstep`). In lockstep the plant waits for every command of the tick; in real
time it paces itself by the wall clock (time-scale factor) and takes what has arrived by
the deadline. A node that misses its deadline is counted and its last command is held
(or zeroed, by policy). PlantStatus (simulated time, grid hash) goes out every 100 ms.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dcmg.contract.bus import BusPort, accept_only, recv_any
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid, grid_hash
from dcmg.physics.lockstep import LockstepPlant, Quantiser
from dcmg.physics.model import grid_arrays
from dcmg.physics.operating_point import solve_operating_point
from dcmg.physics.scenario import Scenario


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
    status_period_s: float = 0.1
    secret: bytes | None = field(default=None, repr=False)
    """The installation secret (:mod:`dcmg.contract.secrets`) the plant's keys derive from;
    None runs the frames unauthenticated (the CLI allows that only with --insecure)."""


@dataclass
class PlantRecord:
    """What the plant saw, per tick."""

    V_V: list = field(default_factory=list)
    I_t_A: list = field(default_factory=list)
    I_line_A: list = field(default_factory=list)
    command_V: list = field(default_factory=list)
    applied_V: list = field(default_factory=list)
    saturated: list = field(default_factory=list)
    events: list = field(default_factory=list)
    missed: int = 0
    late: int = 0
    wall_s: float = 0.0
    refused: dict = field(default_factory=dict)
    """Frames not used, by reason: bad_mac, replayed, unpaired (authentication), wire
    (DLC, range, unknown id)."""

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "V_V": np.array(self.V_V),
            "I_t_A": np.array(self.I_t_A),
            "I_line_A": np.array(self.I_line_A),
            "command_V": np.array(self.command_V),
            "applied_V": np.array(self.applied_V),
            "saturated": np.array(self.saturated, dtype=bool),
            "events": np.array(self.events, dtype=int).reshape(-1, 2),
        }


def send_all(bus: BusPort, frames: list) -> None:
    """Send frames in order, in one write when the bus can (the loopback transport)."""
    many = getattr(bus, "send_many", None)
    if many is not None:
        many(frames)
    else:
        for frame in frames:
            bus.send(frame)


def initial_commands(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """(V_r, u_S) of the grid's operating point: the plant's initial state and command."""
    op = solve_operating_point(grid_arrays(grid), grid.voltage.min_V, grid.voltage.max_V)
    return op.V_ref_V, op.u_S_V


class NodesSilent(DcmgError, TimeoutError):
    """Some nodes sent no status frame before the run was to start."""


class PlantProcess:
    def __init__(
        self, grid: Grid, scenario: Scenario, wire: Wire, hil: BusPort, net: BusPort, config: PlantConfig
    ) -> None:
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
        self.record = PlantRecord()
        self.node_states: dict[int, int] = {}
        self.last_cmd = u_S.copy()
        self.secoc = SecOC(wire, config.secret)
        self._buses = [hil] if hil is net else [hil, net]
        self._configure_acceptance()

    def _configure_acceptance(self) -> None:
        """The plant reads the nodes' commands (HIL link) and status frames (microgrid bus)."""
        cmd = [self.wire.frame_id(n) for n in self.cmd_names]
        status = [self.wire.frame_id(n) for n in self.status_names]
        status += [self.wire.frame_id(f"{n}Auth") for n in self.status_names]
        if self.hil is self.net:
            accept_only(self.hil, cmd + status)
        else:
            accept_only(self.hil, cmd)
            accept_only(self.net, status)

    # --- frames ---------------------------------------------------------------------------
    def _announce(self) -> None:
        signals = {"SimTime": self.lockstep.time_s, "GridHash": self.hash32}
        send_all(self.net, self.secoc.protect("PlantStatus", signals))

    def _drain(self, timeout: float, tick: int, got: dict[int, tuple[float, bool]]) -> None:
        """Take the nodes' frames: commands of ``tick`` (authenticated, one per node: a
        second one for the same tick is a replay), status frames once authenticated."""
        for raw in recv_any(self._buses, timeout):
            decoded = self.wire.decode(raw)
            frame = self.secoc.verify(raw, decoded, max(tick, 0)) if decoded is not None else None
            if frame is None:
                continue
            k = self.cmd_names.get(frame.name)
            if k is not None:
                if frame.freshness == tick:
                    got[k] = (frame.signals["Command"], bool(frame.signals["Saturated"]))
                else:
                    self.record.late += 1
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
            self._drain(0.1, -1, {})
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
        status_every = max(1, round(cfg.status_period_s / cfg.control_period_s))
        mode = 0 if cfg.mode == "lockstep" else 1
        t0 = time.monotonic()
        for k in range(ticks):
            V, I, events = self.lockstep.sample()
            self.record.events += [(k, e) for e in events]
            if k % status_every == 0:
                self._announce()
            frames = self.secoc.protect("PlantSync", {"Tick": k, "Mode": mode, "Running": 1}, k)
            for name, v, i in zip(self.meas_names, V, I, strict=True):
                frames += self.secoc.protect(name, {"Voltage": float(v), "Current": float(i), "Tick": k}, k)
            send_all(self.hil, frames)
            got: dict[int, tuple[float, bool]] = {}
            if cfg.mode == "lockstep":
                end = time.monotonic() + cfg.lockstep_timeout_s
                while len(got) < len(self.ids) and time.monotonic() < end:
                    self._drain(0.05, k, got)
            else:
                deadline = t0 + (k + 1) * cfg.control_period_s / cfg.time_scale
                while len(got) < len(self.ids) and (rest := deadline - time.monotonic()) > 0:
                    self._drain(min(rest, 0.05), k, got)
                while (rest := deadline - time.monotonic()) > 0:
                    time.sleep(rest)
            cmds = self.last_cmd.copy() if cfg.missing_policy == "hold" else np.zeros(len(self.ids))
            sat = np.zeros(len(self.ids), dtype=bool)
            for idx, (c, s) in got.items():
                cmds[idx], sat[idx] = c, s
            self.record.missed += len(self.ids) - len(got)
            self.last_cmd = cmds
            self.record.V_V.append(V)
            self.record.I_t_A.append(I)
            self.record.I_line_A.append(self.lockstep.state.I_line_A.copy())
            self.record.command_V.append(cmds.copy())
            self.record.saturated.append(sat)
            self.lockstep.advance(cmds)
            self.record.applied_V.append(self.lockstep.applied.copy())
        self.record.wall_s = time.monotonic() - t0
        self.record.refused = self.refused()
        send_all(
            self.hil, self.secoc.protect("PlantSync", {"Tick": ticks, "Mode": mode, "Running": 0}, ticks)
        )
        return self.record
