"""The DG, line and local-controller equations, written once, and their assembly.

Every linear model of the microgrid — the plant's linear part, the designer's local DG
model, the linear and the extended networks, the paper's printed matrices — is assembled
here, so a sign or a unit is fixed in one place. The equations are linear, so they hold
for absolute values and for errors around an operating point alike.

DG *i* (converter filter and the impedance part of its ZIP load; states V [V], I_t [A];
inputs u, the VSC voltage [V], and i, the current injected into the PCC [A]):

    C_t V̇   = −g V + I_t + i          g: PCC conductance [S] — Y_L, or Y_L minus a CPL slope
    L_t İ_t = −V − R_t I_t + u

Line *l* (state I_l [A]; input the voltage across it, v_l [V]):

    L_l İ_l = −R_l I_l + v_l

Interconnection through the incidence 𝓑 (N × L, +1 where a line leaves a DG):

    v_l = Σ_i 𝓑_il V_i + w̄_l,      i_i = −Σ_l 𝓑_il I_l + w_v,i

Local controller of DG *i* (state v [V·s], the integral of the voltage error; inputs the
reference shift δ [V], the dead-zone φ = sat(u) − u [V] and the distributed command u_G [V]):

    v̇ = (Ṽ − δ) − K_aw φ,      ũ = k_V (Ṽ − δ) + k_C Ĩ_t + k_I v + u_G,      u = ũ + φ

Nothing here performs I/O; every function returns new arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IndexArray = NDArray[np.intp]


@dataclass(frozen=True)
class Layout:
    """Where each named state sits in a networked state vector.

    ``by_dg`` interleaves each DG's states ([V_i, I_t,i, v_i] per DG, then the lines), the
    paper's order and the designer's; ``by_signal`` groups them ([V, I_t, I_l]), the plant's.
    """

    V: IndexArray
    """Index of V_i (PCC voltage [V]) per DG."""
    I_t: IndexArray
    """Index of I_t,i (converter current [A]) per DG."""
    v: IndexArray
    """Index of v_i (voltage-error integral [V·s]) per DG; empty without controllers."""
    I_l: IndexArray
    """Index of I_l (line current [A]) per line."""

    @classmethod
    def by_dg(cls, n_dg: int, n_line: int, integrators: bool = True) -> Layout:
        per = 3 if integrators else 2
        first = per * np.arange(n_dg)
        v = first + 2 if integrators else np.zeros(0, dtype=np.intp)
        return cls(first, first + 1, v, per * n_dg + np.arange(n_line))

    @classmethod
    def by_signal(cls, n_dg: int, n_line: int) -> Layout:
        k = np.arange(n_dg)
        return cls(k, n_dg + k, np.zeros(0, dtype=np.intp), 2 * n_dg + np.arange(n_line))

    @property
    def n_dg(self) -> int:
        return int(self.V.size)

    @property
    def n_line(self) -> int:
        return int(self.I_l.size)

    @property
    def size(self) -> int:
        return int(self.V.size + self.I_t.size + self.v.size + self.I_l.size)

    @property
    def dg_states(self) -> IndexArray:
        """Indices of every DG state (DG order, then V, I_t, v within a DG)."""
        cols = [self.V, self.I_t] + ([self.v] if self.v.size else [])
        return np.column_stack(cols).ravel()

    @property
    def physical(self) -> IndexArray:
        """Indices of the physical states (all but the integrators), ascending."""
        return np.setdiff1d(np.arange(self.size), self.v)

    def picker(self, index: IndexArray) -> FloatArray:
        """The 0/1 matrix (len(index) × size) that reads the states at ``index``."""
        S = np.zeros((index.size, self.size))
        S[np.arange(index.size), index] = 1.0
        return S


@dataclass(frozen=True)
class Network:
    """ẋ = A x + B_u u + B_i w_v + B_l w̄ of DGs and lines, commands held (no feedback)."""

    layout: Layout
    A: FloatArray
    B_u: FloatArray
    """n × N: the VSC voltages u [V] (1/L_t in the I_t rows)."""
    B_i: FloatArray
    """n × N: current injected at each PCC, w_v [A] (1/C_t in the V rows)."""
    B_l: FloatArray
    """n × L: voltage in series with each line, w̄ [V] (1/L_l in the I_l rows)."""

    @property
    def B_w(self) -> FloatArray:
        """Both disturbances, w = [w_v, w̄]."""
        return np.hstack([self.B_i, self.B_l])

    @property
    def C_V(self) -> FloatArray:
        """N × n: reads the PCC voltages."""
        return self.layout.picker(self.layout.V)

    @property
    def C_I(self) -> FloatArray:
        """N × n: reads the converter currents."""
        return self.layout.picker(self.layout.I_t)


def assemble(
    layout: Layout,
    C_t_F: FloatArray,
    L_t_H: FloatArray,
    R_t_ohm: FloatArray,
    conductance_S: FloatArray,
    incidence: FloatArray,
    R_line_ohm: FloatArray,
    L_line_H: FloatArray,
) -> Network:
    """The DG and line blocks of the module docstring, connected through ``incidence``.

    With integrators in ``layout`` their rows get v̇ = V (the rest of the controller is
    :func:`local_controllers`). All parameters are per DG (N) or per line (L) arrays.
    """
    C, L, R, g = (np.asarray(a, dtype=float) for a in (C_t_F, L_t_H, R_t_ohm, conductance_S))
    Bi = np.asarray(incidence, dtype=float)
    Rl, Ll = np.asarray(R_line_ohm, dtype=float), np.asarray(L_line_H, dtype=float)
    V, I, Il = layout.V, layout.I_t, layout.I_l
    n, N, nl = layout.size, layout.n_dg, layout.n_line
    A = np.zeros((n, n))
    A[V, V] = -g / C
    A[V, I] = 1.0 / C
    A[np.ix_(V, Il)] = -Bi / C[:, None]
    A[I, V] = -1.0 / L
    A[I, I] = -R / L
    A[np.ix_(Il, V)] = Bi.T / Ll[:, None]
    A[Il, Il] = -Rl / Ll
    A[layout.v, V[: layout.v.size]] = 1.0
    B_u, B_i, B_l = np.zeros((n, N)), np.zeros((n, N)), np.zeros((n, nl))
    B_u[I, np.arange(N)] = 1.0 / L
    B_i[V, np.arange(N)] = 1.0 / C
    B_l[Il, np.arange(nl)] = 1.0 / Ll
    return Network(layout=layout, A=A, B_u=B_u, B_i=B_i, B_l=B_l)


@dataclass(frozen=True)
class LocalControllers:
    """The local controllers of every DG on a layout with integrators:
    ũ = K x + D_δ δ + u_G, and the inputs δ and φ of the closed loop."""

    K: FloatArray
    """N × n static feedback [k_V, k_C, k_I] on each DG's own states."""
    D_delta: FloatArray
    """N × N: ∂ũ/∂δ = −diag(k_V)."""
    B_delta: FloatArray
    """n × N: ∂ẋ/∂δ, through the converter (B_u D_δ) and the integrator (−1)."""
    B_phi: FloatArray
    """n × N: ∂ẋ/∂φ, through the converter (B_u) and the anti-windup (−K_aw)."""


def local_controllers(net: Network, gains: FloatArray, K_aw: FloatArray) -> LocalControllers:
    """The controller block of the module docstring for every DG.

    ``gains`` is N × 3 ([k_V (V/V), k_C (V/A), k_I (V/(V·s))] per DG), ``K_aw`` the N
    anti-windup gains [1].
    """
    lay = net.layout
    if lay.v.size != lay.n_dg:
        raise ValueError(
            f"local_controllers: expected a layout with {lay.n_dg} integrators, found {lay.v.size}"
        )
    G = np.asarray(gains, dtype=float).reshape(lay.n_dg, 3)
    rows = np.arange(lay.n_dg)
    K = np.zeros((lay.n_dg, lay.size))
    K[rows, lay.V], K[rows, lay.I_t], K[rows, lay.v] = G[:, 0], G[:, 1], G[:, 2]
    D_delta = -np.diag(G[:, 0])
    integ = lay.picker(lay.v).T
    B_delta = net.B_u @ D_delta - integ
    B_phi = net.B_u - integ * np.asarray(K_aw, dtype=float)[None, :]
    return LocalControllers(K=K, D_delta=D_delta, B_delta=B_delta, B_phi=B_phi)


def closed_loop(net: Network, controllers: LocalControllers) -> FloatArray:
    """A + B_u K: the state matrix with every local feedback closed (δ = φ = u_G = 0)."""
    return net.A + net.B_u @ controllers.K
