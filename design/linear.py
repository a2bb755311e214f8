"""The linearised networked closed loop, for eigenvalues, H∞ norms and sampled-data checks.

State order: [x̃_1, …, x̃_N, Ĩ_1, …, Ĩ_L] with x̃_i = [Ṽ_i, Ĩ_t,i, ṽ_i]. The CPL is
linearised at its equilibrium slope −P/V_r² (one member of the certified sector), the
dead-zone at zero (unsaturated). Inputs w = [w_v (N, A), w̄ (L, V)], outputs z = Ṽ (N, V).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from dcmg.physics.blocks import FloatArray, Layout, assemble, local_controllers


@dataclass(frozen=True)
class LinearNetwork:
    """ẋ = A x + B_u u_cmd + B_w w, z = C_z x; the converter command enters through B_u."""

    A_open: FloatArray
    """Plant without local feedback (commands held at u_S)."""
    B_u: FloatArray
    """N columns: ∂ẋ/∂u_i [1/H]."""
    K: FloatArray
    """N × n static feedback of the local controllers (ũ = K x)."""
    B_w: FloatArray
    C_z: FloatArray
    layout: Layout
    """Where each DG's V, I_t, v and each line's I_l sit in x."""

    @property
    def A(self) -> FloatArray:
        """Closed loop with continuous-time local feedback."""
        return self.A_open + self.B_u @ self.K


def build_linear_network(
    incidence: FloatArray,
    R_t: FloatArray,
    L_t: FloatArray,
    C_t: FloatArray,
    conductance_S: FloatArray,
    R_line: FloatArray,
    L_line: FloatArray,
    gains: FloatArray,
) -> LinearNetwork:
    """Assemble the linear networked model from :mod:`dcmg.physics.blocks`.

    Parameters
    ----------
    conductance_S
        Net small-signal conductance at each PCC: Y_L − P_L/V_r² [S].
    gains
        N × 3 local gains [k_V, k_C, k_I] per DG.
    """
    N, L = incidence.shape
    layout = Layout.by_dg(N, L)
    net = assemble(layout, C_t, L_t, R_t, conductance_S, incidence, R_line, L_line)
    K = local_controllers(net, gains, np.zeros(N)).K
    return LinearNetwork(A_open=net.A, B_u=net.B_u, K=K, B_w=net.B_w, C_z=net.C_V, layout=layout)


def hinf_norm(
    A: FloatArray, B: FloatArray, C: FloatArray, w_min: float = 1e-3, w_max: float = 1e5
) -> tuple[float, float]:
    """max_ω σ_max(C (jωI − A)⁻¹ B) and its frequency [rad/s], by a log sweep refined
    around the peak (A must be Hurwitz)."""
    n = A.shape[0]
    eye = np.eye(n)

    def gain(w: float) -> float:
        return float(np.linalg.svd(C @ np.linalg.solve(1j * w * eye - A, B), compute_uv=False)[0])

    grid = np.logspace(np.log10(w_min), np.log10(w_max), 600)
    values = np.array([gain(w) for w in grid])
    values = np.append(values, float(np.linalg.svd(C @ np.linalg.solve(-A, B), compute_uv=False)[0]))
    k = int(np.argmax(values[:-1]))
    best_w, best = (0.0, values[-1]) if values[-1] >= values[k] else (grid[k], values[k])
    if best_w > 0:
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        for w in np.linspace(lo, hi, 400):
            g = gain(w)
            if g > best:
                best, best_w = g, w
    return best, best_w


def zoh(A: FloatArray, B: FloatArray, T_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretisation (A_d, B_d) of ẋ = A x + B u over T_s [s]."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * T_s)
    return E[:n, :n], E[:n, n:]


def sampled_spectral_radius(net: LinearNetwork, T_s: float) -> float:
    """Spectral radius of the loop as the nodes run it.

    The plant (PCC voltages, converter and line currents) is held by a ZOH over each
    period; each node integrates its voltage error by forward Euler, v_{k+1} = v_k + T_s Ṽ_k,
    and the command computed from the samples at k is applied over [k+1, k+2) — one tick
    of computation delay.
    """
    m = N = net.B_u.shape[1]
    integ, plant = net.layout.v, net.layout.physical
    Ap = net.A_open[np.ix_(plant, plant)]
    Bp = net.B_u[plant]
    np_ = plant.size
    Ad, Bd = zoh(Ap, Bp, T_s)
    Kp = net.K[:, plant]
    Kv = net.K[:, integ]  # N × N diagonal (k_I)
    volt = net.layout.picker(net.layout.V)[:, plant]  # picks Ṽ_i out of the plant state
    # z = [x_p, v, u]
    top = np.hstack([Ad, np.zeros((np_, N)), Bd])
    mid = np.hstack([T_s * volt, np.eye(N), np.zeros((N, m))])
    bottom = np.hstack([Kp, Kv, np.zeros((m, m))])
    return float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, mid, bottom])))))


def largest_stable_period(net: LinearNetwork, upper_s: float = 0.05) -> float:
    """Largest control period [s] for which the sampled-data loop is stable (bisection;
    the loop is assumed stable for small periods)."""
    lo, hi = 1e-6, upper_s
    if sampled_spectral_radius(net, hi) < 1.0:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if sampled_spectral_radius(net, mid) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo
