"""The networked DC-microgrid model as pure functions of a :class:`~dcmg.physics.grid.Grid`.

Notation follows the paper (section "Networked System Model"). Per DG *i* the state is
``x_i = [V_i, I_t,i, v_i]`` — PCC voltage [V], converter current [A], integral of the
voltage error [V·s] — and

    ẋ_i = A_i x_i + B_i u_i + B_i^aw φ_i(u_i) + E_i d_i + ξ_i + g_i(x_i)        (Eq:DGCompact)

with u_i the VSC command [V], φ_i the dead-zone sat(u_i) − u_i, d_i the disturbance, ξ_i
the line coupling and g_i the constant-power-load (CPL) term. Per line *l* the state is its
current I_l [A], L_l İ_l = −R_l I_l + ū_l with ū_l = Σ_i B_il V_i (Eq:LineCompact).

The interconnection blocks of the paper's matrix M are C̄ (3N × L, line currents into the
DG voltage rows) and C (L × 3N, DG voltages into the lines), with C = −C̄ᵀ C_t
(Eq:DGClosedLoopInputVector, Eq:linecontroller).

Nothing here performs I/O; all functions return new arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dcmg.physics.grid import DG, Grid, Line

FloatArray = NDArray[np.float64]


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
class LineMatrices:
    """Matrices of one line in Eq. (LineMatrices): İ = Ā I + B̄ ū + Ē w̄ (all 1 × 1)."""

    A: FloatArray
    B: FloatArray
    E: FloatArray


@dataclass(frozen=True)
class Interconnection:
    """The fixed, physical blocks of the interconnection matrix M."""

    incidence: FloatArray
    """𝓑, N × L: +1 where a line leaves a DG, −1 where it enters."""
    C_bar: FloatArray
    """C̄, 3N × L: block (i, l) is −[𝓑_il / C_t,i, 0, 0]ᵀ."""
    C: FloatArray
    """C, L × 3N: block (l, i) is [𝓑_il, 0, 0]."""
    C_t: FloatArray
    """C_t, 3N × 3N: diag(C_t,i · I_3)."""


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


def incidence_matrix(grid: Grid) -> FloatArray:
    """𝓑 ∈ R^{N×L}: +1 at each line's ``from`` DG, −1 at its ``to`` DG."""
    B = np.zeros((grid.n_dg, grid.n_line))
    for k, line in enumerate(grid.line):
        B[grid.index_of(line.from_dg), k] = 1.0
        B[grid.index_of(line.to_dg), k] = -1.0
    return B


def dg_matrices(dg: DG, k_aw: float = 0.0) -> DGMatrices:
    """A_i, B_i, B_i^aw, E_i of Eq. (DG_Matrix_definition) for one DG.

    Parameters
    ----------
    dg
        The DG (its Z-load conductance enters A_i; the I and P parts are disturbance / CPL).
    k_aw
        Anti-windup gain K_aw,i [1/s · s/V = dimensionless per second of integration].
    """
    Y = dg.load.conductance_S
    C, L, R = dg.C_t_F, dg.L_t_H, dg.R_t_ohm
    A = np.array(
        [
            [-Y / C, 1.0 / C, 0.0],
            [-1.0 / L, -R / L, 0.0],
            [1.0, 0.0, 0.0],
        ]
    )
    B = np.array([[0.0], [1.0 / L], [0.0]])
    B_aw = np.array([[0.0], [1.0 / L], [-k_aw]])
    E = np.diag([1.0 / C, 1.0 / L, 1.0])
    return DGMatrices(A=A, B=B, B_aw=B_aw, E=E)


def line_matrices(line: Line) -> LineMatrices:
    """Ā_l = −R_l/L_l, B̄_l = 1/L_l, Ē_l = 1/L_l of Eq. (LineMatrices)."""
    return LineMatrices(
        A=np.array([[-line.R_ohm / line.L_H]]),
        B=np.array([[1.0 / line.L_H]]),
        E=np.array([[1.0 / line.L_H]]),
    )


def interconnection(grid: Grid) -> Interconnection:
    """The physical blocks C̄ and C of the interconnection matrix M (and C_t)."""
    Bi = incidence_matrix(grid)
    N, L = Bi.shape
    C_bar = np.zeros((3 * N, L))
    C = np.zeros((L, 3 * N))
    for i, dg in enumerate(grid.dg):
        C_bar[3 * i, :] = -Bi[i, :] / dg.C_t_F
        C[:, 3 * i] = Bi[i, :]
    C_t = np.diag(np.repeat([d.C_t_F for d in grid.dg], 3))
    return Interconnection(incidence=Bi, C_bar=C_bar, C=C, C_t=C_t)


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


def cpl_current_A(P_W: ArrayLike, V: ArrayLike) -> FloatArray:
    """Current drawn by a constant-power load, P / V [A] (Eq. LoadModel, part iii)."""
    return np.asarray(P_W, dtype=float) / np.asarray(V, dtype=float)


def cpl_error_term(P_W: ArrayLike, C_t_F: ArrayLike, V_ref_V: ArrayLike, V_err_V: ArrayLike) -> FloatArray:
    """The CPL nonlinearity of the error dynamics, Eq. (nonlinear_scalar) [V/s]:

    g_i(Ṽ_i) = (P_L,i / C_t,i) · (1/V_r,i − 1/(Ṽ_i + V_r,i)).

    It is zero at Ṽ = 0 and has the sign of Ṽ (a CPL draws less current when V rises).
    """
    P = np.asarray(P_W, dtype=float)
    Vr = np.asarray(V_ref_V, dtype=float)
    return P / np.asarray(C_t_F, dtype=float) * (1.0 / Vr - 1.0 / (np.asarray(V_err_V, dtype=float) + Vr))


def saturate(u_V: ArrayLike, u_min_V: ArrayLike, u_max_V: ArrayLike) -> FloatArray:
    """The VSC command saturation sat(u) [V]."""
    return np.clip(np.asarray(u_V, dtype=float), u_min_V, u_max_V)


def dead_zone(u_V: ArrayLike, u_min_V: ArrayLike, u_max_V: ArrayLike) -> FloatArray:
    """The dead-zone φ(u) = sat(u) − u of Eq. (Saturation) [V]: zero inside the limits,
    negative above the upper limit, positive below the lower one."""
    u = np.asarray(u_V, dtype=float)
    return saturate(u, u_min_V, u_max_V) - u
