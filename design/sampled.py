"""Discrete-time Lyapunov certificate of the sampled loop as the nodes run it.

The map over one consensus period (:func:`dcmg.design.extended.sampled_monodromy`: exact ZOH
of the plant at T_s, one tick of computation delay, forward-Euler integrators, the consensus
snapshot held for one period) is taken at the load-envelope corners (every CPL at the low,
the nominal and the high end of its sector). A consensus period whose frames are lost is
the period as a node runs it then: a link without a value of the round keeps its last
difference in the proportional term and adds nothing to ξ (``control_law``'s held
differences), so with every frame lost ξ holds and δ = ξ − k_P L y_old is held on the old
snapshot, and the node still publishes its own value for the next round. That map is the
period's with the layer's integral gain at zero and no snapshot delivered
(:func:`lost_period`).
A run with at most m consecutive lost periods is a sequence of blocks M_ok M_lostʲ,
j = 0 … m. At the design point (T_s, T_c) the certificate is one P ≻ 0 with

    Mᵀ P M − P ≺ 0   for every corner and every block,

so it holds while the loads switch between corners and the frames are lost in any pattern
of at most m in a row. P is taken from the discrete Lyapunov equation of one map when that
already satisfies every inequality, else from the LMI, solved by the structured barrier
method of :mod:`dcmg.design.storage_search` (built-in grid, 31 states: 1 s; a generated
8-DG grid, 66 states: 13 s; 16 DGs, 129 states: minutes and 4 GB). Over the box of other
(T_s, T_c) each map gets its own P (a frozen corner and a periodic loss pattern): a node
runs at one fixed pair, whose lifted states do not describe the same instants as another
pair's. The conserved Σξ (symmetric links) is projected out first. Every P is accepted only by the eigenvalue check here.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import matrix_balance, null_space, solve_discrete_lyapunov

from dcmg.design import storage_search
from dcmg.design.extended import ExtendedNetwork, SecondaryGains, sampled_monodromy
from dcmg.physics.model import FloatArray

T_S_FACTORS = (0.5, 0.75, 1.0, 1.25)
"""Control periods checked, as multiples of the designed one."""
T_C_RANGE_S = (5e-3, 10e-3, 20e-3)
"""Consensus periods checked [s] (rounded to whole control ticks)."""
LOST_FRAMES = 3
"""Consecutive consensus periods whose frames may all be lost."""
MARGIN_T_S_FACTORS = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
MARGIN_T_C_S = (2.5e-3, 5e-3, 10e-3, 20e-3, 30e-3, 50e-3)
MAX_LOST = 6


@dataclass(frozen=True)
class SampledCase:
    """One (T_s, T_c, lost frames) case of the certificate."""

    T_s: float
    """Control period [s]."""
    T_c: float
    """Consensus period [s] (a whole number of control ticks)."""
    lost_frames: int
    passed: bool
    contraction: float
    """max over maps of √λ_max(P⁻¹ Mᵀ P M): the worst per-block shrink of √(xᵀPx) (≤ 1 − 1e-9
    certifies, :data:`dcmg.design.storage_search.ACCEPT`)."""
    decay_per_s: float
    """log(largest spectral radius of the maps) / T_c: the slowest sampled mode [1/s]."""
    method: str
    """"lyapunov equation" or "barrier search" (how the common P was found), "per map", or
    "none (why)"."""


@dataclass(frozen=True)
class SampledCertificate:
    """The box of the certificate and the margins around the design point."""

    cases: tuple[SampledCase, ...]
    """The design point with one common P, then every (T_s, T_c) of the box, all with
    :data:`LOST_FRAMES` lost frames."""
    T_s_range_s: tuple[float, float]
    """Contiguous certified control periods at the designed T_c (0 lost) [s]."""
    T_c_range_s: tuple[float, float]
    """Contiguous certified consensus periods at the designed T_s (0 lost) [s]."""
    lost_frames: int
    """Most consecutive lost consensus frames certified at the design point."""
    worst_decay_per_s: float
    """Slowest certified decay over the box [1/s]."""

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.cases)


def _reduction(N: int, n_lifted: int) -> FloatArray:
    """Orthonormal columns spanning the lifted states with Σξ = 0 (ξ is the 4th of the six
    blocks [x_p, v, u, ξ, y_pub, y_use], each of N but the first)."""
    npl = n_lifted - 5 * N
    E = np.eye(n_lifted)
    xi = slice(npl + 2 * N, npl + 3 * N)
    U = null_space(np.ones((1, N)))
    keep = np.concatenate([np.arange(0, xi.start), np.arange(xi.stop, n_lifted)])
    return np.hstack([E[:, keep[: xi.start]], E[:, xi] @ U, E[:, keep[xi.start :]]])


def lost_period(
    net: ExtendedNetwork, a: FloatArray, gains: SecondaryGains, T_s: float, n_c: int
) -> FloatArray:
    """The map of one consensus period whose frames are all lost, as the nodes run it: no
    link has a value of the round, so each keeps its last difference in the proportional
    term (δ = ξ − k_P L y_old, held) and ξ does not integrate; the own snapshot is still
    taken and published for the next round. Two laws before this one: integrating the old
    snapshot's error through the loss was measured unstable at the design point with 3 lost
    frames on the built-in grid; dropping the proportional term (the layer off) left the
    lost-frame blocks of a generated 8-DG grid without a common quadratic storage of a margin
    above 5e-9 (:mod:`dcmg.design.storage_search`)."""
    return sampled_monodromy(net, a, SecondaryGains(gains.k_P_V_per_pu, 0.0), T_s, n_c, delivered=False)


def case_maps(
    net: ExtendedNetwork, a: FloatArray, gains: SecondaryGains, T_s: float, n_c: int, lost: int
) -> list[FloatArray]:
    """The block maps M_ok M_lostʲ (j = 0 … lost) at every envelope corner, Σξ projected out."""
    maps = []
    for slope in (net.cpl_low_S, net.cpl_nominal_S, net.cpl_high_S):
        at = replace(net, cpl_nominal_S=slope)
        ok = sampled_monodromy(at, a, gains, T_s, n_c)
        E = _reduction(net.N, ok.shape[0])
        ok_r = E.T @ ok @ E
        gone = E.T @ lost_period(at, a, gains, T_s, n_c) @ E
        block = ok_r
        for _ in range(lost + 1):
            maps.append(block)
            block = block @ gone
    return maps


def contraction(P: FloatArray, maps: list[FloatArray]) -> float:
    """max over maps of √λ_max(P⁻¹ Mᵀ P M) (inf unless P ≻ 0)."""
    w, V = np.linalg.eigh((P + P.T) / 2)
    if w.min() <= 0:
        return float("inf")
    R = V / np.sqrt(w)  # Rᵀ P R = I
    Ri = (V * np.sqrt(w)).T
    worst = 0.0
    for M in maps:
        S = Ri @ M @ R
        worst = max(worst, float(np.linalg.norm(S, 2)))
    return worst


def _balance(maps: list[FloatArray]) -> tuple[FloatArray, FloatArray]:
    """(D, D⁻¹): one diagonal similarity that balances the middle map (units of V, A, pu)."""
    _, (scale, _) = matrix_balance(maps[len(maps) // 2], permute=False, separate=True)
    return np.diag(scale), np.diag(1.0 / scale)


def _own_storage(M: FloatArray) -> FloatArray | None:
    """P of Mᵀ P M − P = −I (None unless M is Schur stable)."""
    if max(abs(np.linalg.eigvals(M))) >= 1.0:
        return None
    try:
        return solve_discrete_lyapunov(M.T, np.eye(M.shape[0]))
    except (np.linalg.LinAlgError, ValueError):
        return None


def common_storage(maps: list[FloatArray]) -> tuple[FloatArray | None, str]:
    """(P, how) with every map contractive in xᵀPx, or (None, why not): the Lyapunov
    equation of each map tried as a common P first, then (up to
    :data:`dcmg.design.storage_search.MAX_STATES` states) the barrier search."""
    D, Di = _balance(maps)
    hat = [Di @ M @ D for M in maps]
    for M in hat:
        P = _own_storage(M)
        if P is not None and contraction(P, hat) <= 1.0 - storage_search.ACCEPT:
            return Di @ P @ Di, "lyapunov equation"
    n = hat[0].shape[0]
    if n > storage_search.MAX_STATES:
        return None, f"none (search not tried: {n} states > {storage_search.MAX_STATES})"
    found = storage_search.search(hat)
    if found.P is not None and contraction(found.P, hat) <= 1.0 - storage_search.ACCEPT:
        return Di @ found.P @ Di, "barrier search"
    return None, f"none (largest margin ≤ {found.margin_bound:.3g})"


def per_map_contraction(maps: list[FloatArray]) -> float:
    """max over maps of the contraction of each map in its own Lyapunov storage (inf if one
    map is not Schur stable)."""
    D, Di = _balance(maps)
    worst = 0.0
    for M in maps:
        hat = Di @ M @ D
        P = _own_storage(hat)
        worst = max(worst, float("inf") if P is None else contraction(P, [hat]))
    return worst


def certify_case(
    net: ExtendedNetwork,
    a: FloatArray,
    gains: SecondaryGains,
    T_s: float,
    T_c: float,
    lost: int,
    common: bool = False,
) -> SampledCase:
    """The certificate at one (T_s, T_c) with up to ``lost`` consecutive lost frames.

    ``common``: one P for every corner and lost-frame block (switching loads, any loss
    pattern); else one P per map (each frozen corner and periodic loss pattern), the
    cheap check used across the box because the common-P LMI costs O(n⁶)."""
    n_c = max(1, round(T_c / T_s))
    maps = case_maps(net, a, gains, T_s, n_c, lost)
    if common:
        P, how = common_storage(maps)
        rho = contraction(P, maps) if P is not None else float("inf")
    else:
        rho, how = per_map_contraction(maps), "per map"
    radius = max(float(max(abs(np.linalg.eigvals(M)))) for M in maps)
    decay = float(np.log(radius) / (n_c * T_s)) if radius > 0 else float("-inf")
    return SampledCase(T_s, n_c * T_s, lost, bool(rho <= 1.0 - storage_search.ACCEPT), rho, decay, how)


def _contiguous(values: tuple[float, ...], ok: list[bool], centre: float) -> tuple[float, float]:
    """The largest run of ``ok`` values around ``centre`` ((nan, nan) if the centre fails)."""
    k = int(np.argmin(np.abs(np.asarray(values) - centre)))
    if not ok[k]:
        return float("nan"), float("nan")
    lo = hi = k
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(values) - 1 and ok[hi + 1]:
        hi += 1
    return values[lo], values[hi]


def sampled_certificate(
    net: ExtendedNetwork, a: FloatArray, gains: SecondaryGains, T_s: float, T_c: float
) -> SampledCertificate:
    """The certificate over the box T_s × :data:`T_S_FACTORS`, :data:`T_C_RANGE_S`, with
    :data:`LOST_FRAMES` lost frames, and the margins around the design point (T_s, T_c)."""
    design_point = certify_case(net, a, gains, T_s, T_c, LOST_FRAMES, common=True)
    box = [certify_case(net, a, gains, T_s * f, t_c, LOST_FRAMES) for f in T_S_FACTORS for t_c in T_C_RANGE_S]
    cases = (design_point, *box)
    ts = tuple(T_s * f for f in MARGIN_T_S_FACTORS)
    ts_ok = [certify_case(net, a, gains, t, T_c, 0).passed for t in ts]
    tc = tuple(t for t in sorted({*MARGIN_T_C_S, T_c}) if t >= T_s)
    tc_ok = [certify_case(net, a, gains, T_s, t, 0).passed for t in tc]
    lost = -1
    while lost < MAX_LOST and certify_case(net, a, gains, T_s, T_c, lost + 1).passed:
        lost += 1
    return SampledCertificate(
        cases=cases,
        T_s_range_s=_contiguous(ts, ts_ok, T_s),
        T_c_range_s=_contiguous(tc, tc_ok, T_c),
        lost_frames=lost,
        worst_decay_per_s=max(c.decay_per_s for c in cases),
    )


def stale_link_timeout_s(lost_frames: int, T_c: float) -> float:
    """The node's stale-link timeout [s]: (m + 1.5) T_c for m certified consecutive lost
    frames (at least 1.5 T_c). A link without a value of the round holds its last difference
    (:func:`lost_period`) until its neighbour has been silent this long, then drops it
    (NeighbourStale). With frames arriving at the consensus ticks, m lost rounds followed by a
    fresh one leave the neighbour silent for at most (m + 1) T_c − T_s; the half period is
    the frames' arrival jitter. (The exporter wrote a fixed 3 T_c before: the third of 3 lost
    frames was held for one tick, then dropped.)"""
    return (max(lost_frames, 0) + 1.5) * T_c
