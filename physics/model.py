"""The grid's parameters as arrays, and the paper's printed per-DG and interconnection matrices.

Notation follows the paper (section "Networked System Model"). Per DG *i* the state is
``x_i = [V_i, I_t,i, v_i]`` — PCC voltage [V], converter current [A], integral of the
voltage error [V·s] — and

    ẋ_i = A_i x_i + B_i u_i + B_i^aw φ_i(u_i) + E_i d_i + ξ_i + g_i(x_i)        (Eq:DGCompact)

with u_i the VSC command [V], φ_i the dead-zone sat(u_i) − u_i, d_i the disturbance, ξ_i
the line coupling and g_i the constant-power-load (CPL) term. The interconnection blocks
of the paper's matrix M are C̄ (3N × L, line currents into the DG voltage rows) and C
(L × 3N, DG voltages into the lines), with C = −C̄ᵀ C_t (Eq:DGClosedLoopInputVector,
Eq:linecontroller). Every matrix is read off the one assembly of
:mod:`dcmg.physics.blocks`; nothing here performs I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmg.physics.blocks import FloatArray, Layout, Network, assemble, local_controllers
from dcmg.physics.grid import DG, Grid

__all__ = ["FloatArray", "GridArrays", "dg_matrices", "grid_arrays", "incidence_matrix", "interconnection"]


@dataclass(frozen=True)
class GridArrays:
    """Per-DG and per-line parameters as vectors, in the grid's matrix order.

    This is the vectorised form used by the equilibrium solver and the plant.
    """

    R_t_ohm: FloatArray
    L_t_H: FloatArray
    C_t_F: FloatArray
    Y_load_S: FloatArray
    I_load_A: FloatArray
    P_load_W: FloatArray
    V_ref_V: FloatArray
    vsc_min_V: FloatArray
    vsc_max_V: FloatArray
    rated_current_A: FloatArray
    R_line_ohm: FloatArray
    L_line_H: FloatArray
    incidence: FloatArray

    @property
    def n_dg(self) -> int:
        return int(self.R_t_ohm.size)

    @property
    def n_line(self) -> int:
        return int(self.R_line_ohm.size)

    def laplacian_S(self) -> FloatArray:
        """Conductance Laplacian 𝓑 R⁻¹ 𝓑ᵀ of the line network [S], N × N."""
        B = self.incidence
        return (B / self.R_line_ohm) @ B.T


@dataclass(frozen=True)
class DGMatrices:
    """Matrices of one DG in Eq. (DG_Matrix_definition): ẋ = A x + B u + B_aw φ + E d."""

    A: FloatArray
    """3 × 3 state matrix (without the CPL, which is the separate term g_i)."""
    B: FloatArray
    """3 × 1 VSC-command input matrix [0, 1/L_t, 0]ᵀ."""
    B_aw: FloatArray
    """3 × 1 dead-zone input matrix [0, 1/L_t, −K_aw]ᵀ."""
    E: FloatArray
    """3 × 3 disturbance matrix diag(1/C_t, 1/L_t, 1)."""


@dataclass(frozen=True)
class Interconnection:
    """The fixed, physical blocks of the interconnection matrix M, in the paper's DG order."""

    incidence: FloatArray
    """𝓑, N × L: +1 where a line leaves a DG, −1 where it enters."""
    C_bar: FloatArray
    """C̄, 3N × L: block (i, l) is −[𝓑_il / C_t,i, 0, 0]ᵀ."""
    C: FloatArray
    """C, L × 3N: block (l, i) is [𝓑_il, 0, 0]."""
    C_t: FloatArray
    """C_t, 3N × 3N: diag(C_t,i · I_3)."""
    E: FloatArray
    """3N × 3N: diag(E_i), the disturbance matrices of every DG."""
    owner: FloatArray
    """N × 3N: 1 where a DG state belongs to DG i (spreads per-DG weights on its rows)."""


def incidence_matrix(grid: Grid) -> FloatArray:
    """𝓑 ∈ R^{N×L}: +1 at each line's ``from`` DG, −1 at its ``to`` DG."""
    B = np.zeros((grid.n_dg, grid.n_line))
    for k, line in enumerate(grid.line):
        B[grid.index_of(line.from_dg), k] = 1.0
        B[grid.index_of(line.to_dg), k] = -1.0
    return B


def grid_arrays(grid: Grid) -> GridArrays:
    """The grid's parameters as vectors (matrix order)."""

    def vec(values: list[float]) -> FloatArray:
        return np.asarray(values, dtype=float)

    return GridArrays(
        R_t_ohm=vec([d.R_t_ohm for d in grid.dg]),
        L_t_H=vec([d.L_t_H for d in grid.dg]),
        C_t_F=vec([d.C_t_F for d in grid.dg]),
        Y_load_S=vec([d.load.conductance_S for d in grid.dg]),
        I_load_A=vec([d.load.I_A for d in grid.dg]),
        P_load_W=vec([d.load.P_W for d in grid.dg]),
        V_ref_V=vec([d.reference_V for d in grid.dg]),
        vsc_min_V=vec([d.vsc_min_V for d in grid.dg]),
        vsc_max_V=vec([d.vsc_max_V for d in grid.dg]),
        rated_current_A=vec(list(grid.rated_current_A())),
        R_line_ohm=vec([ln.R_ohm for ln in grid.line]),
        L_line_H=vec([ln.L_H for ln in grid.line]),
        incidence=incidence_matrix(grid),
    )


def _disturbance(net: Network) -> FloatArray:
    """E = diag(1/C_t, 1/L_t, 1) per DG: d enters the V, I_t and v rows of its DG."""
    lay = net.layout
    E = np.zeros((lay.size, lay.size))
    E[:, lay.V] = net.B_i
    E[:, lay.I_t] = net.B_u
    E[lay.v, lay.v] = 1.0
    return E


def dg_matrices(dg: DG, k_aw: float = 0.0) -> DGMatrices:
    """A_i, B_i, B_i^aw, E_i of Eq. (DG_Matrix_definition) for one DG.

    Parameters
    ----------
    dg
        The DG (its Z-load conductance enters A_i; the I and P parts are disturbance / CPL).
    k_aw
        Anti-windup gain K_aw,i [1/s · s/V = dimensionless per second of integration].
    """
    net = assemble(
        Layout.by_dg(1, 0),
        [dg.C_t_F],
        [dg.L_t_H],
        [dg.R_t_ohm],
        [dg.load.conductance_S],
        np.zeros((1, 0)),
        [],
        [],
    )
    ctrl = local_controllers(net, np.zeros((1, 3)), np.array([k_aw]))
    return DGMatrices(A=net.A, B=net.B_u, B_aw=ctrl.B_phi, E=_disturbance(net))


def interconnection(grid: Grid) -> Interconnection:
    """The physical blocks C̄ and C of the interconnection matrix M (and C_t, E)."""
    arr = grid_arrays(grid)
    lay = Layout.by_dg(arr.n_dg, arr.n_line)
    net = assemble(
        lay, arr.C_t_F, arr.L_t_H, arr.R_t_ohm, arr.Y_load_S, arr.incidence, arr.R_line_ohm, arr.L_line_H
    )
    dg = lay.dg_states
    capacitance = np.zeros(lay.size)
    owner = np.zeros((arr.n_dg, lay.size))
    for states in (lay.V, lay.I_t, lay.v):
        capacitance[states] = arr.C_t_F
        owner[np.arange(arr.n_dg), states] = 1.0
    return Interconnection(
        incidence=arr.incidence,
        C_bar=net.A[np.ix_(dg, lay.I_l)],
        C=arr.incidence.T @ net.C_V[:, dg],
        C_t=np.diag(capacitance[dg]),
        E=_disturbance(net)[np.ix_(dg, dg)],
        owner=owner[:, dg],
    )
