"""The plant side of a lockstep run, shared by the reference simulation and the plant process.

Discrete-time semantics (the same everywhere, so a lockstep run over CAN and the reference
simulation agree to rounding):

- at tick k (t_k = k T_s) the scenario events with t_event ≤ t_k are applied, then the
  plant state is sampled and quantised exactly as the DBC encodes it (1 mV, 2 mA);
- the nodes answer with commands c_k (quantised to 1 mV);
- the plant integrates [t_k, t_{k+1}] with the command of the *previous* tick, c_{k−1}
  (one tick of computation delay; c_{−1} is each DG's u_S).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dcmg.contract.wire import Wire
from dcmg.jit import jit
from dcmg.physics.grid import Grid
from dcmg.physics.model import FloatArray, GridArrays, grid_arrays
from dcmg.physics.plant import Loads, Plant, PlantState, Topology
from dcmg.physics.scenario import Event, Scenario, check_against


@dataclass(frozen=True)
class Quantiser:
    """The plant's sensors: clip to the DBC's valid range (an ADC saturates), then round as
    the DBC's encode/decode does (Python/NumPy round-half-to-even)."""

    voltage_scale: float
    current_scale: float
    command_scale: float
    voltage_range_V: tuple[float, float] = (0.0, 65.0)
    current_range_A: tuple[float, float] = (-60.0, 60.0)
    per_unit_scale: float = 1 / 16384
    per_unit_range: tuple[float, float] = (-1.5, 1.5)

    @classmethod
    def from_dbc(cls, wire: Wire) -> Quantiser:
        meas = wire.message("DG1_Measurement")
        cmd = wire.message("DG1_Command")
        v, i = meas.get_signal_by_name("Voltage"), meas.get_signal_by_name("Current")
        pu = wire.message("DG1_Consensus").get_signal_by_name("PerUnitCurrent")
        return cls(
            per_unit_scale=pu.scale,
            per_unit_range=(pu.minimum, pu.maximum),
            voltage_scale=v.scale,
            current_scale=i.scale,
            command_scale=cmd.get_signal_by_name("Command").scale,
            voltage_range_V=(v.minimum, v.maximum),
            current_range_A=(i.minimum, i.maximum),
        )

    def voltage(self, x: FloatArray) -> FloatArray:
        return _elementwise(x, self.voltage_scale, *self.voltage_range_V)

    def current(self, x: FloatArray) -> FloatArray:
        return _elementwise(x, self.current_scale, *self.current_range_A)

    def per_unit(self, x: float) -> float:
        """A per-unit current as the consensus frame carries it (scalar; round-half-even
        like the array methods)."""
        lo, hi = self.per_unit_range
        return round(min(max(x, lo), hi) / self.per_unit_scale) * self.per_unit_scale

    def per_unit_array(self, x: FloatArray) -> FloatArray:
        """:meth:`per_unit` of every element (the same rounding)."""
        return _elementwise(x, self.per_unit_scale, *self.per_unit_range)

    def command(self, x: FloatArray) -> FloatArray:
        return _elementwise(x, self.command_scale, -np.inf, np.inf)


def _elementwise(x, scale: float, lo: float, hi: float):
    a = np.asarray(x, dtype=float)
    out = quantise(a.reshape(-1), scale, lo, hi)
    return out[0] if a.ndim == 0 else out.reshape(a.shape)


@jit
def quantise(x, scale, lo, hi):
    """Clip to [lo, hi], then round to a multiple of ``scale`` (half to even), elementwise;
    a new array."""
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        out[k] = np.rint(min(max(x[k], lo), hi) / scale) * scale
    return out


@dataclass
class LockstepPlant:
    """The plant with its scenario, advanced one control tick at a time."""

    grid: Grid
    scenario: Scenario
    period_s: float
    u_S_V: FloatArray
    """Initial command of every DG (the one applied during the first tick) [V]."""
    V_start_V: FloatArray
    """PCC voltages of the initial steady state [V]."""
    substeps: int = 4
    quantiser: Quantiser | None = None
    tick: int = 0
    arrays: GridArrays = field(init=False)
    plant: Plant = field(init=False)
    loads: Loads = field(init=False)
    topology: Topology = field(init=False)
    state: PlantState = field(init=False)
    pending: FloatArray = field(init=False)
    applied: FloatArray = field(init=False)
    _next_event: int = 0
    _disturbance_until: FloatArray = field(init=False)
    _disturbance_A: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        check_against(self.scenario, self.grid)
        self.arrays = grid_arrays(self.grid)
        self.plant = Plant(self.arrays, self.period_s, self.substeps)
        nominal = self.plant.nominal_loads()
        s = self.scenario.initial
        self.loads = Loads(nominal.Y_S * s.Z, nominal.I_A * s.I, nominal.P_W * s.P)
        self.topology = self.plant.full_topology()
        self.state = self.plant.dc_steady_state(self.V_start_V, self.loads, self.topology)
        self.pending = np.asarray(self.u_S_V, dtype=float).copy()
        self.applied = self.pending.copy()
        N = self.arrays.n_dg
        self._disturbance_until = np.full(N, -1.0)
        self._disturbance_A = np.zeros(N)
        self._order = sorted(range(len(self.scenario.event)), key=lambda k: self.scenario.event[k].t_s)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled kernels now (pure calls, results discarded) and compute the
        sub-step discretisation of every load and topology the scenario's events bring, so
        no tick of a real-time run is late by the compiler's start-up or by a matrix
        exponential (an event of the 4-DG grid took 4.5 ms at its tick)."""
        self.plant.advance(self.state, self.pending, self.loads, self.topology)
        if self.quantiser is not None:
            self.quantiser.voltage(self.state.V_V)
            self.quantiser.current(self.state.I_t_A)
        loads, topology, nominal = self.loads, self.topology, self.plant.nominal_loads()
        for k in self._order:
            loads, topology = self._after(self.scenario.event[k], loads, topology, nominal)
            self.plant.discretisation(loads, topology)

    @property
    def time_s(self) -> float:
        return self.tick * self.period_s

    def _apply_events(self) -> list[int]:
        """Apply every event due at the current tick; returns their indices."""
        done: list[int] = []
        t = self.time_s
        if (
            self._next_event >= len(self._order)
            or self.scenario.event[self._order[self._next_event]].t_s > t + 1e-9
        ):
            return done
        nominal = self.plant.nominal_loads()
        while self._next_event < len(self._order):
            k = self._order[self._next_event]
            ev = self.scenario.event[k]
            if ev.t_s > t + 1e-9:
                break
            self._apply_event(ev, nominal, t)
            done.append(k)
            self._next_event += 1
        return done

    def _selected(self, ev: Event) -> np.ndarray:
        """The DGs an event acts on, as a mask over the grid's DG order."""
        return np.ones(self.arrays.n_dg, dtype=bool) if ev.dgs == "all" else np.isin(self.grid.dg_ids, ev.dgs)

    def _after(self, ev: Event, loads: Loads, topology: Topology, nominal: Loads) -> tuple[Loads, Topology]:
        """The loads and the topology once ``ev`` has acted on ``loads`` and ``topology``."""
        sel = self._selected(ev)
        Y, I, P = loads.Y_S.copy(), loads.I_A.copy(), loads.P_W.copy()
        if ev.Z is not None:
            Y[sel] = nominal.Y_S[sel] * ev.Z
        if ev.I is not None:
            I[sel] = nominal.I_A[sel] * ev.I
        if ev.P is not None:
            P[sel] = nominal.P_W[sel] * ev.P
        if ev.converter is not None:
            service = list(topology.dg_in_service)
            for i in np.flatnonzero(sel):
                service[i] = ev.converter == "restart"
            topology = Topology(topology.line_in_service, tuple(service))
        if ev.line is not None:
            service = list(topology.line_in_service)
            service[ev.line - 1] = ev.line_action == "restore"
            topology = Topology(tuple(service), topology.dg_in_service)
        return Loads(Y, I, P), topology

    def _apply_event(self, ev: Event, nominal: Loads, t: float) -> None:
        """Apply one event to the loads, the topology, the line currents and the disturbances."""
        self.loads, self.topology = self._after(ev, self.loads, self.topology, nominal)
        sel = self._selected(ev)
        if ev.line is not None and ev.line_action == "trip":
            self.state.I_line_A[ev.line - 1] = 0.0
        if ev.disturbance_A is not None:
            self._disturbance_A[sel] = ev.disturbance_A
            self._disturbance_until[sel] = t + ev.disturbance_s

    def sample(self) -> tuple[FloatArray, FloatArray, list[int]]:
        """Apply due events, then return the (quantised) PCC voltages and converter currents
        at the current tick and the indices of the events applied."""
        events = self._apply_events()
        V, I = self.state.V_V, self.state.I_t_A
        if self.quantiser is not None:
            V, I = self.quantiser.voltage(V), self.quantiser.current(I)
        return V.copy(), I.copy(), events

    def advance(self, commands_V: FloatArray) -> None:
        """Store this tick's commands and integrate one period with the previous ones."""
        t = self.time_s
        w = np.where(self._disturbance_until > t + 1e-12, -self._disturbance_A, 0.0)
        self.state, self.applied = self.plant.advance(self.state, self.pending, self.loads, self.topology, w)
        c = np.asarray(commands_V, dtype=float)
        self.pending = self.quantiser.command(c) if self.quantiser is not None else c.copy()
        self.tick += 1
