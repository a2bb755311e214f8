"""The microgrid plant: DG filters with saturating VSCs, RL lines and ZIP loads.

One model, used by the reference simulation and by the runtime's plant process.
States x = [V (N), I_t (N), I_l (L)] (V, A, A):

    C_t V̇   = I_t − Y_L V − Ī_L − P_L / V − 𝓑 I_l + w_v
    L_t İ_t = −V − R_t I_t + sat(u)
    L_l İ_l = −R_l I_l + 𝓑ᵀ V

Between control ticks the command is held (zero-order hold). Integration is exponential
Euler on sub-steps of h = T_s / m: the linear part (filters, impedance loads, lines) is
propagated exactly by its matrix exponential — it copes with any stiffness — and the
current-load and CPL currents are held over each sub-step. The local error is
O(h² · d(P/V)/dt); m = 4 at T_s = 1 ms is the default and is stated in every result.
Tripped lines are removed from 𝓑; a tripped converter has its current held at zero.
The linear part is :func:`dcmg.physics.blocks.assemble` in the signal-grouped layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.linalg import expm

from dcmg.jit import jit
from dcmg.physics.blocks import Layout, assemble
from dcmg.physics.model import FloatArray, GridArrays


@dataclass(frozen=True)
class Loads:
    """The loads at every PCC right now."""

    Y_S: FloatArray
    I_A: FloatArray
    P_W: FloatArray


@dataclass(frozen=True)
class Topology:
    """Which lines and converters are in service."""

    line_in_service: tuple[bool, ...]
    dg_in_service: tuple[bool, ...]


@dataclass(frozen=True)
class PlantState:
    V_V: FloatArray
    I_t_A: FloatArray
    I_line_A: FloatArray

    def vector(self, layout: Layout) -> FloatArray:
        """The state vector in ``layout``'s order."""
        x = np.empty(layout.size)
        x[layout.V], x[layout.I_t], x[layout.I_l] = self.V_V, self.I_t_A, self.I_line_A
        return x

    @classmethod
    def from_vector(cls, x: FloatArray, layout: Layout) -> PlantState:
        return cls(x[layout.V], x[layout.I_t], x[layout.I_l])


@dataclass
class Plant:
    """The plant's parameters and a cache of discretisations (one per load/topology)."""

    grid: GridArrays
    period_s: float
    substeps: int = 4
    compiled: bool = True
    """Sub-steps by the compiled kernel (numba, loaded at the first step); False: the same
    kernel as Python, for a few steps where loading the compiler would cost more."""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_dg(self) -> int:
        return self.grid.n_dg

    @cached_property
    def layout(self) -> Layout:
        """The plant's state order: x = [V (N), I_t (N), I_l (L)]."""
        return Layout.by_signal(self.grid.n_dg, self.grid.n_line)

    def nominal_loads(self) -> Loads:
        return Loads(self.grid.Y_load_S.copy(), self.grid.I_load_A.copy(), self.grid.P_load_W.copy())

    def full_topology(self) -> Topology:
        return Topology(tuple([True] * self.grid.n_line), tuple([True] * self.grid.n_dg))

    def _matrices(self, Y: FloatArray, topo: Topology) -> FloatArray:
        """The linear part's state matrix with impedance loads ``Y`` [S] and ``topo``."""
        g, lay = self.grid, self.layout
        in_service = np.array(topo.line_in_service, dtype=bool)
        Bi = g.incidence * in_service.astype(float)[None, :]
        A = assemble(lay, g.C_t_F, g.L_t_H, g.R_t_ohm, Y, Bi, g.R_line_ohm, g.L_line_H).A
        A[lay.I_l[~in_service], :] = 0.0  # a tripped line carries no current
        return A

    def discretisation(self, loads: Loads, topo: Topology) -> tuple[FloatArray, FloatArray]:
        """(Φ, Γ) of one sub-step: x⁺ = Φ x + Γ f, with f the held forcing."""
        key = (loads.Y_S.tobytes(), topo)
        if key not in self._cache:
            A = self._matrices(loads.Y_S, topo)
            n = A.shape[0]
            M = np.zeros((2 * n, 2 * n))
            M[:n, :n] = A
            M[:n, n:] = np.eye(n)
            E = expm(M * (self.period_s / self.substeps))
            self._cache[key] = (E[:n, :n], E[:n, n:])
        return self._cache[key]

    def _step_matrices(self, loads: Loads, topo: Topology):
        """(Φ, Γ_u, Γ_V, converters off) for the loads and topology in force; kept until
        either object changes (events replace them)."""
        last = self._cache.get("last")
        if last is not None and last[0] is loads and last[1] is topo:
            return last[2]
        g, lay = self.grid, self.layout
        Phi, Gam = self.discretisation(loads, topo)
        off = ~np.array(topo.dg_in_service, dtype=np.bool_)
        mats = (Phi, Gam[:, lay.I_t] / g.L_t_H, Gam[:, lay.V] / g.C_t_F, off)
        self._cache["last"] = (loads, topo, mats)
        return mats

    def dc_steady_state(self, V_V: FloatArray, loads: Loads, topo: Topology | None = None) -> PlantState:
        """The DC steady state with PCC voltages ``V_V`` under ``loads``: converter currents
        from the current balance at each PCC, line currents from the voltage differences."""
        V = np.asarray(V_V, dtype=float)
        I_t = self.grid.laplacian_S() @ V + loads.Y_S * V + loads.I_A + loads.P_W / V
        return self.steady_state(V, I_t, topo)

    def steady_state(self, V_V: FloatArray, I_t_A: FloatArray, topo: Topology | None = None) -> PlantState:
        """A consistent initial state: given voltages and converter currents, the line
        currents of the DC steady state."""
        topo = topo or self.full_topology()
        in_service = np.array(topo.line_in_service, dtype=float)
        I_line = in_service * (self.grid.incidence.T @ V_V) / self.grid.R_line_ohm
        return PlantState(np.asarray(V_V, dtype=float).copy(), np.asarray(I_t_A, dtype=float).copy(), I_line)

    def vector_field(
        self,
        state: PlantState,
        command_V: FloatArray,
        loads: Loads,
        topo: Topology | None = None,
        disturbance_A: FloatArray | None = None,
    ) -> FloatArray:
        """ẋ of the continuous model :meth:`advance` integrates, in :attr:`layout`'s order
        [V/s, A/s, A/s]: the linear part of the module docstring driven by sat(u) in the
        converter rows and by the PCC forcing −Ī_L − P_L/V + w in the capacitor rows (the
        certificate linearises it; :meth:`advance` holds the forcing over each sub-step)."""
        g, lay = self.grid, self.layout
        topo = topo or self.full_topology()
        key = ("A", loads.Y_S.tobytes(), topo)
        if key not in self._cache:
            self._cache[key] = self._matrices(loads.Y_S, topo)
        V = state.V_V
        forcing = -loads.I_A - loads.P_W / V + (0.0 if disturbance_A is None else disturbance_A)  # [A]
        u_sat = np.minimum(np.maximum(command_V, g.vsc_min_V), g.vsc_max_V)
        dx = self._cache[key] @ state.vector(lay)
        dx[lay.V] += forcing / g.C_t_F
        dx[lay.I_t] += u_sat / g.L_t_H
        dx[lay.I_t[~np.array(topo.dg_in_service, dtype=np.bool_)]] = (
            0.0  # a tripped converter's current is held
        )
        return dx

    def advance(
        self,
        state: PlantState,
        command_V: FloatArray,
        loads: Loads,
        topo: Topology,
        disturbance_A: FloatArray | None = None,
    ) -> tuple[PlantState, FloatArray]:
        """Integrate one control period with the command held. Returns the new state and
        the applied (saturated) VSC voltage [V]."""
        g, lay = self.grid, self.layout
        u_sat = np.minimum(np.maximum(command_V, g.vsc_min_V), g.vsc_max_V)
        Phi, G_u, G_V, off = self._step_matrices(loads, topo)
        constant = -loads.I_A if disturbance_A is None else disturbance_A - loads.I_A  # [A]
        step = integrate if self.compiled else integrate.python
        x = step(
            Phi, G_u, G_V, u_sat, constant, loads.P_W, state.vector(lay), off, self.substeps, lay.V, lay.I_t
        )
        return PlantState.from_vector(x, lay), u_sat


@jit
def integrate(Phi, G_u, G_V, u_sat, constant, P, x, off, substeps, iV, iI):
    """``substeps`` exponential-Euler sub-steps with the command held:
    x ← Φ x + Γ_u sat(u) + Γ_V (−Ī_L − P_L / V + w), converter currents of tripped DGs
    (``off``) held at zero; ``iV``, ``iI``: where V and I_t sit in x. Returns the new state
    vector (a new array)."""
    n, N = x.shape[0], P.shape[0]
    drive = np.zeros(n)  # the held command's part of the forcing, the same every sub-step
    for r in range(n):
        for c in range(N):
            drive[r] += G_u[r, c] * u_sat[c]
    f = np.empty(N)
    for _ in range(substeps):
        for c in range(N):
            f[c] = constant[c] - P[c] / x[iV[c]]
        nxt = np.empty(n)
        for r in range(n):
            linear = 0.0
            for c in range(n):
                linear += Phi[r, c] * x[c]
            forced = 0.0
            for c in range(N):
                forced += G_V[r, c] * f[c]
            nxt[r] = linear + drive[r] + forced
        for c in range(N):
            if off[c]:
                nxt[iI[c]] = 0.0
        x = nxt
    return x
