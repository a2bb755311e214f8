"""Co-design of the distributed secondary (sharing) layer and its communication topology.

Why this layer (docs/theory.md §6): with fixed references and integral voltage action the
steady-state currents are set by the references and the loads, so consensus inside the
current loop cannot change sharing; shifting the references can. The layer of
:mod:`dcmg.design.extended` (a PI on the per-unit sharing error over symmetric links) makes
sharing exact at steady state on every connected topology and keeps the average reference.

Certificate: one network LMI (solved through a Riccati equation per multiplier choice,
:func:`certify_layer`) with a quadratic storage xᵀPx of the whole linear part and
S-procedure multipliers for every DG's CPL sector (λ_i) and regional dead-zone sector (τ_i):

    V̇ + zᵀz − γ² wᵀw + Σ λ_i σ_i + Σ 2 τ_i ζ_i ≤ −ε|·|²,
    σ_i = −(q_i − s_lo Ṽ_i)(q_i − s_hi Ṽ_i) ≥ 0,   ζ_i = −φ_i(φ_i + θ ũ_i) ≥ 0,

a quadratic form in (x, q, φ, w). The sector [s_lo, s_hi] of q_i is that of the whole load
envelope (:mod:`dcmg.design.envelope`): CPLs over their power range and the impedance load
down to its smallest share. It holds for every such load and every dead-zone state inside
the regional sector, so it certifies the nonlinear loop in that region with L2 gain γ from
w to z. When no storage exists with the local design's θ, smaller θ are tried
(:data:`THETA_LADDER`): a smaller certified command region. It is not compositional (P is
full), which is what lets the sharing layer be certified at all (the per-channel indices of the local design cannot,
§4.4).

Gains: (k_P, k_I) searched in the grid's own units (:func:`gain_units`, :func:`fit_gains`) for
the fastest sampled-data decay at the worst end of the load envelope, on every candidate link.
Topology: greedy forward selection on c_γ H2² + w_c Σ c_l a_l (H2 of the filtered
sharing error; :func:`select_topology`), keeping the graph connected (a disconnected layer
has a conserved sharing error per component) and the sampled loop stable; the LMI then
certifies the chosen topology (docs/theory.md §6 says why not alternating LMI steps).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np
from scipy.linalg import schur, solve
from scipy.linalg.lapack import dtrsyl as trsyl

from dcmg.contract.gainfile import Timing
from dcmg.design.extended import (
    ExtendedNetwork,
    Modes,
    Performance,
    SecondaryGains,
    build_extended,
    classify_modes,
    decays_per_s,
    sampled_decay_per_s,
    sampled_eigenvalues,
    with_gains,
)
from dcmg.design.lapack import eigenvalues, schur_stable_first
from dcmg.design.local import DGPlant, LocalDesign
from dcmg.design.parallel import ordered
from dcmg.errors import InfeasibleDesign
from dcmg.physics.model import FloatArray

RICCATI_MARGIN = 1e-6
"""Added to the Riccati equation's Q so that its storage is strictly feasible (scaled units)."""
THETA_LADDER = (0.5, 0.4, 0.3, 0.2, 0.1)
"""Dead-zone sectors tried, in order, after the local design's θ: a smaller θ certifies a
smaller command region (headroom / (1 − θ)) but weighs less on the LMI."""
SCREEN_ABOVE = 40
"""Beyond this many open candidate links, a round of the topology search scores exactly
only the :data:`SCREENED` links the H2 gradient ranks best (two Lyapunov equations for
all candidates instead of one per candidate)."""
SCREENED = 4
LARGE_STATES = 300
"""Beyond this many states (about 40 DGs) every round is screened and batched whatever the
number of open links: an exact trial costs a Lyapunov equation of that size (0.35 s at
64 DGs, n = 402), and a 40-link round of them took 14 s."""
BATCH_ABOVE = 80
"""Beyond this many open candidate links a round first tries to add, at once, half of the
links whose gradient predicts a lower J (then a quarter, …, down to two)."""


@dataclass(frozen=True)
class GainSearch:
    """The (k_P, k_I) search, in the grid's own units (:func:`gain_units`).

    k_P = s · k_ref and k_I = k_P · r · ω_ref, with s and r searched on a log scale: a
    coarse scan of s, then of r, then log-halving steps around the best point.
    """

    scales: tuple[float, ...] = tuple(2.0**k for k in range(-6, 4))
    """s = k_P / k_ref of the coarse scan."""
    zero_ratios: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4)
    """r = (k_I / k_P) / ω_ref: the PI zero against the voltage loop's integral pole. The
    refinement stays within this range: the linear search does not see the reference-shift
    clip, and a faster integral (r ≈ 0.8 on the generated 8-DG grid) winds ξ into it after a
    load step, leaving the average voltage 0.56 V off (Σ ξ no longer zero)."""
    refine_steps: int = 3
    """Log-halving steps of the local refinement (each tries ×2^(±1/2^k) in s and in r)."""


@dataclass(frozen=True)
class SecondaryOptions:
    control_period_s: float
    consensus_period_s: float
    theta: float = 0.75
    """Regional dead-zone sector parameter (the local design's)."""
    cost_gamma: float = 1.0
    cost_weight: float = 1.0
    """w_c: weight of the communication cost Σ c_l a_l against c_γ γ²."""
    performance: Performance = field(default_factory=Performance)
    search: GainSearch = field(default_factory=lambda: GainSearch())
    robust: bool = True
    """Fit the gains stable also over :func:`robust_periods` (else at the design point only)."""


@dataclass(frozen=True)
class SecondaryDesign:
    gains: SecondaryGains
    links: tuple[tuple[int, int], ...]
    """Kept links (i < j, matrix indices)."""
    weights: FloatArray
    """a_l ∈ (0, 1] of each kept link."""
    gamma: float
    communication_cost: float
    P: FloatArray
    lam: FloatArray
    tau: FloatArray
    theta: float
    """Regional dead-zone sector the certificate uses: it holds while |ũ_i| ≤ headroom_i / (1 − θ)
    (at most the local design's θ; smaller when the load envelope needs it)."""
    performance: Performance
    """The output γ refers to."""
    modes: Modes
    """Continuous-time loop at the equilibrium CPL slope."""
    sampled_decay_per_s: float
    sampled_decay_controllable_per_s: float
    network: ExtendedNetwork
    """The scaled model the LMI was solved on (P, λ, τ refer to it)."""
    state_scale: FloatArray | None = None
    """The coordinates P refers to: x = diag(state_scale) x̂, x the physical states in the
    order of ``network.layout`` (then η, ξ = U η, and the performance filter). Read by the
    independent certificate, which builds its own model in these coordinates."""


def lmi_blocks(
    net: ExtendedNetwork,
    a: FloatArray,
    P: FloatArray,
    lam: FloatArray,
    tau: FloatArray,
    g: float,
    theta: float,
) -> FloatArray:
    """The quadratic form of the dissipation inequality in ζ = [x, q, φ, w]."""
    A, Ku = net.A(a), net.Ku(a)
    N, m = net.N, net.B_w.shape[1]
    lo, hi = net.cpl_low_S, net.cpl_high_S
    diag = np.diag
    xx = P @ A + A.T @ P + net.C_z.T @ net.C_z - net.C_V.T @ diag(lam * lo * hi) @ net.C_V
    xq = P @ net.B_q + net.C_V.T @ diag(lam * (lo + hi) / 2)
    xphi = P @ net.B_phi - theta * Ku.T @ diag(tau)
    xw = P @ net.B_w
    z_nn, z_nm = np.zeros((N, N)), np.zeros((N, m))
    return np.block(
        [
            [xx, xq, xphi, xw],
            [xq.T, -diag(lam), z_nn, z_nm],
            [xphi.T, z_nn, -2 * diag(tau), z_nm],
            [xw.T, z_nm.T, z_nm.T, -g * np.eye(m)],
        ]
    )


def _scaling(net: ExtendedNetwork) -> FloatArray:
    """Diagonal state scaling x = T x̂ that brings the integrator states (V·s) to volts."""
    t = np.ones(net.n)
    t[net.layout.v] = 1e-2
    return t


def scaled(net: ExtendedNetwork) -> ExtendedNetwork:
    """The model in the coordinates the storage P refers to (integrator states in volts)."""
    t = _scaling(net)
    T, Ti = np.diag(t), np.diag(1.0 / t)
    return replace(
        net,
        A0=Ti @ net.A0 @ T,
        link_rows=Ti @ net.link_rows,
        Ku0=net.Ku0 @ T,
        B_q=Ti @ net.B_q,
        B_phi=Ti @ net.B_phi,
        B_w=Ti @ net.B_w,
        C_z=net.C_z @ T,
        C_V=net.C_V @ T,
        C_y=net.C_y @ T,
    )


def riccati_storage(
    net: ExtendedNetwork, a: FloatArray, lam: FloatArray, tau: FloatArray, g: float, theta: float
):
    """The storage P that makes the dissipation LMI hold for *fixed* multipliers, or None.

    With the multipliers fixed the LMI is [[He(PA) + Q, PB + S], [·, R]] ≺ 0 with
    R = −diag(λ, 2τ, γ²) ≺ 0; by the Schur complement and the KYP lemma it is feasible iff
    the Riccati equation AᵀP + PA + Q − (PB + S) R⁻¹ (PB + S)ᵀ + εI = 0 has a stabilising
    solution (:func:`stabilising_riccati`), which then satisfies it. The solution is accepted only if it is positive
    definite and the assembled LMI is negative definite (checked here, and again by the
    certificate)."""
    found = _riccati_candidate(net, a, lam, tau, g, theta, RICCATI_MARGIN)
    if found is None:
        return None
    P, M, top = found
    if top < -MARGINAL_SCALED:
        return P
    if top >= 0.0:
        return None
    # marginal at the entries' scale: the margin again, at the scale of the form's diagonal
    found = _riccati_candidate(net, a, lam, tau, g, theta, MARGINAL_SCALED * 10 * _diagonal_scale(M, net.n))
    return None if found is None or found[2] >= -MARGINAL_SCALED else found[0]


MARGINAL_SCALED = 1e-9
"""A storage is taken only if its LMI's largest eigenvalue, after the congruence to unit
diagonal (:func:`unit_diagonal_max_eig`), is below −this; else the Riccati equation is solved
again with the margin 10× this times the form's largest state diagonal entry. The fixed
margin :data:`RICCATI_MARGIN` is small beside the entries of a fast loop's form: on the
built-in grid at T_s = 0.05 ms and T_c = 50 ms the storage's LMI was −9.5e-13 at unit
diagonal, and the independent certificate, rebuilding it from the running code (to 3e-11),
found it +1.37; the built-in grid at 1 ms has −6.1e-6, the generated 8- and 16-DG grids
−4.4e-7 and −2.5e-7 (unchanged by the check)."""


def _riccati_candidate(net, a, lam, tau, g: float, theta: float, margin: float):
    """(P, assembled LMI, its :func:`unit_diagonal_max_eig`) of the Riccati storage with
    ``margin`` · I added to Q, or None when there is none or P is not positive definite."""
    A, Ku = net.A(a), net.Ku(a)
    lo, hi = net.cpl_low_S, net.cpl_high_S
    m = net.B_w.shape[1]
    Q = net.C_z.T @ net.C_z - net.C_V.T @ np.diag(lam * lo * hi) @ net.C_V
    Q = Q + margin * np.eye(net.n)
    B = np.hstack([net.B_q, net.B_phi, net.B_w])
    S = np.hstack(
        [net.C_V.T @ np.diag(lam * (lo + hi) / 2), -theta * Ku.T @ np.diag(tau), np.zeros((net.n, m))]
    )
    r = -np.concatenate([lam, 2 * tau, np.full(m, g)])  # R = diag(r) ≺ 0
    P = stabilising_riccati(A, B, Q, r, S)
    if P is None:
        return None
    if np.linalg.eigvalsh(P).min() <= 0.0:
        return None
    M = lmi_blocks(net, a, P, lam, tau, g, theta)
    top = unit_diagonal_max_eig(M)
    if top >= -MARGINAL_SCALED:  # not negative: maybe the Schur form's rounding, not the multipliers
        better = newton_refined(A, B, Q, r, S, P, margin)
        if better is not None and np.linalg.eigvalsh(better).min() > 0.0:
            M_better = lmi_blocks(net, a, better, lam, tau, g, theta)
            top_better = unit_diagonal_max_eig(M_better)
            if top_better < top:
                return better, M_better, top_better
    return P, M, top


def unit_diagonal_max_eig(M: FloatArray) -> float:
    """λ_max of the symmetric part of ``M`` after the diagonal congruence to unit diagonal:
    its sign is that of λ_max(M) (Sylvester), its size relative to the entries."""
    S = (M + M.T) / 2
    d = np.sqrt(np.abs(np.diag(S)))
    d[d == 0.0] = 1.0
    return float(np.linalg.eigvalsh(S / d[:, None] / d[None, :]).max())


def _diagonal_scale(M: FloatArray, n: int) -> float:
    """The largest |diagonal entry| of the LMI's state block."""
    return float(np.max(np.abs(np.diag(M)[:n])))


def stabilising_riccati(A: FloatArray, B: FloatArray, Q: FloatArray, r: FloatArray, S: FloatArray):
    """Stabilising solution of AᵀP + PA + Q − (PB + S) R⁻¹ (PB + S)ᵀ = 0 for a diagonal
    R = diag(r), or None.

    With Ã = A − B R⁻¹ Sᵀ, G = B R⁻¹ Bᵀ and Q̃ = Q − S R⁻¹ Sᵀ it is ÃᵀP + PÃ + Q̃ − PGP = 0,
    whose stabilising solution spans the stable invariant subspace [U₁; U₂] of the
    Hamiltonian [[Ã, −G], [−Q̃, −Ãᵀ]]: P = U₂ U₁⁻¹. One ordered real Schur form of a 2n
    matrix, 3–5× faster than scipy's ``solve_continuous_are`` (docs/theory.md §6.0)."""
    n = A.shape[0]
    BR, SR = B / r, S / r
    At = A - BR @ S.T
    H = np.block([[At, -BR @ B.T], [-(Q - SR @ S.T), -At.T]])
    try:
        _, Z, stable = schur_stable_first(H)  # GIL released: a multiplier scan runs several at once
        if stable != n:
            return None
        P = solve(Z[:n, :n].T, Z[n:, :n].T).T
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(P)):
        return None
    return (P + P.T) / 2


def riccati_residual(
    A: FloatArray, B: FloatArray, Q: FloatArray, r: FloatArray, S: FloatArray, P: FloatArray
):
    """(F, K): the residual F = AᵀP + PA + Q − (PB + S) R⁻¹ (PB + S)ᵀ of
    :func:`stabilising_riccati`'s equation at ``P`` (R = diag(r)), and K = R⁻¹ (PB + S)ᵀ."""
    K = ((P @ B + S) / r).T
    F = A.T @ P + P @ A + Q - (P @ B + S) @ K
    return (F + F.T) / 2, K


def newton_refined(A, B, Q, r, S, P: FloatArray, margin: float) -> FloatArray | None:
    """P after one Newton step on the Riccati equation, (A − BK)ᵀΔ + Δ(A − BK) = −F
    (:func:`riccati_residual`), or None when the step is not needed (the residual is below a
    tenth of the ``margin`` added to Q, so it cannot be what keeps the LMI from being
    negative) or does not lower the residual.

    The Schur form's rounding leaves a residual of the size of the Hamiltonian's entries
    times the machine precision, and on a stiff loop that is more than the margin: on the
    corpus's mesh/stiff 64-DG grid (399 states, poles from −0.05 to 1e5 in modulus) the
    sharing layer's storages had residuals 1.6e-5 … 1.3e-4 against the margin 1e-6, and
    their LMIs +2e-4 … +7e-4 at unit diagonal, every multiplier pair refused on every step
    of the back-off ladder; one step brought the residuals to 1e-11 and the LMIs to −7e-9 …
    −8e-10. The step is a candidate like any other: the caller keeps it only when its P is
    positive definite and its assembled LMI lower."""
    F, K = riccati_residual(A, B, Q, r, S, P)
    size = float(np.max(np.abs(F)))
    if size < 0.1 * margin:
        return None
    D = _lyapunov(A - B @ K, -F)
    if D is None:
        return None
    better = P + (D + D.T) / 2
    if not np.all(np.isfinite(better)):
        return None
    if np.max(np.abs(riccati_residual(A, B, Q, r, S, better)[0])) >= size:
        return None
    return better


SCREEN_FREQUENCIES = 24
"""Frequencies of :class:`FrequencyScreen` besides ω = 0, log-spaced from 0.1 1/s to 3× the
loop's fastest pole. Each frequency keeps one (2N + m)² complex matrix for the loop and two
per multiplier shape: at 64 DGs (2N + m = 272, 1.2 MB each) about 30 MB for the loop and
60 MB per shape over the 25 frequencies."""
SCREEN_TOLERANCE = 1e-6
"""F(ω) at unit diagonal in R must have an eigenvalue above this times the largest entry of
its X-terms (at least 1) for the screen to refute a pair. An accepted storage has its
assembled LMI below −1e-9 at unit diagonal, so F(ω) ≼ −1e-9·I there; the rounding of X(ω)
and of the sum is of the order of the condition of jωI − A times the machine precision
times those entries (2e-12 of them on the generated 8-DG grid, whose pairs with a storage
sit at −0.08)."""


class FrequencyScreen:
    """A necessary condition for :func:`riccati_storage` that costs no Riccati equation: the
    dissipation inequality's frequency form at a few frequencies.

    With ζ = [q, φ, w] and X(ω) = (jωI − A)⁻¹ [B_q B_φ B_w], the congruence of the LMI with
    [X; I] removes P (AX = jωX − B cancels the PB terms):
    F(ω) = X*QX + X*S + S*X + R ≺ 0 must hold at every real ω if any P (of either sign)
    makes the LMI negative definite. F is affine in the multipliers' two factors
    (λ = 10^x · shape.lam, τ = 10^y · shape.tau) and in γ², so its three parts are
    computed once per loop and shape and a pair costs a sum and a Cholesky factorisation
    per frequency. :meth:`refutes` says a pair has no storage only when F(ω), scaled to unit
    diagonal in R, has an eigenvalue above :data:`SCREEN_TOLERANCE` at some frequency; every
    other pair still gets its Riccati equation, so a design is the same with the screen or
    without it.

    Measured on the corpus's ring/lv 64-DG grid (seed 1, 383 states): every one of the 60
    multiplier pairs of the first back-off step's scan violated F(ω) ≺ 0 (by 4e-3 … 2e4 at
    unit diagonal) at one of 41 frequencies from 0 to 3× the loop's fastest pole, each
    pair's Riccati equation costing ≈ 0.5 s; with the screen at its 25 frequencies the
    certificate search that found no storage took 4.8 s."""

    def __init__(self, net: ExtendedNetwork, a: FloatArray, count: int = SCREEN_FREQUENCIES) -> None:
        A, Ku = net.A(a), net.Ku(a)
        self.N, self.m = net.N, net.B_w.shape[1]
        B = np.hstack([net.B_q, net.B_phi, net.B_w])
        self._parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._lock = threading.Lock()
        self._first = 0
        """The frequency that refuted last: tried first (neighbouring pairs fail alike)."""
        self._responses: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            return  # no condition: the Riccati equations decide (and fail) as before
        fastest = float(np.max(np.abs(eigenvalues(A)))) if A.size else 1.0
        omegas = np.concatenate([[0.0], np.logspace(-1.0, max(np.log10(3.0 * fastest), 0.0), count)])
        self._lo_hi, self._mid = net.cpl_low_S * net.cpl_high_S, (net.cpl_low_S + net.cpl_high_S) / 2
        eye = np.eye(A.shape[0])
        for w in omegas:
            try:
                X = np.linalg.solve(1j * w * eye - A, B)
            except np.linalg.LinAlgError:  # a pole at jω: no condition there
                continue
            CzX = net.C_z @ X
            self._responses.append((CzX.conj().T @ CzX, net.C_V @ X, Ku @ X))

    def _shape_parts(self, shape: MultiplierShape) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per frequency (X*C_zᵀC_zX, the part ∝ 10^x, the part ∝ θ 10^y) for ``shape``."""
        with self._lock:
            if shape.name not in self._parts:
                N, parts = self.N, []
                for zz, CvX, KuX in self._responses:
                    lam_part = -(CvX.conj().T @ ((shape.lam * self._lo_hi)[:, None] * CvX))
                    cross = np.zeros_like(zz)
                    cross[:, :N] = CvX.conj().T * (shape.lam * self._mid)[None, :]
                    lam_part += cross + cross.conj().T
                    cross = np.zeros_like(zz)
                    cross[:, N : 2 * N] = -KuX.conj().T * shape.tau[None, :]
                    parts.append((zz, lam_part, cross + cross.conj().T))
                self._parts[shape.name] = parts
            return self._parts[shape.name]

    def refutes(self, shape: MultiplierShape, pair: tuple[float, float], g: float, theta: float) -> bool:
        """Whether the multipliers ``shape.multipliers(pair)`` with γ² = ``g`` and θ certainly
        have no storage."""
        parts = self._shape_parts(shape)
        if not parts:
            return False
        lam, tau = shape.multipliers(pair)
        r = np.concatenate([lam, 2 * tau, np.full(self.m, g)])
        d = 1.0 / np.sqrt(r)
        scale = np.outer(d, d)
        ka, kt = 10.0 ** pair[0], theta * 10.0 ** pair[1]
        first = self._first
        for k in [first, *(k for k in range(len(parts)) if k != first)]:
            zz, lam_part, tau_part = parts[k]
            F = (zz + ka * lam_part + kt * tau_part) * scale
            tolerance = SCREEN_TOLERANCE * max(1.0, float(np.max(np.abs(F))))
            F[np.diag_indices_from(F)] -= 1.0 + tolerance  # R at unit diagonal, and the tolerance
            try:
                np.linalg.cholesky(-F)
            except np.linalg.LinAlgError:  # F has an eigenvalue above the tolerance
                self._first = k
                return True
        return False


def _lyapunov(Ac: FloatArray, C: FloatArray) -> FloatArray | None:
    """D with Acᵀ D + D Ac = C, or None when Ac has eigenvalues λ_i + λ_j ≈ 0 (DTRSYL
    perturbed them: INFO = 1) or the Schur form fails. From Ac = U T Uᵀ, D = U Y Uᵀ with
    Tᵀ Y + Y T = Uᵀ C U (no warnings machinery: this runs in the pool's threads, and
    ``warnings.catch_warnings`` swaps the filters of the whole process)."""
    try:
        T, U = schur(Ac)
    except (np.linalg.LinAlgError, ValueError):
        return None
    Y, scale, info = trsyl(T, T, U.T @ C @ U, trana="T")
    if info != 0 or not scale > 0.0:
        return None
    return U @ (Y / scale) @ U.T


LOG10_LAMBDA = (-2.0, 6.0)
LOG10_TAU = (-4.0, 6.0)
"""Decades searched for the CPL (λ) and dead-zone (τ) multipliers' common factor (times a
per-DG :class:`MultiplierShape`, uniform first). They scale with
the filters (τ with the inverse square of L_t through B_φ = 1/L_t): the built-in grid
certifies near τ = 1e-1, a grid of 2 mH filters needs τ ≈ 1e4."""
FULL_SCAN_STATES = 200
"""Up to this many states a larger θ of :func:`largest_theta` whose hint fails is scanned
over the coarse grid of the box (30 Riccati equations, < 2 s); beyond, the hint's eight
neighbours at 10× steps replace the scan (the multipliers move little with θ), and the
smallest θ is scanned over the coarse grid only (30 pairs, not the 99 with the fine one).
Measured on the generated 64-DG grid (402 states): the scan at θ = 0.5 cost 13 s and found
nothing, and around the hint θ = 0.4 was certified at once; on the generated ring/lv 64-DG
grid (seed 1) two back-off steps each ended in a full scan of 99 pairs that found none,
340 of the design's 567 s (load average 5), before the smaller envelope certified. On the
built-in grid (4 DGs) the neighbours would certify θ = 0.4 where the coarse grid finds 0.3
(γ 0.670 against 0.442), kept as it is so the reference design stands."""
LARGE_FINAL_STEPS = 6
"""Final bisections of log γ² on a large loop (:func:`certify_layer`): the last coarse step
(ln 10¹² / 256) split 64 times: γ to about 0.1 %."""
GAMMA_SQ_MAX = 1e6
"""Largest γ² the search accepts: a weak L2 bound still certifies stability of the region."""


def feasible_multipliers(
    net: ExtendedNetwork,
    a: FloatArray,
    theta: float,
    fine: bool,
    gamma_sq_max: float = GAMMA_SQ_MAX,
    hint: tuple[float, float] | None = None,
    shape: MultiplierShape | None = None,
    screen: FrequencyScreen | None = None,
) -> tuple[float, float] | None:
    """A (log10 λ, log10 τ) for which a storage exists at ``gamma_sq_max``, or None: ``hint``
    when it is feasible (one Riccati equation); else, on a loop of more than
    :data:`FULL_SCAN_STATES` states, the first of its eight neighbours at 10× steps that is;
    else the first feasible point of a 100×-step
    grid over :data:`LOG10_LAMBDA` × :data:`LOG10_TAU`, then (when ``fine``) of the 10×-step
    points between; None at once when :func:`slowest_corner_pole` shows that no storage
    exists at θ (generated 64-DG grid: +9.0 1/s at θ = 0.75, a scan of 30 saved). ``shape``:
    the multipliers' per-DG shape (None: uniform); ``screen``: this loop's
    :class:`FrequencyScreen`, which spares the Riccati equation of a pair it refutes."""
    shape = shape or uniform_shape(net.N)

    def feasible(pair: tuple[float, float]) -> bool:
        return _has_storage(net, a, shape, pair, gamma_sq_max, theta, screen)

    if hint is not None and feasible(hint):
        return hint
    if slowest_corner_pole(net, a, theta) >= 0.0:  # no storage at all: the scan would find none
        return None
    if hint is not None and net.n > FULL_SCAN_STATES:  # a larger θ than one certified at ``hint``
        return _first(feasible, [p for p in _neighbours(hint, 1.0) if _in_box(p)], net.n)
    return _first_feasible(feasible, LOG10_LAMBDA, LOG10_TAU, (2.0, 1.0) if fine else (2.0,), net.n)


def _has_storage(net, a, shape, pair, g: float, theta: float, screen: FrequencyScreen | None) -> bool:
    """Whether :func:`riccati_storage` finds a storage for ``shape.multipliers(pair)``, asked
    only when ``screen`` (if any) does not refute them."""
    if screen is not None and screen.refutes(shape, pair, g, theta):
        return False
    return riccati_storage(net, a, *shape.multipliers(pair), g, theta) is not None


def _in_box(pair: tuple[float, float]) -> bool:
    """Whether (log10 λ, log10 τ) lies in :data:`LOG10_LAMBDA` × :data:`LOG10_TAU`."""
    return LOG10_LAMBDA[0] <= pair[0] <= LOG10_LAMBDA[1] and LOG10_TAU[0] <= pair[1] <= LOG10_TAU[1]


def largest_theta(
    net: ExtendedNetwork,
    a: FloatArray,
    ladder: tuple[float, ...],
    shape: MultiplierShape | None = None,
    screen: FrequencyScreen | None = None,
) -> tuple[float, tuple[float, float]] | None:
    """(θ, feasible multipliers) for the largest θ of the descending ``ladder`` that has a
    storage, or None. Feasibility is monotone in θ (a smaller θ is a narrower dead-zone
    sector), so the ladder is bisected, each larger θ trying first the pair feasible at the
    last smaller θ (it often holds at the larger one too: one Riccati equation), then a scan
    (:func:`feasible_multipliers`: of the coarse grid, or on a large loop of the pair's
    neighbours); the smallest θ alone is scanned over the whole box, the coarse grid and then
    (up to :data:`FULL_SCAN_STATES` states) the fine, so a grid with no storage at any θ of
    the ladder is refused only after it."""
    last = len(ladder) - 1
    # the coarse grid first, then (on a loop of up to FULL_SCAN_STATES states) the fine
    fine = net.n <= FULL_SCAN_STATES
    found = feasible_multipliers(net, a, ladder[last], fine=fine, shape=shape, screen=screen)
    if found is None:
        return None
    lo, hi, best = -1, last, found  # ladder[hi] is feasible, ladder[lo] is not (or lo = −1)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        pair = feasible_multipliers(net, a, ladder[mid], fine=False, hint=best, shape=shape, screen=screen)
        lo, hi, best = (lo, mid, pair) if pair is not None else (mid, hi, best)
    return ladder[hi], best


def certify_layer(
    net: ExtendedNetwork,
    a: FloatArray,
    theta: float,
    start: tuple[float, float] | None = None,
    gamma_sq_max: float = GAMMA_SQ_MAX,
    shape: MultiplierShape | None = None,
    screen: FrequencyScreen | None = None,
):
    """(P, λ, τ, γ²) with the smallest γ² found, or None.

    Multipliers are λ_i = 10^x · shape.lam[i], τ_i = 10^y · shape.tau[i] (:class:`MultiplierShape`;
    uniform by default) with (x, y) searched on a log scale from a feasible
    ``start`` (by default :func:`feasible_multipliers`): a pattern search around the best
    pair at 10×, √10× and ∜10× steps, each pair bisecting γ² only when it beats the incumbent
    by one coarse step (one Riccati equation to find out). A full SDP over P, λ, τ gives a
    slightly smaller γ on small grids but its cost grows with the sixth power of the state
    dimension. On a loop of more than :data:`FULL_SCAN_STATES` states the pattern stops at
    √10× and γ² is bisected :data:`LARGE_FINAL_STEPS` times at the end instead of 12 (each
    Riccati equation costs ≈ 0.5 s at 64 DGs). ``shape``: the multipliers' per-DG shape
    (None: uniform), the same as the ``start`` was found with.
    """
    shape = shape or uniform_shape(net.N)

    def feasible(log_lam: float, log_tau: float, log_g: float) -> bool:
        lam, tau = shape.multipliers((log_lam, log_tau))
        return riccati_storage(net, a, lam, tau, float(np.exp(log_g)), theta) is not None

    bottom, top = np.log(1e-6), np.log(gamma_sq_max)
    step = (top - bottom) / 2**8

    def smallest(pair: tuple[float, float], lo: float, hi: float, steps: int) -> float:
        for _ in range(steps):  # log scale; hi stays feasible
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if not feasible(*pair, mid) else (lo, mid)
        return hi

    start = start or feasible_multipliers(
        net, a, theta, fine=True, gamma_sq_max=gamma_sq_max, shape=shape, screen=screen
    )  # the screen serves the scan; the pattern search's pairs are near the boundary
    if start is None:
        return None
    large = net.n > FULL_SCAN_STATES
    best, hi = start, _coarse_bisect(lambda lo, h, n: smallest(start, lo, h, n), bottom, top, step)
    for delta in (1.0, 0.5) if large else (1.0, 0.5, 0.25):
        moved = True
        while moved:
            moved = False
            for pair in _neighbours(best, delta):
                if feasible(*pair, hi - step):
                    best, hi, moved = (
                        pair,
                        _gallop(lambda g, p=pair: feasible(*p, g), bottom, hi - step, step),
                        True,
                    )
    g = float(np.exp(smallest(best, hi - step, hi, LARGE_FINAL_STEPS if large else 12)))
    lam, tau = shape.multipliers(best)
    return riccati_storage(net, a, lam, tau, g, theta), lam, tau, g


def certify_storage(net: ExtendedNetwork, a: FloatArray, thetas: tuple[float, ...]):
    """((P, λ, τ, γ²), θ) with the first shape of :func:`multiplier_shapes` that has a
    storage at some θ of ``thetas``, at that shape's largest θ (a later shape is not tried
    for a larger θ), or None."""
    screen = FrequencyScreen(net, a)
    for shape in multiplier_shapes(net):
        found = largest_theta(net, a, thetas, shape, screen)
        sol = (
            None
            if found is None
            else certify_layer(net, a, found[0], start=found[1], shape=shape, screen=screen)
        )
        if sol is not None and sol[0] is not None:
            return sol, found[0]
    return None


@dataclass(frozen=True)
class MultiplierShape:
    """Per-DG shape of the S-procedure multipliers: λ_i = 10^x · ``lam[i]``, τ_i = 10^y ·
    ``tau[i]``, with (x, y) searched on the log grid of :data:`LOG10_LAMBDA` × :data:`LOG10_TAU`."""

    name: str
    lam: FloatArray
    tau: FloatArray

    def multipliers(self, pair: tuple[float, float]) -> tuple[FloatArray, FloatArray]:
        return 10.0 ** pair[0] * self.lam, 10.0 ** pair[1] * self.tau


def uniform_shape(N: int) -> MultiplierShape:
    return MultiplierShape("uniform", np.ones(N), np.ones(N))


def input_shape(net: ExtendedNetwork) -> MultiplierShape:
    """τ_i ∝ ‖B_φ,i‖² (median 1), λ uniform. The dead-zone output φ_i enters the dynamics
    through B_φ,i (1/L_t of DG i), and its S-procedure term 2 τ_i φ_i² must outweigh the cross
    terms φ_iᵀ B_φ,iᵀ P x of that size: with the filters spread ×11 one τ for all DGs is too
    small for some and too large for others. Measured on the corpus's mesh/stiff 64-DG grid
    (seed 1, ‖B_φ,i‖ 43 … 474): no uniform pair had a storage at any θ of the ladder, not
    even at γ² = 1e12; with this shape θ = 0.5 has one at γ² = 1e6."""
    size = np.linalg.norm(net.B_phi, axis=0)
    return MultiplierShape("dead-zone multipliers ∝ |B_φ,i|²", np.ones(net.N), (size / np.median(size)) ** 2)


SHAPE_SPREAD = 4.0
"""The shaped multipliers are tried only when their τ spread (max / min) is at least this:
filters within ×2 of each other are what one τ covers (the built-in grid: ×1.4 in τ), and
each shape costs a whole scan on a loop that fails."""


def multiplier_shapes(net: ExtendedNetwork) -> tuple[MultiplierShape, ...]:
    """The shapes tried, in order: uniform (every design certified so far keeps its
    multipliers), then :func:`input_shape` when its spread reaches :data:`SHAPE_SPREAD`."""
    shaped = input_shape(net)
    if shaped.tau.max() < SHAPE_SPREAD * shaped.tau.min():
        return (uniform_shape(net.N),)
    return uniform_shape(net.N), shaped


def _first_feasible(feasible, lam_range, tau_range, spacings: tuple[float, ...], states: int):
    """The first feasible (log10 λ, log10 τ) of a grid with 10^2 steps, then (spacing 1.0) of
    the 10× points between."""
    for spacing in spacings:
        points = [
            (float(log_lam), float(log_tau))
            for log_tau in np.arange(tau_range[0], tau_range[1] + 1e-9, spacing)
            for log_lam in np.arange(lam_range[0], lam_range[1] + 1e-9, spacing)
            if not (spacing == 1.0 and log_tau % 2 == 0 and log_lam % 2 == 0)
        ]
        found = _first(feasible, points, states)
        if found is not None:
            return found
    return None


def _first(feasible, points: list[tuple[float, float]], states: int) -> tuple[float, float] | None:
    """The first of ``points`` that is ``feasible``, the points tried side by side in their
    order (:func:`~dcmg.design.parallel.ordered`, on a loop of ``states`` states), or None."""
    results = ordered(feasible, points, states=states)
    try:
        for point, ok in zip(points, results, strict=True):
            if ok:
                return point
    finally:
        results.close()
    return None


def _neighbours(pair: tuple[float, float], delta: float) -> list[tuple[float, float]]:
    lam, tau = pair
    return [(lam + d1 * delta, tau + d2 * delta) for d1 in (-1, 0, 1) for d2 in (-1, 0, 1) if d1 or d2]


def _coarse_bisect(smallest, bottom: float, feasible: float, step: float) -> float:
    """Smallest point of the coarse grid (spacing ``step`` from ``bottom``) at or below the
    feasible log γ² where the storage exists."""
    steps = max(0, int(np.ceil(np.log2(max((feasible - bottom) / step, 1.0)))))
    return smallest(feasible - step * 2**steps, feasible, steps)


def _gallop(feasible_at, bottom: float, feasible: float, step: float) -> float:
    """What :func:`_coarse_bisect` returns (the same grid, anchored at the feasible log γ²),
    found from the top: the points feasible − m·step at m = 1, 2, 4, … until one fails, then
    bisected between the last two. A pattern-search move lowers γ² by a few grid steps:
    about 2 log₂ m Riccati equations instead of the 8 of a bisection down to ``bottom``."""
    limit = 2 ** max(0, int(np.ceil(np.log2(max((feasible - bottom) / step, 1.0)))))
    good, m = 0, 1  # feasible − limit·step is never tested by the bisection: infeasible
    while m < limit and feasible_at(feasible - m * step):
        good, m = m, 2 * m
    bad = min(m, limit)
    while bad - good > 1:
        mid = (good + bad) // 2
        good, bad = (mid, bad) if feasible_at(feasible - mid * step) else (good, mid)
    return feasible - good * step


def _gramians(net: ExtendedNetwork, a: FloatArray, observability: bool):
    """(X, Y): the disturbance Gramian (A X + X Aᵀ + B Bᵀ = 0) and, if asked, the Gramian of
    the filtered sharing error (Aᵀ Y + Y A + Cᵀ C = 0), both from one real Schur form of the
    loop at the nominal CPL slope (its diagonal gives the real parts of the eigenvalues);
    None when the loop is not stable."""
    schur_form = _schur_gramian(net, a)
    if schur_form is None:
        return None
    T, U, X = schur_form
    X = U @ X @ U.T
    if not observability:
        return X, None
    C = net.C_z[net.N :] @ U
    Y, scale, _ = trsyl(T, T, -C.T @ C, trana="T")
    return X, U @ (Y / scale) @ U.T


def _schur_gramian(net: ExtendedNetwork, a: FloatArray):
    """(T, U, X̃): the real Schur form A = U T Uᵀ of the loop at the nominal CPL slope and the
    disturbance Gramian in its coordinates (X = U X̃ Uᵀ), or None when the loop is not stable."""
    A = net.A(a) + net.B_q @ np.diag(net.cpl_nominal_S) @ net.C_V
    T, U = schur(A)
    if np.max(np.diag(T)) >= 0.0:
        return None
    B = U.T @ net.B_w[:, : net.N]
    X, scale, _ = trsyl(T, T, -B @ B.T, tranb="T")
    return T, U, X / scale


def sharing_h2(net: ExtendedNetwork, a: FloatArray) -> float:
    """H2 norm from the PCC current disturbances w_v [A] to the filtered sharing error
    (CPL at its equilibrium slope; inf when the loop is not stable): tr(C X Cᵀ) taken as
    tr((CU) X̃ (CU)ᵀ) in the Schur coordinates, N × n products instead of n × n ones."""
    schur_form = _schur_gramian(net, a)
    if schur_form is None:
        return float("inf")
    _, U, X = schur_form
    CU = net.C_z[net.N :] @ U
    return float(np.sqrt(max(float(np.sum((CU @ X) * CU)), 0.0)))


def sharing_h2_gradient(net: ExtendedNetwork, a: FloatArray) -> FloatArray:
    """∂(H2²)/∂a_l for every candidate link: 2 tr(Y A_l X), with X the controllability
    Gramian of the disturbances and Y the observability Gramian of the filtered sharing
    error (inf everywhere when the loop is not stable)."""
    grams = _gramians(net, a, observability=True)
    if grams is None:
        return np.full(len(net.links), np.inf)
    X, Y = grams
    # 2 tr(Y A_l X) with A_l = G L_l C_y: 2 tr(L_l W), W = C_y X Y G, for L_l = e eᵀ
    W = net.C_y @ X @ Y @ net.link_rows
    i, j = np.array(net.links, dtype=int).T
    return 2.0 * (W[i, i] + W[j, j] - W[i, j] - W[j, i])


def envelope_decays_per_s(
    net: ExtendedNetwork,
    a: FloatArray,
    gains: SecondaryGains,
    T_s: float,
    n_c: int,
    periods: tuple[tuple[float, int], ...] = (),
    bound_per_s: float = float("inf"),
    memo: dict | None = None,
) -> tuple[float, float]:
    """(nominal, worst) sampled-data decay of the movable modes [1/s]: at the nominal loads
    and (T_s, n_c), and the slowest over those, both ends of the load envelope's sector
    (:mod:`dcmg.design.envelope`) and its inner corners (:attr:`ExtendedNetwork.cpl_corners_S`,
    the other corners the oracle checks), at (T_s, n_c) and at every (control period [s],
    consensus ticks) of ``periods``. The mesh modes of each load corner are found once for
    all periods (they are those of the continuous-time loop); where the continuous-time loop
    itself is not stable, its slowest pole counts too (the network LMI cannot hold there).

    ``bound_per_s``: stop at the first decay above it, the heavy end of the envelope first
    and then the lightest corner (where the worst usually is): the worst returned is then
    that decay, a lower bound of the true worst that already exceeds the bound, and the
    nominal decay is nan. ``memo``: the modes and decays already found for networks of the
    same voltage loops (keyed by links, weights, gains, corner and periods), filled here."""
    worst, nominal = -float("inf"), float("nan")
    corners = load_corners(net)
    memo = {} if memo is None else memo
    key = (net.links, np.asarray(a, dtype=float).tobytes(), gains)
    pairs = ((T_s, n_c), *periods)
    at = [replace(net, cpl_nominal_S=s) for s in corners]
    here = [(*key, s.tobytes()) for s in corners]
    # what the memo lacks, in the order read below: each corner's modes, then its periods'
    # eigenvalues (independent LAPACK calls, computed side by side: :mod:`dcmg.design.parallel`)
    # (a pair may repeat: at T_c = 5 ms the design point is also the robust range's end)
    keyed = {
        here[c] if j < 0 else (*here[c], *pairs[j]): (c, None if j < 0 else pairs[j])
        for c in range(len(corners))
        for j in range(-1, len(pairs))
    }
    tasks = [task for key, task in keyed.items() if key not in memo]

    def solve(task):
        c, pair = task
        if pair is None:
            return classify_modes(at[c], at[c].A_linear(np.asarray(a)))
        return sampled_eigenvalues(at[c], a, gains, *pair)

    results = ordered(solve, tasks, states=net.n)
    try:
        for c in range(len(corners)):
            if here[c] not in memo:
                memo[here[c]] = next(results)
            modes = memo[here[c]]
            if modes.slowest_per_s >= 0.0:  # no storage certifies it (:func:`_require_hurwitz_corners`)
                worst = max(worst, modes.slowest_per_s)
            for j, (t, k) in enumerate(pairs):
                if (*here[c], t, k) not in memo:
                    memo[(*here[c], t, k)] = decays_per_s(next(results), modes.mesh_modes_per_s, k * t)[1]
                decay = memo[(*here[c], t, k)]
                worst = max(worst, float("inf") if np.isnan(decay) else decay)
                if worst > bound_per_s:
                    return float("nan"), worst
                if c == len(corners) - 1 and j == 0:
                    nominal = decay
    finally:
        results.close()
    return nominal, worst


def load_corners(net: ExtendedNetwork) -> list[FloatArray]:
    """q's slope [S] per DG at each load corner the sampled loop is checked at: the sector's
    heavy end, the envelope's inner corners, the light end, the nominal loads last."""
    ends = [net.cpl_high_S, net.cpl_low_S, net.cpl_nominal_S]
    inner = []
    for row in net.cpl_corners_S:  # a narrow envelope's corners may be its ends or the nominal loads
        if not any(np.allclose(row, other, rtol=1e-12, atol=0.0) for other in (*ends, *inner)):
            inner.append(row)
    return [ends[0], *inner, *ends[1:]]


def select_topology(
    net: ExtendedNetwork,
    costs: FloatArray,
    gains: SecondaryGains,
    options: SecondaryOptions,
    n_c: int,
) -> FloatArray:
    """Greedy forward selection on J = c_γ H2² + w_c Σ c_l a_l over 0/1 link weights.

    Starts from the cheapest connected topology (the minimum spanning tree of the link
    costs) and adds, one at a time, the link that lowers J most while the sampled loop
    stays stable; stops when no addition lowers J. Each trial is one Lyapunov equation;
    on large candidate sets the trials are screened by the gradient of H2², and on very
    large ones (:data:`BATCH_ABOVE`) links are added in batches and the sampled loop is
    checked once at the end, stepping back through the accepted topologies until it holds."""
    a = minimum_spanning_tree(net.N, net.links, costs)

    def score(weights: FloatArray) -> float:
        h2 = sharing_h2(net, weights)
        return options.cost_gamma * h2**2 + options.cost_weight * float(costs @ weights)

    def stable(weights: FloatArray) -> bool:
        # bound 0: the first non-decaying corner or period settles it
        return (
            envelope_decays_per_s(net, weights, gains, options.control_period_s, n_c, bound_per_s=0.0)[1]
            < 0.0
        )

    best = score(a)
    deferred: list[FloatArray] = []  # topologies accepted before checking the sampled loop
    while True:
        open_links = np.flatnonzero(a == 0.0)
        large = net.n > LARGE_STATES
        batched = large or len(open_links) > BATCH_ABOVE
        if large or len(open_links) > SCREEN_ABOVE:
            predicted = options.cost_gamma * sharing_h2_gradient(net, a) + options.cost_weight * costs
            open_links = open_links[np.argsort(predicted[open_links], kind="stable")]
            if batched:
                step = _batch_step(a, open_links[predicted[open_links] < 0.0], best, score)
                if step is not None:
                    deferred.append(a)
                    best, a = step
                    continue
            open_links = open_links[:SCREENED]
        chosen = _best_single(a, open_links, best, score, (lambda _weights: True) if batched else stable)
        if chosen is None:
            break
        if batched:
            deferred.append(a)
        best, a = chosen
    while deferred and not stable(a):
        a = deferred.pop()
    return a


def _best_single(a: FloatArray, open_links, best: float, score, stable):
    """(J, weights) after adding the single open link that lowers J most and keeps
    ``stable``, or None."""
    trials = []
    for k in open_links:
        b = a.copy()
        b[k] = 1.0
        trials.append((score(b), int(k), b))
    trials.sort(key=lambda t: t[0])
    for J, _, b in trials:
        if best <= J:
            return None
        if stable(b):
            return J, b
    return None


def _batch_step(a: FloatArray, promising: FloatArray, best: float, score):
    """(J, weights) after adding the largest leading batch of ``promising`` (ranked best
    first) that lowers J below ``best``, or None."""
    k = len(promising) // 2
    while k >= 2:
        b = a.copy()
        b[promising[:k]] = 1.0
        J = score(b)
        if best > J:
            return J, b
        k //= 2
    return None


def minimum_spanning_tree(N: int, links: tuple[tuple[int, int], ...], costs: FloatArray) -> FloatArray:
    """0/1 weights of the cheapest spanning tree among ``links`` (Kruskal)."""
    parent = list(range(N))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    a = np.zeros(len(links))
    for k in np.argsort(costs, kind="stable"):
        i, j = links[k]
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[ri] = rj
            a[k] = 1.0
    return a


CONSENSUS_BANDWIDTH = 2.5
"""ω_c T_c: the voltage-loop speed [rad/s × T_c] above which the layer's gain unit falls
with the square of the sampling rate (:func:`gain_units`)."""


def gain_units(
    local: tuple[LocalDesign, ...],
    plants: tuple[DGPlant, ...],
    R_line_ohm: FloatArray,
    L_line_H: FloatArray,
    consensus_period_s: float | None = None,
) -> tuple[float, float]:
    """(k_ref [V/pu], ω_ref [1/s]): the grid's own scale for the sharing layer's gains.

    A reference shift δ on one end of a line drives a circulating current δ / Z_l(jω) at the
    frequencies the voltage loops follow, so a per-unit gain k_P moves the per-unit current
    by k_P / (|Z_l(jω_v)| P_n): k_ref = median over lines of |R_l + jω_v L_l| times the median
    rated current, with ω_v the median voltage-loop pole magnitude. ω_ref is the median of the
    slowest local pole (the voltage loops' integral action), the scale of the PI zero. On the
    built-in grid k_ref ≈ 39 V/pu (inductive lines); on a grid of resistive µH lines it is the
    line resistance times the rating (≈ 6.5 V/pu on the Tucci-style grid).

    With the consensus period T_c given, voltage loops faster than ω_c = 2.5 / T_c (fast
    control periods) scale k_ref by (ω_c / ω_v)²: the layer's snapshot is held for T_c
    while the voltage loops follow in 1/ω_v, and the stable k_P was measured to fall in
    proportion to T_s (built-in grid, T_s = 0.1 … 1 ms: 0.70, 1.66, 3.15, 7.50 V/pu).
    """
    poles = [np.abs(d.poles_per_s) for d in local]
    w_v = float(np.median([np.median(p) for p in poles]))
    w_ref = float(np.median([p.min() for p in poles]))
    Z = np.abs(np.asarray(R_line_ohm) + 1j * w_v * np.asarray(L_line_H))
    P_n = float(np.median([p.rated_current_A for p in plants]))
    slow = (
        1.0 if consensus_period_s is None else min(1.0, (CONSENSUS_BANDWIDTH / consensus_period_s / w_v) ** 2)
    )
    return float(np.median(Z)) * P_n * slow, w_ref


def fit_gains(
    evaluate, k_ref: float, w_ref: float, search: GainSearch
) -> tuple[SecondaryGains, float, float]:
    """The gains whose sampled loop decays fastest at the worst end of the load envelope
    (and, through ``evaluate``, over the periods of :func:`robust_periods`).

    ``evaluate(gains, bound) -> (nominal, worst)`` decay [1/s]; it may stop as soon as the
    worst exceeds ``bound`` (the best worst found so far), returning a lower bound: such a
    candidate cannot win, and the winner is always evaluated whole. Unstable gains rank
    after every stable one, by how unstable they are. Returns (gains, nominal, worst).
    """
    seen: dict[tuple[float, float], tuple[float, float]] = {}
    best = [float("inf")]  # the smallest worst decay of a whole evaluation so far

    def key(s: float, r: float) -> tuple[bool, float]:
        if (s, r) not in seen:
            seen[(s, r)] = evaluate(SecondaryGains(k_ref * s, k_ref * s * w_ref * r), best[0])
            if seen[(s, r)][1] <= best[0]:
                best[0] = seen[(s, r)][1]
        worst = seen[(s, r)][1]
        return (worst >= 0.0, worst)

    r = search.zero_ratios[len(search.zero_ratios) // 2]
    weakest = key(min(search.scales), r)[1]
    s = min(search.scales, key=lambda x: key(x, r))
    r = min(search.zero_ratios, key=lambda x: key(s, x))
    if _layer_cannot_move(weakest, seen[(s, r)][1]):
        nominal, worst = seen[(s, r)]
        return SecondaryGains(k_ref * s, k_ref * s * w_ref * r), nominal, worst
    for k in range(1, search.refine_steps + 1):
        f = 2.0 ** (1.0 / 2**k)
        s = min((s / f, s, s * f), key=lambda x: key(x, r))
        lo, hi = min(search.zero_ratios), max(search.zero_ratios)
        r = min((max(r / f, lo), r, min(r * f, hi)), key=lambda x: key(s, x))
    nominal, worst = seen[(s, r)]
    return SecondaryGains(k_ref * s, k_ref * s * w_ref * r), nominal, worst


INSENSITIVE_SHARE = 0.1
"""The coarse scans of k_P and of the zero ratio show the layer cannot stabilise the loop
when their best worst decay is still ≥ 0 and within this share of the decay at the smallest
gains (what the voltage loops give nearly alone): a mode no gain of the layer moves."""


def _layer_cannot_move(weakest_per_s: float, best_per_s: float) -> bool:
    """Whether the worst sampled decay at the smallest k_P of the scan (``weakest_per_s``)
    and the best over the k_P and zero-ratio scans (``best_per_s``) show an unstable mode the
    layer does not move (:data:`INSENSITIVE_SHARE`): the refinement cannot reach a stable one,
    and is skipped. Measured on the generated 64-DG grid with the range-bandwidth voltage
    loops: +3.470 1/s at k_P = 0.45 V/pu, +3.431 at the best of both scans, +3.430 after the
    refinement's 9 more evaluations. The zero ratio must be scanned first: on the built-in grid
    at T_s = 0.05–0.2 ms the k_P scan alone moves the worst decay little, and the ratio then
    makes it stable."""
    return best_per_s >= 0.0 and weakest_per_s - best_per_s <= INSENSITIVE_SHARE * best_per_s


ROBUST_T_C_S = (5e-3, 20e-3)
"""Consensus periods [s] the gains must also keep stable (the sampled certificate's range)."""
ROBUST_T_S_FACTOR = 1.25
"""Longest control period the gains must also keep stable, × the designed one."""


def robust_periods(T_s: float, T_c: float) -> tuple[tuple[float, int], ...]:
    """(T_s, consensus ticks) pairs besides the design point that the gain fit holds stable:
    the ends of :data:`ROBUST_T_C_S` at T_s, and the design T_c and the shortest of
    :data:`ROBUST_T_C_S` at T_s × :data:`ROBUST_T_S_FACTOR` (the two together: on the built-in
    grid gains stable at each apart were unstable at 1.25 T_s with T_c = 5 ms, +5.4 1/s at
    the high-CPL corner, the one case of the sampled certificate's box that failed)."""
    pairs = [(T_s, max(1, round(t_c / T_s))) for t_c in ROBUST_T_C_S]
    slow = T_s * ROBUST_T_S_FACTOR
    for t_c in dict.fromkeys((T_c, ROBUST_T_C_S[0])):
        pairs.append((slow, max(1, round(t_c / slow))))
    return tuple(pairs)


def design_secondary(
    plants: tuple[DGPlant, ...],
    local: tuple[LocalDesign, ...],
    incidence: FloatArray,
    R_line_ohm: FloatArray,
    L_line_H: FloatArray,
    candidates: tuple[tuple[int, int], ...],
    link_cost: FloatArray,
    options: SecondaryOptions,
    memo: dict | None = None,
) -> SecondaryDesign:
    """Gains, topology and certificate of the secondary layer. ``memo``: the gain fits'
    sampled decays already found on these voltage loops (:func:`envelope_decays_per_s`),
    shared by the designs of one back-off ladder (a failed robust fit's design-point decays
    serve the design-point fit that follows).

    Raises
    ------
    InfeasibleDesign
        When the candidate graph is not connected, or no certificate is found.
    """
    _require_connected(len(plants), candidates)
    n_c = Timing(
        control_period_s=options.control_period_s, consensus_period_s=options.consensus_period_s
    ).consensus_ticks

    network = partial(
        build_extended, plants, local, incidence, R_line_ohm, L_line_H, performance=options.performance
    )

    build = _rescaling_builder(network, candidates)

    # gains for every candidate link, topology for those gains, gains again for the topology
    T = options.control_period_s
    k_ref, w_ref = gain_units(local, plants, R_line_ohm, L_line_H, options.consensus_period_s)

    periods = robust_periods(T, options.consensus_period_s) if options.robust else ()

    def fit(links, weights):
        def evaluate(g: SecondaryGains, bound_per_s: float) -> tuple[float, float]:
            return envelope_decays_per_s(build(g, links), weights, g, T, n_c, periods, bound_per_s, memo)

        return fit_gains(evaluate, k_ref, w_ref, options.search)

    gains, _, worst = fit(candidates, np.ones(len(candidates)))
    if worst >= 0.0:
        raise InfeasibleDesign(
            f"secondary layer: no gains keep the sampled loop stable over the load envelope on the full "
            f"candidate graph (best worst-case decay {worst:+.4g} 1/s, expected < 0; searched k_P = "
            f"{k_ref * min(options.search.scales):.3g} … {k_ref * max(options.search.scales):.3g} V/pu)"
        )
    costs = np.array([link_cost[i, j] + link_cost[j, i] for i, j in candidates])
    a = select_topology(build(gains), costs, gains, options, n_c)
    keep = a > 0
    links = tuple(c for c, k in zip(candidates, keep, strict=True) if k)
    weights = a[keep]
    gains, _, worst = fit(links, weights)
    _require_decay(worst, f"the selected topology of {len(links)} links")
    phys = network(links, gains)  # the design's own model, built whole
    final_net = scaled(phys)
    (P, lam, tau, g), theta = _certify_topology(final_net, weights, links, options.theta)
    total, controllable = sampled_decay_per_s(phys, weights, gains, options.control_period_s, n_c)
    return SecondaryDesign(
        gains=gains,
        links=links,
        weights=weights,
        gamma=float(np.sqrt(g)),
        communication_cost=float(costs[keep] @ weights),
        P=P,
        lam=lam,
        tau=tau,
        theta=theta,
        performance=options.performance,
        modes=classify_modes(phys, phys.A_linear(weights)),
        sampled_decay_per_s=total,
        sampled_decay_controllable_per_s=controllable,
        network=final_net,
        state_scale=_scaling(final_net),
    )


def _rescaling_builder(network, candidates: tuple[tuple[int, int], ...]):
    """build(gains, links=candidates) of the searches: the first network built on these
    links, rescaled to the gains (:func:`~dcmg.design.extended.with_gains`)."""
    built: dict[tuple, tuple[SecondaryGains, ExtendedNetwork]] = {}

    def build(gains: SecondaryGains, links=candidates) -> ExtendedNetwork:
        if links not in built:
            built[links] = (gains, network(links, gains))
        first, net = built[links]
        return with_gains(net, first, gains)

    return build


def _require_decay(worst_per_s: float, where: str) -> None:
    """Raise InfeasibleDesign unless the fitted gains' worst sampled decay is negative."""
    if worst_per_s >= 0.0:
        raise InfeasibleDesign(
            f"secondary layer: no gains keep the sampled loop stable over the load envelope on {where} "
            f"(best worst-case decay {worst_per_s:+.4g} 1/s, expected < 0)"
        )


def _require_connected(N: int, candidates: tuple[tuple[int, int], ...]) -> None:
    """Raise InfeasibleDesign unless the candidate links connect all N DGs."""
    if not _connected(N, candidates):
        raise InfeasibleDesign(
            f"secondary layer: the allowed links {list(candidates)} do not connect all {N} DGs; "
            "sharing needs a connected communication graph (use graph = 'soft' or add lines)"
        )


def _certify_topology(
    final_net: ExtendedNetwork, weights: FloatArray, links: tuple[tuple[int, int], ...], theta_max: float
):
    """Storage, multipliers and γ² certifying the selected topology, with the dead-zone sector θ used.

    Tries the largest θ of the ladder up to ``theta_max`` that admits a certificate.

    Raises
    ------
    InfeasibleDesign
        When no θ of the ladder yields a certificate.
    """
    thetas = (theta_max, *(t for t in THETA_LADDER if t < theta_max))
    _require_hurwitz_corners(final_net, weights, links)
    found = certify_storage(final_net, weights, thetas)
    if found is None:
        raise InfeasibleDesign(
            f"secondary layer: no storage and multipliers certify the selected topology {links} "
            f"over the load envelope (λ ∈ 1e{LOG10_LAMBDA[0]:g} … 1e{LOG10_LAMBDA[1]:g}, "
            f"τ ∈ 1e{LOG10_TAU[0]:g} … 1e{LOG10_TAU[1]:g} times the shapes "
            f"{[sh.name for sh in multiplier_shapes(final_net)]}, γ² ≤ {GAMMA_SQ_MAX:g}, "
            f"dead-zone sector θ ∈ {thetas})"
        )
    return found


def _require_hurwitz_corners(net: ExtendedNetwork, a: FloatArray, links) -> None:
    """Raise InfeasibleDesign when the continuous-time loop is not Hurwitz at a load corner
    (:func:`slowest_corner_pole` with θ = 0): no storage exists, and the scan for
    multipliers costs up to 99 Riccati equations per θ (80 s at 64 DGs). Measured on the
    generated 16-DG grid with the range-bandwidth loops: max Re λ +1.53 and +0.77 1/s at the
    heavy end, though the sampled loop was fitted stable there."""
    slowest = slowest_corner_pole(net, a, 0.0)
    if slowest >= 0.0:
        raise InfeasibleDesign(
            f"secondary layer: no storage certifies the selected topology of {len(links)} links: the "
            f"continuous-time loop has max Re λ = {slowest:+.4g} 1/s at a corner of the load envelope "
            "(expected < 0)"
        )


def slowest_corner_pole(net: ExtendedNetwork, a: FloatArray, theta: float) -> float:
    """Largest real part [1/s] over the load corners (:func:`load_corners`) of the loop with
    q = s Ṽ and the dead-zone at its sector's edge φ = −θ ũ (the command cut by 1 − θ).
    Both lie in the sectors the storage is certified over (σ ≥ 0, ζ = 0), where it would
    make the loop decay: a storage at θ needs this < 0."""
    A = net.A(a) - theta * net.B_phi @ net.Ku(a)
    return max(
        float(np.max(np.linalg.eigvals(A + net.B_q @ np.diag(s) @ net.C_V).real)) for s in load_corners(net)
    )


def certificate_matrix(design: SecondaryDesign) -> FloatArray:
    """The assembled LMI of the final P-step (scaled coordinates); must be negative definite."""
    return lmi_blocks(
        design.network, design.weights, design.P, design.lam, design.tau, design.gamma**2, design.theta
    )


def _connected(N: int, links: tuple[tuple[int, int], ...]) -> bool:
    seen, stack = {0}, [0]
    adj: dict[int, set[int]] = {i: set() for i in range(N)}
    for i, j in links:
        adj[i].add(j)
        adj[j].add(i)
    while stack:
        for j in adj[stack.pop()]:
            if j not in seen:
                seen.add(j)
                stack.append(j)
    return len(seen) == N
