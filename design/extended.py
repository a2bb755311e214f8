"""The networked loop with the distributed secondary (sharing) layer, linear in its link weights.

Secondary layer of DG i, over symmetric links with weights a_ij ∈ [0, 1]:

    e_s,i = Σ_j a_ij (y_i − y_j),   y = Ĩ_t / P_n                   [pu]
    ξ̇_i  = −k_I e_s,i                                               [V/s]
    δ_i  = ξ_i − k_P e_s,i        (shift of the voltage reference)   [V]

With symmetric weights Σ_i ξ_i is conserved (zero when the layer starts from rest), so the
average reference stays at V_r; the model therefore uses ξ = U η with U an orthonormal basis
of 1⊥ (η ∈ ℝ^{N−1}), which removes that exact zero eigenvalue without changing anything.

State x = [x̃_1 … x̃_N, Ĩ_1 … Ĩ_L, η, f], x̃_i = [Ṽ_i, Ĩ_t,i, ṽ_i]. Nonlinear inputs: q_i, the
CPL's extra current (sector q_i = s Ṽ_i, s ∈ [s_lo, s_hi] S, see :mod:`dcmg.design.sectors`)
and φ_i, the VSC dead-zone. Disturbances w = [w_v (N, A), w̄ (L, V)]; performance outputs
z = [q_V Ṽ, f] with f the sharing error q_s (y − mean y) through a first-order low-pass
(the topology decides how fast sharing settles, not the fast current transients). Every matrix is affine in the link weights:
A(a) = A_0 + Σ_l a_l A_l, and the same for the unsaturated command ũ = K_u(a) x; each A_l is
G L_l C_y with L_l the link's Laplacian, so the sum is G L(a) C_y (no n × n matrix per link).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.linalg import null_space

from dcmg.design.lapack import eigenvalues
from dcmg.design.linear import zoh
from dcmg.design.local import DGPlant, LocalDesign
from dcmg.physics.blocks import FloatArray, Layout, assemble, closed_loop, local_controllers


@dataclass(frozen=True)
class SecondaryGains:
    """Scalar gains of the layer; link l contributes a_l times them."""

    k_P_V_per_pu: float
    k_I_V_per_pu_s: float


@dataclass(frozen=True)
class Performance:
    """The performance output z = [q_V Ṽ, f], f' = ω_f (q_s (y − ȳ) − f)."""

    weight_voltage: float = 0.01
    """q_V [1/V · V]."""
    weight_sharing_V_per_pu: float = 10.0
    """q_s: 1 % sharing error weighs like 0.1 V."""
    filter_per_s: float = 20.0
    """ω_f of the low-pass on the sharing error [rad/s]."""


@dataclass(frozen=True)
class ExtendedNetwork:
    """ẋ = A(a) x + B_q q + B_φ φ + B_w w, ũ = K_u(a) x, z = C_z x."""

    N: int
    L: int
    n_phys: int
    """States of the loop itself; the last N states are the performance filter."""
    links: tuple[tuple[int, int], ...]
    """Candidate links (i < j, matrix indices); a_l multiplies link l."""
    A0: FloatArray
    link_rows: FloatArray
    """n × N: G with A_l = G L_l C_y for link l of Laplacian L_l (the layer's gains folded in:
    G = −k_P B_δ on the DG rows, −k_I Uᵀ on the η rows)."""
    Ku0: FloatArray
    link_command: FloatArray
    """N × N: K with the link's command term K L_l C_y (K = k_P diag(k_V))."""
    B_q: FloatArray
    B_phi: FloatArray
    B_w: FloatArray
    C_z: FloatArray
    C_V: FloatArray
    """Rows picking Ṽ_i out of x."""
    C_y: FloatArray
    """Rows giving y_i = Ĩ_t,i / P_n,i [pu]."""
    U: FloatArray
    """ξ = U η."""
    cpl_low_S: FloatArray
    cpl_high_S: FloatArray
    """Sector of q_i: the load envelope's negative conductance relative to Y [S]."""
    cycle_basis: FloatArray
    """Columns span the line currents that inject nothing at any node (B i = 0)."""
    cpl_nominal_S: FloatArray
    """The CPL's slope at the nominal loads (geometric mean of its nominal sector) [S]."""
    layout: Layout
    """Where the DG and line states sit among the first ``layout.size`` states."""
    cpl_corners_S: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))
    """k × N: q's slope at the load envelope's inner corners (inside the sector, row per
    corner, :attr:`~dcmg.design.local.DGPlant.envelope_corners_S`) [S]; 0 rows: none."""

    @property
    def n(self) -> int:
        return self.A0.shape[0]

    def A(self, a: FloatArray) -> FloatArray:
        return self.A0 + self.link_rows @ self.laplacian_y(a)

    def Ku(self, a: FloatArray) -> FloatArray:
        return self.Ku0 + self.link_command @ self.laplacian_y(a)

    def laplacian_y(self, a: FloatArray) -> FloatArray:
        """N × n: L(a) C_y, the weighted Laplacian of the links on the per-unit currents."""
        return weighted_laplacian(self.N, self.links, a) @ self.C_y

    @property
    def A_link(self) -> tuple[FloatArray, ...]:
        """A_l of every link (n × n each; the searches use the factored :attr:`link_rows`)."""
        return tuple(self.link_rows @ link_laplacian(self.N, i, j) @ self.C_y for i, j in self.links)

    @property
    def Ku_link(self) -> tuple[FloatArray, ...]:
        """The command's term of every link (N × n each)."""
        return tuple(self.link_command @ link_laplacian(self.N, i, j) @ self.C_y for i, j in self.links)

    def A_linear(self, a: FloatArray, cpl_slope_S: FloatArray | None = None) -> FloatArray:
        """Unsaturated loop (performance filter excluded) with the CPL at a fixed slope
        (default: its slope at the nominal loads, :attr:`cpl_nominal_S`)."""
        s = self.cpl_nominal_S if cpl_slope_S is None else cpl_slope_S
        full = self.A(a) + self.B_q @ np.diag(s) @ self.C_V
        return full[: self.n_phys, : self.n_phys]


def weighted_laplacian(N: int, links: tuple[tuple[int, int], ...], a: FloatArray) -> FloatArray:
    """Σ_l a_l L_l: the N × N Laplacian of the links with weights ``a``."""
    lap = np.zeros((N, N))
    w = np.asarray(a, dtype=float).reshape(-1)
    if w.size != len(links):
        raise ValueError(f"weighted_laplacian: expected one weight per link ({len(links)}), found {w.size}")
    if links:
        i, j = np.array(links, dtype=int).T
        np.add.at(lap, (i, i), w)
        np.add.at(lap, (j, j), w)
        np.add.at(lap, (i, j), -w)
        np.add.at(lap, (j, i), -w)
    return lap


def link_laplacian(N: int, i: int, j: int) -> FloatArray:
    e = np.zeros(N)
    e[i], e[j] = 1.0, -1.0
    return np.outer(e, e)


def _embed(M: FloatArray, shape: tuple[int, int]) -> FloatArray:
    """M in the top-left corner of a zero matrix of ``shape`` (the DG and line states first)."""
    out = np.zeros(shape)
    out[: M.shape[0], : M.shape[1]] = M
    return out


def build_extended(
    plants: tuple[DGPlant, ...],
    local: tuple[LocalDesign, ...],
    incidence: FloatArray,
    R_line_ohm: FloatArray,
    L_line_H: FloatArray,
    links: tuple[tuple[int, int], ...],
    gains: SecondaryGains,
    performance: Performance = Performance(),
) -> ExtendedNetwork:
    """The DG, line and local-controller blocks of :mod:`dcmg.physics.blocks` closed with
    the secondary layer on ``links`` and the performance filter (module docstring)."""
    N, L = incidence.shape
    layout = Layout.by_dg(N, L)
    phys = assemble(
        layout,
        np.array([d.C_t_F for d in plants]),
        np.array([d.L_t_H for d in plants]),
        np.array([d.R_t_ohm for d in plants]),
        np.array([d.Y_load_S for d in plants]),
        incidence,
        R_line_ohm,
        L_line_H,
    )
    ctrl = local_controllers(phys, np.vstack([c.K for c in local]), np.array([c.K_aw for c in local]))
    nx = layout.size
    U = null_space(np.ones((1, N)))
    n_phys = nx + N - 1
    n = n_phys + N

    A0 = _embed(closed_loop(phys, ctrl), (n, n))
    Bq, Bphi, Bdelta = (_embed(M, (n, N)) for M in (phys.B_i, ctrl.B_phi, ctrl.B_delta))
    Bw = _embed(phys.B_w, (n, N + L))
    rated = np.array([d.rated_current_A for d in plants])
    C_V, C_y, Ku0 = (_embed(M, (N, n)) for M in (phys.C_V, phys.C_I / rated[:, None], ctrl.K))
    k_V = np.array([c.K[0] for c in local])
    A0[:, nx:n_phys] = Bdelta @ U
    Ku0[:, nx:n_phys] = ctrl.D_delta @ U
    # link l adds G L_l C_y to A and K L_l C_y to the command; the filter rows read y only,
    # which the layer does not change
    link_rows = -gains.k_P_V_per_pu * Bdelta
    link_rows[nx:n_phys] += -gains.k_I_V_per_pu_s * U.T
    link_command = gains.k_P_V_per_pu * np.diag(k_V)
    centre = np.eye(N) - np.ones((N, N)) / N
    # performance filter f' = ω_f (q_s (y − ȳ) − f): the sharing error that matters is the
    # slow one (the fast part is the local loops' business, not the topology's)
    fil = slice(n_phys, n)
    w_f = performance.filter_per_s
    A0[fil, :] += w_f * performance.weight_sharing_V_per_pu * centre @ C_y
    A0[fil, fil] = -w_f * np.eye(N)
    C_f = np.zeros((N, n))
    C_f[:, fil] = np.eye(N)
    C_z = np.vstack([performance.weight_voltage * C_V, C_f])
    cycles = null_space(incidence) if L > 0 else np.zeros((0, 0))
    return ExtendedNetwork(
        N=N,
        L=L,
        n_phys=n_phys,
        links=links,
        A0=A0,
        link_rows=link_rows,
        Ku0=Ku0,
        link_command=link_command,
        B_q=Bq,
        B_phi=Bphi,
        B_w=Bw,
        C_z=C_z,
        C_V=C_V,
        C_y=C_y,
        U=U,
        cpl_low_S=np.array([d.load_sector.low_S for d in plants]),
        cpl_high_S=np.array([d.load_sector.high_S for d in plants]),
        cycle_basis=cycles,
        cpl_nominal_S=np.array([np.sqrt(d.cpl.low_S * d.cpl.high_S) for d in plants]),
        layout=layout,
        cpl_corners_S=_corners(plants),
    )


def _corners(plants: tuple[DGPlant, ...]) -> FloatArray:
    """k × N slopes of the envelope's inner corners; 0 × N unless every DG has the same k."""
    counts = {len(d.envelope_corners_S) for d in plants}
    if len(counts) != 1:
        return np.zeros((0, len(plants)))
    return np.array([d.envelope_corners_S for d in plants], dtype=float).reshape(len(plants), -1).T


def with_gains(net: ExtendedNetwork, old: SecondaryGains, new: SecondaryGains) -> ExtendedNetwork:
    """``net`` (built by :func:`build_extended` with the layer's gains ``old``) with ``new``
    instead: the link terms are k_P times their rows of the loop and of the command, and
    k_I times their rows of η, so they are rescaled rather than assembled again."""
    if new == old:
        return net
    if old.k_P_V_per_pu == 0.0 or old.k_I_V_per_pu_s == 0.0:
        raise ValueError(f"with_gains: expected nonzero gains to rescale, found {old}")
    nx = net.layout.size
    rows = np.zeros(net.n)
    rows[:nx] = new.k_P_V_per_pu / old.k_P_V_per_pu
    rows[nx : net.n_phys] = new.k_I_V_per_pu_s / old.k_I_V_per_pu_s
    p = new.k_P_V_per_pu / old.k_P_V_per_pu
    return replace(net, link_rows=rows[:, None] * net.link_rows, link_command=p * net.link_command)


def mesh_fraction(net: ExtendedNetwork, eigenvector: FloatArray) -> float:
    """Share of an eigenvector's norm that is circulating line current (in the cycle space
    of the line graph). A mesh mode injects nothing at any node, so no node controller sees
    or moves it; its eigenvalue is set by the lines' R/L alone."""
    if net.cycle_basis.size == 0:
        return 0.0
    v = np.asarray(eigenvector)
    lines = v[net.layout.I_l]
    circ = net.cycle_basis @ (net.cycle_basis.T @ lines)
    return float(np.linalg.norm(circ) ** 2 / max(np.linalg.norm(v) ** 2, 1e-300))


def mesh_fractions(net: ExtendedNetwork, eigenvectors: FloatArray) -> FloatArray:
    """:func:`mesh_fraction` of every column of ``eigenvectors`` at once."""
    V = np.asarray(eigenvectors)
    if net.cycle_basis.size == 0:
        return np.zeros(V.shape[1])
    circ = net.cycle_basis @ (net.cycle_basis.T @ V[net.layout.I_l])
    total = np.maximum(np.sum(np.abs(V) ** 2, axis=0), 1e-300)
    return np.sum(np.abs(circ) ** 2, axis=0) / total


@dataclass(frozen=True)
class Modes:
    slowest_per_s: float
    """Largest real part of all eigenvalues [1/s]."""
    slowest_controllable_per_s: float
    """Largest real part among the modes that are not line-network mesh modes [1/s]."""
    mesh_modes_per_s: tuple[float, ...]


def classify_modes(net: ExtendedNetwork, A: FloatArray, threshold: float = 0.9) -> Modes:
    """Eigenvalues of a continuous-time loop, with the mesh modes (see :func:`mesh_fraction`) apart."""
    if net.cycle_basis.size == 0:  # a tree of lines has no mesh modes: the eigenvalues suffice
        w, mesh = np.linalg.eigvals(A), np.zeros(A.shape[0], dtype=bool)
    else:
        w, V = np.linalg.eig(A)
        mesh = mesh_fractions(net, V) > threshold
    rest = w[~mesh]
    return Modes(
        slowest_per_s=float(np.max(w.real)),
        slowest_controllable_per_s=float(np.max(rest.real)) if rest.size else float("-inf"),
        mesh_modes_per_s=tuple(sorted(float(x) for x in w[mesh].real)),
    )


def sampled_monodromy(
    net: ExtendedNetwork, a: FloatArray, gains: SecondaryGains, T_s: float, n_c: int, delivered: bool = True
) -> FloatArray:
    """The loop as the nodes run it, over one consensus period (n_c control ticks).

    Plant (PCC voltages, converter and line currents) under ZOH; each node integrates its
    voltage error by forward Euler; the command computed at tick k is applied over
    [k+1, k+2). The secondary layer works on the per-unit currents published at the last
    consensus tick and used one consensus period later (``dcmg.simulation.reference``): at each
    consensus tick the published snapshot becomes usable and a new one is taken; between
    them ξ integrates the fixed snapshot error every tick and δ is held. The CPL is at its
    equilibrium slope and the dead-zone at zero (unsaturated).

    Lifted state: [x_p, v (N), u_pending (N), ξ (N), y_published (N), y_usable (N)].
    ``delivered=False``: this period's consensus frames are lost, every node keeps using the
    snapshot it had (the published one is still replaced by a new one).
    """
    N, lay = net.N, net.layout
    nx = lay.size
    A_lin = net.A_linear(np.zeros(len(net.links)))[:nx, :nx]
    integ, plant = lay.v, lay.physical
    K_full = net.Ku0[:, :nx]
    Bu = net.B_phi[:nx].copy()  # the command enters the converter-current rows (1/L_t)
    Bu[integ] = 0.0
    A_open = A_lin - Bu @ K_full  # the plant without its local feedback
    Ap, Bp = A_open[np.ix_(plant, plant)], Bu[plant]
    npl = plant.size
    Ad, Bd = _plant_zoh(Ap, Bp, T_s)
    pick_V = lay.picker(lay.V)[:, plant]
    pick_I = lay.picker(lay.I_t)[:, plant]
    dg = np.arange(N)
    Pn_inv = net.C_y[dg, lay.I_t]
    Lap = sum((w * link_laplacian(N, i, j) for w, (i, j) in zip(a, net.links, strict=True)), np.zeros((N, N)))
    k_V = K_full[dg, lay.V]
    Kp = K_full[:, plant]
    # the integrator gain per V·s (a scaled model, :func:`dcmg.design.secondary.scaled`, holds
    # it per scaled unit; its v-row coefficient on V undoes the scaling: 1 in physical units)
    k_I_loc = np.diag(K_full[dg, lay.v] * net.A0[lay.v, lay.V])
    sizes = [npl, N, N, N, N, N]
    off = np.cumsum([0, *sizes])
    nz = int(off[-1])
    Z = np.eye(N)

    def blk(T: FloatArray, r: int, c: int, X: FloatArray) -> None:
        T[off[r] : off[r + 1], off[c] : off[c + 1]] = X

    # one tick with ũ = K_p x_p + k_I v − k_V δ, δ = ξ − k_P Lap y_usable; between consensus
    # ticks every tick is the same map, so the period is T_first followed by T_hold^(n_c − 1)
    T_hold = np.zeros((nz, nz))
    blk(T_hold, 0, 0, Ad)
    blk(T_hold, 0, 2, Bd)
    blk(T_hold, 1, 0, T_s * pick_V)
    blk(T_hold, 1, 1, Z)
    blk(T_hold, 1, 3, -T_s * Z)
    blk(T_hold, 1, 5, T_s * gains.k_P_V_per_pu * Lap)
    blk(T_hold, 2, 0, Kp)
    blk(T_hold, 2, 1, k_I_loc)
    blk(T_hold, 2, 3, -np.diag(k_V))
    blk(T_hold, 2, 5, gains.k_P_V_per_pu * np.diag(k_V) @ Lap)
    blk(T_hold, 3, 3, Z)
    blk(T_hold, 3, 5, -T_s * gains.k_I_V_per_pu_s * Lap)
    blk(T_hold, 4, 4, Z)
    blk(T_hold, 5, 5, Z)
    # the consensus tick: a new snapshot of this tick's per-unit currents is published ...
    T_first = T_hold.copy()
    blk(T_first, 4, 0, np.diag(Pn_inv) @ pick_I)
    blk(T_first, 4, 4, 0 * Z)
    if delivered:  # ... after the published one became usable: T ← T S with S the swap
        pub, use = slice(off[4], off[5]), slice(off[5], off[6])
        T_first[:, pub] += T_first[:, use]
        T_first[:, use] = 0.0
    if n_c == 1:
        return T_first
    return np.linalg.matrix_power(T_hold, n_c - 1) @ T_first


_ZOH_MEMO: dict[tuple[bytes, float], tuple[FloatArray, FloatArray]] = {}
_ZOH_LOCK = threading.Lock()
ZOH_MEMO_SIZE = 16
"""Plant discretisations kept (a gain fit asks for the same few: one per load corner and
control period, while the layer's gains and links change; 654 of them, 8 s, at 64 DGs)."""


def _plant_zoh(A: FloatArray, B: FloatArray, T_s: float) -> tuple[FloatArray, FloatArray]:
    """:func:`~dcmg.design.linear.zoh` of the plant without its controllers, remembered by
    value (a BLAKE2 digest of the arrays with their shapes, and T_s; the oldest forgotten
    beyond :data:`ZOH_MEMO_SIZE`). The arrays returned are read-only: every caller shares them."""
    digest = hashlib.blake2b(np.ascontiguousarray(A).tobytes(), digest_size=32)
    digest.update(np.ascontiguousarray(B).tobytes())
    digest.update(repr((A.shape, B.shape)).encode())
    key = (digest.digest(), float(T_s))
    with _ZOH_LOCK:  # the gain fit asks from several threads (:mod:`dcmg.design.parallel`)
        found = _ZOH_MEMO.get(key)
    if found is not None:
        return found
    Ad, Bd = zoh(A, B, T_s)
    Ad.flags.writeable = Bd.flags.writeable = False
    with _ZOH_LOCK:
        if key not in _ZOH_MEMO:
            if len(_ZOH_MEMO) >= ZOH_MEMO_SIZE:
                del _ZOH_MEMO[next(iter(_ZOH_MEMO))]
            _ZOH_MEMO[key] = (Ad, Bd)
        return _ZOH_MEMO[key]


def sampled_decay_per_s(
    net: ExtendedNetwork,
    a: FloatArray,
    gains: SecondaryGains,
    T_s: float,
    n_c: int,
    mesh_modes_per_s: tuple[float, ...] | None = None,
) -> tuple[float, float]:
    """(decay of all modes, decay excluding mesh modes) of the sampled loop [1/s], as
    log(spectral radius)/T_c; the conserved Σξ (eigenvalue 1) and the lifting's structural
    zeros are excluded. ``mesh_modes_per_s``: the continuous-time loop's mesh modes
    (:func:`classify_modes` of ``net.A_linear(a)``), when the caller has them already: they do
    not depend on the periods."""
    w = sampled_eigenvalues(net, a, gains, T_s, n_c)
    if mesh_modes_per_s is None:
        mesh_modes_per_s = classify_modes(net, net.A_linear(np.asarray(a))).mesh_modes_per_s
    return decays_per_s(w, mesh_modes_per_s, n_c * T_s)


def sampled_eigenvalues(
    net: ExtendedNetwork, a: FloatArray, gains: SecondaryGains, T_s: float, n_c: int
) -> np.ndarray:
    """The eigenvalues of the sampled loop over one consensus period
    (:func:`sampled_monodromy`) that can decay: without the conserved Σξ (eigenvalue 1) and
    the lifting's structural zeros."""
    Mono = sampled_monodromy(net, a, gains, T_s, n_c)
    # the snapshot usable at the start of a period is replaced before it is read: its columns
    # are exactly zero, so its eigenvalues are exact zeros and the rest are those of the others
    live = np.flatnonzero(np.any(Mono != 0.0, axis=0))
    # remove Σξ: it is conserved exactly (its row is the identity on the sum)
    w = eigenvalues(Mono[np.ix_(live, live)])  # GIL released: a gain fit runs several at once
    one = np.argmin(np.abs(w - 1.0))
    w = np.delete(w, one)
    return w[np.abs(w) > 1e-12]


def decays_per_s(w: np.ndarray, mesh_modes_per_s: tuple[float, ...], T_c: float) -> tuple[float, float]:
    """(decay of all modes, decay excluding mesh modes) [1/s] of the sampled eigenvalues
    ``w`` (:func:`sampled_eigenvalues`) over a consensus period ``T_c`` [s]: each mesh mode
    of the continuous-time loop takes the eigenvalue nearest its image e^{λ T_c}."""
    mesh = np.exp(np.array(mesh_modes_per_s) * T_c)
    keep = np.ones(w.size, dtype=bool)
    for m in mesh:
        k = int(np.argmin(np.abs(w - m) + (~keep) * 1e9))
        keep[k] = False
    total = float(np.log(np.max(np.abs(w))) / T_c)
    rest = w[keep]
    return total, float(np.log(np.max(np.abs(rest))) / T_c) if rest.size else float("-inf")
