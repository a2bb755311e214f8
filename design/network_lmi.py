"""Global consensus and communication-topology co-design (corrected Th. "CentralizedTopologyDesign").

Subsystems: N DG error subsystems with ports (ι, u_G) → (Ṽ, y_s) and IF-OFP indices
(ν_V, ν_G, ρ_V, ρ_G) from :mod:`dcmg.design.local`, and L lines ū → Ĩ with (ν̄, ρ̄) from
:mod:`dcmg.design.lines`. The interconnection is

    ι = −𝓑 Ĩ + w_v,   ū = 𝓑ᵀ Ṽ + w̄,   u_G = M y_s,   M_ij = −k_ij (i ≠ j), M_ii = Σ_j k_ij,

i.e. u_G,i = Σ_j k_ij (y_s,i − y_s,j): the paper's consensus on per-unit currents, with
k_ij the gain DG i applies to what it hears from DG j [V/pu]. Performance outputs are the
voltage errors and the sharing deviations y_s − mean(y_s); disturbances are the PCC
current w_v [A] and the line voltage w̄ [V].

With v = [Ṽ, y_s, Ĩ, w_v, w̄] the network is L2-stable with gain γ from w to z if
Σ p_k s_k + zᵀz − γ² wᵀw ≤ 0 for every v (Prop. "synthesizeM"). Only the u_G rows depend
on the unknown M; with Q = diag(p |ν_G|) M (zero row sums, the sparsity of the links) and
a Schur complement on those rows alone, the condition is the LMI

    [[diag(p |ν_G|), Q S_s], [S_sᵀ Qᵀ, −Φ(p, p̄, Q, γ²)]] ≻ 0,

of size 4N + 2L (the paper's W is 6N + 3L + more). Every other row is fixed, so no
subsystem other than the consensus inputs needs ν < 0, and no slack matrix is used: a
solver "success" must pass the eigenvalue check of :func:`global_lmi_matrix`.

The sum is over exactly the supplies the local LMIs proved: each DG's −ρ_G y_s² is in Φ
whenever ρ_G ≠ 0, with or without the consensus channel, and the y_s rows are dropped only
when no DG's supply has a y_s term and there is no channel (u_G = 0). A DG certified with the
consensus credit (ρ_G < 0) but composed without the channel therefore leaves +p|ρ_G| on a
y_s diagonal of Φ that nothing pays, and the LMI fails, as it must (docs/theory.md §4.3.2).

Topology: the objective adds Σ c_ij |Q_ij| (link costs from distance, halved for physical
neighbours) to c_γ γ², with iteratively re-weighted ℓ1 to reach true zeros; links below a
threshold are pruned and the gains re-optimised on the remaining support.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cvxpy as cp
import numpy as np

from dcmg.design.lines import LineIndices
from dcmg.design.local import LocalDesign
from dcmg.errors import InfeasibleDesign
from dcmg.physics.model import FloatArray

if TYPE_CHECKING:
    from dcmg.design.secondary import SecondaryDesign

ACCEPTED = ("optimal", "optimal_inaccurate")


@dataclass(frozen=True)
class GlobalOptions:
    """Options of the global co-design."""

    weight_voltage: float = 1.0
    """z_V = q_V Ṽ [1/V · V]."""
    weight_sharing: float = 1.0
    """z_s = q_s (y_s − mean y_s)."""
    cost_gamma: float = 1.0
    """c_γ: weight of γ² in the objective."""
    gamma_sq_max: float = 1e3
    """γ̄: upper bound on γ²."""
    consensus: bool = False
    """Co-design the consensus channel u_G ← y_s (the local designs must certify the consensus
    port, ``LocalOptions.consensus_port``). Off by default: with per-channel (diagonal)
    supply rates the DG's consensus output has no positive index (ρ_G ≈ −7 … −24 V/pu
    measured, because injected line current reaches the converter current 1:1 at DC), so the
    LMI is infeasible with it; without it the network is certified."""
    reweight_iterations: int = 3
    prune_relative: float = 1e-3
    """Links with |k_ij| below this share of the largest |k| are removed."""
    margin: float = 1e-7
    solver: str = "CLARABEL"


@dataclass(frozen=True)
class GlobalDesign:
    """Consensus gains, topology and the certified L2 gain."""

    consensus_gain: FloatArray
    """k (N × N): k[i, j] is DG i's gain on DG j's per-unit current [V/pu]; diagonal 0."""
    links: tuple[tuple[int, int], ...]
    """(i, j): DG i listens to DG j (0-based matrix indices)."""
    gamma: float
    """Certified L2 gain from w to z."""
    p: FloatArray
    p_bar: FloatArray
    Q: FloatArray
    communication_cost: float
    status: str
    solve_time_s: float
    whole_network: SecondaryDesign | None = None
    """The whole-network certificate used instead of this LMI when it has no solution
    (``status`` is then ``"whole-network"``, :mod:`dcmg.design.whole_network`)."""


@dataclass(frozen=True)
class NetworkData:
    """What the global LMI needs, gathered from the local designs and the grid."""

    incidence: FloatArray
    dg: tuple[LocalDesign, ...]
    lines: tuple[LineIndices, ...]
    allowed: FloatArray
    """N × N 0/1 mask of allowed links (diagonal 0)."""
    link_cost: FloatArray
    """N × N communication cost c_ij of each link."""


#: The blocks of the port vector v = [Ṽ (N), y_s (N), Ĩ (L), w_v (N), w̄ (L)], in order.
_PORTS = ("V", "s", "I", "wv", "wl")


def _port_sizes(N: int, L: int) -> tuple[int, ...]:
    return (N, N, L, N, L)


def _selectors(N: int, L: int):
    """S_V, S_s, S_I, S_wv, S_wl: the rows of the identity that read each block of v."""
    sizes = _port_sizes(N, L)
    return tuple(np.split(np.eye(sum(sizes)), np.cumsum(sizes)[:-1]))


def _he(X):
    return X + X.T


def _phi(net: NetworkData, options: GlobalOptions, p, p_bar, Q, gamma_sq, lib):
    """Φ: the quadratic form Σ p s + zᵀz − γ² wᵀw without the Schur-complemented part.

    Every DG's supply enters with every term its local LMI has, −ρ_G y_s² included; the
    caller drops the y_s rows and columns only when they are all zero (:func:`pays_y_s`).
    """
    B = net.incidence
    N, L = B.shape
    S_V, S_s, S_I, S_wv, S_wl = _selectors(N, L)
    F_iota = -B @ S_I + S_wv
    F_ubar = B.T @ S_V + S_wl
    nu_V = np.array([-d.nu[0] for d in net.dg])  # |ν_V|
    nu_G = np.array([-d.nu[1] for d in net.dg])  # |ν_G|
    rho_V = np.array([d.rho[0] for d in net.dg])
    rho_G = np.array([d.rho[1] for d in net.dg])
    nu_l = np.array([-ln.nu_S for ln in net.lines])
    rho_l = np.array([ln.rho_ohm for ln in net.lines])
    diag = cp.diag if lib is cp else np.diag
    mul = cp.multiply if lib is cp else np.multiply
    phi = (
        F_iota.T @ diag(mul(p, nu_V)) @ F_iota
        + 0.5 * _he(F_iota.T @ diag(p) @ S_V)
        - S_V.T @ diag(mul(p, rho_V)) @ S_V
        - (S_s.T @ diag(mul(p, rho_G)) @ S_s if pays_y_s(net, options) else 0)
        + F_ubar.T @ diag(mul(p_bar, nu_l)) @ F_ubar
        + 0.5 * _he(F_ubar.T @ diag(p_bar) @ S_I)
        - S_I.T @ diag(mul(p_bar, rho_l)) @ S_I
        + (0.5 * _he(S_s.T @ Q.T @ np.diag(1.0 / nu_G) @ S_s) if options.consensus else 0)
    )
    center = np.eye(N) - np.ones((N, N)) / N
    H = options.weight_voltage * S_V
    if options.consensus:
        H = np.vstack([H, options.weight_sharing * center @ S_s])
    S_w = np.vstack([S_wv, S_wl])
    return phi + H.T @ H - gamma_sq * (S_w.T @ S_w)


def global_lmi_matrix(net: NetworkData, options: GlobalOptions, design: GlobalDesign) -> FloatArray:
    """The assembled global LMI at the design's values (numpy); certified iff ≻ 0."""
    N, L = net.incidence.shape
    _, S_s, *_ = _selectors(N, L)
    nu_G = np.array([-d.nu[1] for d in net.dg])
    phi = _phi(net, options, design.p, design.p_bar, design.Q, design.gamma**2, np)
    if not options.consensus:
        keep = _kept_rows(net, options)
        return -phi[np.ix_(keep, keep)]
    top = np.hstack([np.diag(design.p * nu_G), design.Q @ S_s])
    return np.vstack([top, np.hstack([(design.Q @ S_s).T, -phi])])


def pays_y_s(net: NetworkData, options: GlobalOptions) -> bool:
    """Whether the network LMI has y_s rows: with the consensus channel, or when any DG's
    certified supply has a y_s term (ρ_G ≠ 0), which the sum must then carry."""
    return options.consensus or any(d.rho[1] != 0.0 for d in net.dg)


def _kept_rows(net: NetworkData, options: GlobalOptions) -> np.ndarray:
    """Rows of v the LMI keeps without the consensus channel: all of them when some DG's
    supply has a y_s term (:func:`pays_y_s`), else all but the y_s block (u_G = 0 and no
    supply term reads y_s)."""
    N, L = net.incidence.shape
    block = np.repeat(np.arange(len(_PORTS)), _port_sizes(N, L))
    if pays_y_s(net, options):
        return np.arange(block.size)
    return np.flatnonzero(block != _PORTS.index("s"))


def _solve_once(net: NetworkData, options: GlobalOptions, weights: FloatArray, support: FloatArray):
    N, L = net.incidence.shape
    _, S_s, *_ = _selectors(N, L)
    nu_G = np.array([-d.nu[1] for d in net.dg])
    p = cp.Variable(N, name="p")
    p_bar = cp.Variable(L, name="p_bar")
    gamma_sq = cp.Variable(name="gamma_sq")
    off = cp.Variable((N, N), name="Q_offdiag")
    Q = off - cp.diag(cp.sum(off, axis=1))  # zero row sums: consensus vanishes at equal sharing
    # Each multiplier bounded on its own: a bound on their sum (used before) made the LMI
    # infeasible beyond ~40 DGs, where the multipliers needed (≈ 14 … 17 each) add up to more.
    cons = [p >= 1e-3, p_bar >= 1e-3, p <= 1e3, p_bar <= 1e3, gamma_sq >= 0]
    cons += [gamma_sq <= options.gamma_sq_max, cp.multiply(1 - support, off) == 0]
    phi = _phi(net, options, p, p_bar, Q, gamma_sq, cp)
    if options.consensus:
        W = cp.bmat([[cp.diag(cp.multiply(p, nu_G)), Q @ S_s], [(Q @ S_s).T, -phi]])
    else:
        keep = _kept_rows(net, options)
        W = -phi[keep][:, keep]
        cons.append(off == 0)
    cons.append((W + W.T) / 2 >> options.margin * np.eye(W.shape[0]))
    objective = options.cost_gamma * gamma_sq + cp.sum(cp.multiply(weights * net.link_cost, cp.abs(off)))
    problem = cp.Problem(cp.Minimize(objective), cons)
    status = _solve_robustly(problem, options.solver, dense=N <= DENSE_FALLBACK_MAX_DGS)
    if status == "solver_error":
        return status, None, 0.0
    elapsed = float(problem.solver_stats.solve_time or 0.0)
    if problem.status not in ACCEPTED or p.value is None:
        return problem.status, None, elapsed
    Qv = off.value - np.diag(off.value.sum(axis=1))
    return problem.status, (p.value, p_bar.value, Qv, float(gamma_sq.value)), elapsed


#: Clarabel settings tried in turn. Its default clique-graph merge of the chordal
#: decomposition was measured to panic (index out of bounds, Clarabel 0.11) on the 64-DG
#: benchmark grid, so the parent-child merge comes first. On the generated 48-DG grid it
#: stalls near the optimum with a NumericalError; ten times the default static
#: regularisation (1e-8) converges there in 37 iterations, while the clique-graph merge ran
#: for minutes.
_CLARABEL_FALLBACKS = (
    {"chordal_decomposition_merge_method": "parent_child"},
    {"chordal_decomposition_merge_method": "parent_child", "static_regularization_constant": 1e-7},
    {},
    {"chordal_decomposition_enable": False},
)


DENSE_FALLBACK_MAX_DGS = 16
"""The last of :data:`_CLARABEL_FALLBACKS` (no chordal decomposition: one dense LMI) is tried
only up to this many DGs. Measured on the generated radial/cable 32-DG grid (seed 2): the
three sparse settings each stopped with a NumericalError within 0.2 s, and the dense solve
took 230 s to report the LMI infeasible (the design then certified by the whole-network
storage, as it does when the solver gives up: a solver error is not a proof either way)."""


def _solve_robustly(problem: cp.Problem, solver: str, dense: bool = True) -> str:
    """Solve; on a solver failure or a Rust panic inside Clarabel, retry with safer settings
    (the dense one only where ``dense``: :data:`DENSE_FALLBACK_MAX_DGS`)."""
    attempts = _CLARABEL_FALLBACKS if solver == "CLARABEL" else ({},)
    if not dense:
        attempts = tuple(a for a in attempts if a.get("chordal_decomposition_enable", True))
    for settings in attempts:
        try:
            with warnings.catch_warnings():  # "may be inaccurate": every result is re-checked
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=solver, **settings)
            return problem.status
        except cp.SolverError:
            continue
        except BaseException as exc:  # pyo3's PanicException derives from BaseException
            if type(exc).__name__ != "PanicException":
                raise
    return "solver_error"


def design_global(net: NetworkData, options: GlobalOptions = GlobalOptions()) -> GlobalDesign:
    """Co-design consensus gains and topology; returns a design that the numerical check
    of :func:`global_lmi_matrix` confirms (λ_min > 0). When the solver's answer misses that
    check by its own inaccuracy (measured at 48 DGs: "optimal_inaccurate", λ_min = −1e-7
    against a margin of 1e-7), it is solved again with a 10× and then 100× larger margin.

    Raises
    ------
    InfeasibleDesign
        When the LMI has no certified solution even with every allowed link.
    """
    first = None
    for strictness in (1.0, 10.0, 100.0):
        strict = GlobalOptions(**{**options.__dict__, "margin": options.margin * strictness})
        design = _design_global(net, strict)  # raises when the solver finds no point at all
        lam = float(np.linalg.eigvalsh(global_lmi_matrix(net, options, design)).min())
        if lam > 0:
            return design
        first = first or (design.status, lam)
    raise InfeasibleDesign(
        f"global LMI: the solver reported {first[0]!r} but the assembled matrix has λ_min = {first[1]:.3g} ≤ 0 "
        "(also with 10× and 100× the margin)"
    )


def _design_global(net: NetworkData, options: GlobalOptions) -> GlobalDesign:
    """One co-design at the given margin (not yet checked)."""
    N = net.incidence.shape[0]
    if options.consensus and not all(d.consensus_port for d in net.dg):
        raise InfeasibleDesign(
            "global LMI: the consensus channel needs every DG's local certificate to cover the "
            "consensus port u_G → y_s (LocalOptions.consensus_port); "
            f"{', '.join(d.name for d in net.dg if not d.consensus_port)} certified without it"
        )
    support = net.allowed.copy()
    weights = np.ones((N, N))
    elapsed = 0.0
    result = None
    status = "not solved"
    # Without the consensus channel there are no links to re-weight or prune: one solve.
    for _ in range(max(1, options.reweight_iterations) if options.consensus else 1):
        status, result, dt = _solve_once(net, options, weights, support)
        elapsed += dt
        if result is None:
            break
        off = np.abs(result[2] - np.diag(np.diag(result[2])))
        weights = 1.0 / (off / (off.max() + 1e-12) + 1e-3)
    if result is None:
        why = (
            "the solver stopped on a numerical error with every setting tried (no proof either way)"
            if status == "solver_error"
            else f"solver status {status!r}"
        )
        raise InfeasibleDesign(f"global LMI: {why} with every allowed link available")
    # Prune weak links, re-optimise γ on the remaining support (no ℓ1 cost).
    polished = None
    if options.consensus:
        k = _consensus_gains(net, result[0], result[2])
        kmax = np.abs(k).max()
        keep = (np.abs(k) > options.prune_relative * kmax) if kmax > 1e-9 else np.zeros_like(k, dtype=bool)
        polish = GlobalOptions(**{**options.__dict__, "reweight_iterations": 1})
        status, polished, dt = _solve_once(net, polish, np.zeros((N, N)), keep.astype(float))
        elapsed += dt
    if polished is not None:
        result = polished
        support = keep.astype(float)
    p, p_bar, Q, gamma_sq = result
    k = _consensus_gains(net, p, Q) if options.consensus else np.zeros((N, N))
    k[support == 0] = 0.0
    links = tuple((i, j) for i in range(N) for j in range(N) if i != j and k[i, j] != 0.0)
    design = GlobalDesign(
        consensus_gain=k,
        links=links,
        gamma=float(np.sqrt(max(gamma_sq, 0.0))),
        p=np.asarray(p),
        p_bar=np.asarray(p_bar),
        Q=Q,
        communication_cost=float(sum(net.link_cost[i, j] for i, j in links)),
        status=status,
        solve_time_s=elapsed,
    )
    return design


def _consensus_gains(net: NetworkData, p: FloatArray, Q: FloatArray) -> FloatArray:
    """k = −diag(p |ν_G|)⁻¹ Q off the diagonal [V/pu] (Q = diag(p |ν_G|) M)."""
    nu_G = np.array([-d.nu[1] for d in net.dg])
    k = -(Q / (p * nu_G)[:, None])
    np.fill_diagonal(k, 0.0)
    return k
