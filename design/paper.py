"""The paper's method exactly as printed, run to reproduce its failure (``--method paper``).

Stages, each reported with the solver status and an independent eigenvalue check:

1. Th. "Local_CPL" / "LocalControllerDesign": the printed 7-block (13 × 13) local LMI per
   DG, with μ_i prespecified (several values are tried) and λ_i = 1/(α_i β_i),
   α_i = P/V_max², β_i = P/V_min² as printed (no 1/C_t).
2. Lm. "LineDissipativityStep": the 2 × 2 line LMI (feasible, ν̄ = 0, ρ̄ = R).
3. Th. "CentralizedTopologyDesign": the printed global LMI W + S > 0 with the slack S,
   using the most favourable DG indices that integral action allows with these ports
   (ν_i = −C_t,i/2, ρ_i = |ν_i|/C_t,i², see ``docs/theory.md``) when stage 1 gives none.
   The solver's γ is reported together with λ_min(W) without the slack: a negative value
   means the "solution" certifies nothing.

Nothing from this module is ever written as gains.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from dcmg.physics.grid import Grid
from dcmg.physics.model import dg_matrices, grid_arrays, interconnection

MU_VALUES = (0.1, 1.0, 10.0)


@dataclass(frozen=True)
class StageOutcome:
    stage: str
    item: str
    solver: str
    status: str
    min_eig: float | None
    """λ_min of the printed LMI at the returned point (≥ 0 needed); None if no point."""
    note: str = ""


@dataclass(frozen=True)
class PaperReport:
    outcomes: tuple[StageOutcome, ...]
    gamma_with_slack: float | None
    min_eig_W: float | None
    explanation: tuple[str, ...]

    @property
    def certified(self) -> bool:
        return (
            False
            if self.min_eig_W is None
            else self.min_eig_W > 0
            and all(o.min_eig is not None and o.min_eig >= 0 for o in self.outcomes if o.stage == "local")
        )


def _solve(problem: cp.Problem, solver: str) -> str:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=solver, **({"max_iters": 2000} if solver == "SCS" else {}))
    except cp.SolverError:
        return "solver_error"
    return problem.status


def local_lmi_as_printed(A, B, B_aw, alpha: float, beta: float, mu: float):
    """The printed LMI of Th. LocalControllerDesign (first matrix) and its variables."""
    Pt = cp.Variable((3, 3), symmetric=True, name="P_tilde")
    Kt = cp.Variable((1, 3), name="K_tilde")
    sigma = cp.Variable(name="sigma")
    delta = cp.Variable(name="delta_tilde")
    nu = cp.Variable(name="nu")
    rho_t = cp.Variable(name="rho_tilde")
    e1 = np.array([[1.0], [0.0], [0.0]])
    I3 = np.eye(3)
    lam = 1.0 / (alpha * beta)
    Ahat = A @ Pt + B @ Kt
    Delta = -(Ahat + Ahat.T) + Pt @ e1 @ e1.T + e1 @ e1.T @ Pt - I3
    Phi = -e1 - (alpha + beta) / (2 * alpha * beta) * Pt @ e1
    col4 = -B_aw + mu / 2 * Kt.T
    z31, z11 = np.zeros((3, 1)), np.zeros((1, 1))

    def s(x):
        return cp.reshape(x, (1, 1), order="C")

    M = cp.bmat(
        [
            [-nu * I3, 0.5 * Pt - I3, z31, z31, z31, z31, np.zeros((3, 3))],
            [(0.5 * Pt - I3).T, Delta, Phi, col4, z31, z31, Pt],
            [z31.T, Phi.T, lam * np.ones((1, 1)), z11, z11, z11, z31.T],
            [z31.T, col4.T, z11, mu * np.ones((1, 1)), -mu / 2 * np.ones((1, 1)), z11, z31.T],
            [z31.T, z31.T, z11, -mu / 2 * np.ones((1, 1)), s(sigma), z11, z31.T],
            [z31.T, z31.T, z11, z11, z11, s(delta), z31.T],
            [np.zeros((3, 3)), Pt, z31, z31, z31, z31, rho_t * I3],
        ]
    )
    cons = [Pt >> 1e-6 * I3, sigma >= 0, rho_t >= 1e-6, delta >= 0, (M + M.T) / 2 >> 0]
    return cons, M, (Pt, Kt, sigma, delta, nu, rho_t)


def run_paper(grid: Grid, solvers: tuple[str, ...] = ("CLARABEL", "SCS"), k_aw: float = 1.0) -> PaperReport:
    """Run the printed method on a grid; see the module docstring."""
    arr = grid_arrays(grid)
    outcomes: list[StageOutcome] = []
    vmin, vmax = grid.voltage.min_V, grid.voltage.max_V
    for dg in grid.dg:
        m = dg_matrices(dg, k_aw)
        P = dg.load.P_W
        alpha, beta = P / vmax**2, P / vmin**2
        for mu in MU_VALUES:
            for solver in solvers:
                cons, M, (Pt, *_rest) = local_lmi_as_printed(m.A, m.B, m.B_aw, alpha, beta, mu)
                status = _solve(cp.Problem(cp.Minimize(0), cons), solver)
                eig = None
                if Pt.value is not None and M.value is not None:
                    eig = float(np.linalg.eigvalsh((M.value + M.value.T) / 2).min())
                outcomes.append(StageOutcome("local", f"{dg.name} μ={mu:g}", solver, status, eig))
    for k, ln in enumerate(grid.line):
        outcomes.append(
            StageOutcome(
                "line",
                f"line {k + 1} ({ln.name})",
                "closed form",
                "optimal",
                0.0,
                f"ν̄ = 0, ρ̄ = R = {ln.R_ohm:g} Ω",
            )
        )
    outcomes.append(_unified(grid, solvers[0], k_aw))
    outcomes += _xi_is_unbounded(solvers[0])
    gamma, lam, status, strict = _global_with_slack(grid, arr)
    outcomes.append(StageOutcome("global", "W + S > 0 (with slack)", "CLARABEL", status, lam))
    outcomes.append(StageOutcome("global", "W > 0 (no slack)", "CLARABEL", strict, None))
    explanation = _explain(grid, outcomes, lam)
    return PaperReport(tuple(outcomes), gamma, lam, explanation)


def _unified(grid: Grid, solver: str, k_aw: float, mu: float = 1.0) -> StageOutcome:
    """Th. LocalControllerDesign in full: local LMIs, line LMIs, the 3 × 3 "Schur" and the
    6 × 6 necessary conditions (read with the scalar first components of C̄_il, C_il, since
    the printed blocks do not fit), with p_i, p̄_l prespecified as in the paper."""
    p, pb = grid.design.p_dg, grid.design.p_line
    vmin, vmax = grid.voltage.min_V, grid.voltage.max_V
    cons = []
    gts = []
    dgvars = []
    for dg in grid.dg:
        m = dg_matrices(dg, k_aw)
        P = dg.load.P_W
        c, _M, variables = local_lmi_as_printed(m.A, m.B, m.B_aw, P / vmax**2, P / vmin**2, mu)
        cons += c
        dgvars.append(variables)
    linevars = []
    for ln in grid.line:
        Pb, nub, rhob = cp.Variable(), cp.Variable(), cp.Variable()
        Ml = cp.bmat([[2 * Pb * ln.R_ohm / ln.L_H - rhob, 0.5 - Pb / ln.L_H], [0.5 - Pb / ln.L_H, -nub]])
        cons += [Pb >= 1e-9, (Ml + Ml.T) / 2 >> 0]
        linevars.append((nub, rhob))
    for k, ln in enumerate(grid.line):
        for dg_id in (ln.from_dg, ln.to_dg):
            i = grid.index_of(dg_id)
            _Pt, _Kt, _sigma, _delta, nu, rho_t = dgvars[i]
            nub, rhob = linevars[k]
            B_il = 1.0 if dg_id == ln.from_dg else -1.0
            cb, cl = -B_il / grid.dg[i].C_t_F, B_il
            xi, s1, s2, gt = cp.Variable(), cp.Variable(), cp.Variable(), cp.Variable()
            gts.append(gt)
            S3 = cp.bmat([[1.0, nub, rho_t], [nub, s1, xi], [rho_t, xi, s2]])
            a = -p * nu
            W6 = cp.bmat(
                [
                    [a, 0, 0, 0, a * cb, a],
                    [0, -pb * nub, 0, -pb * xi * cl, 0, -pb * nub],
                    [0, 0, 1, rho_t, 1, 0],
                    [
                        0,
                        -cl * xi * pb,
                        rho_t,
                        p * rho_t,
                        -0.5 * p * cb * rho_t - 0.5 * cl * pb * rho_t,
                        -0.5 * p * rho_t,
                    ],
                    [a * cb, 0, 1, -0.5 * cb * p * rho_t - 0.5 * pb * cl * rho_t, pb * rhob, -0.5 * pb],
                    [a, -pb * nub, 0, -0.5 * p * rho_t, -0.5 * pb, gt],
                ]
            )
            cons += [
                (S3 + S3.T) / 2 >> 0,
                (W6 + W6.T) / 2 >> 1e-9 * np.eye(6),
                gt >= 0,
                gt <= grid.design.gamma_bar,
            ]
    status = _solve(cp.Problem(cp.Minimize(cp.sum(cp.hstack(gts))), cons), solver)
    return StageOutcome(
        "unified", "Th. LocalControllerDesign", solver, status, None, f"μ = {mu:g}, all DGs and lines"
    )


def _xi_is_unbounded(solver: str) -> list[StageOutcome]:
    """The 3 × 3 "Schur" constraint meant to enforce ξ ≥ ν̄ρ̃: minimise and maximise ξ."""
    out = []
    for sense, name in ((cp.Minimize, "min ξ"), (cp.Maximize, "max ξ")):
        xi, s1, s2 = cp.Variable(), cp.Variable(), cp.Variable()
        S3 = cp.bmat([[1.0, -0.01, 1.0], [-0.01, s1, xi], [1.0, xi, s2]])
        status = _solve(cp.Problem(sense(xi), [(S3 + S3.T) / 2 >> 0]), solver)
        out.append(StageOutcome("schur", f"{name} (ν̄ = −0.01, ρ̃ = 1)", solver, status, None))
    return out


def _global_with_slack(grid: Grid, arr) -> tuple[float | None, float | None, str, str]:
    """Th. CentralizedTopologyDesign as printed, with the slack S, no consensus (K = 0)."""
    N, L = grid.n_dg, grid.n_line
    ic = interconnection(grid)
    C_t = arr.C_t_F
    nu = -C_t / 2  # most favourable indices integral action allows with η ∈ R³, y = x̃
    rho = -nu / C_t**2
    nu_l = -1e-3  # ν̄ < 0 so that X̄¹² = −1/(2ν̄) exists; ρ̄ on the lemma's front
    rho_l = arr.R_line_ohm + arr.R_line_ohm**2 * abs(nu_l)
    p = cp.Variable(N, name="p")
    pb = cp.Variable(L, name="p_bar")
    gt = cp.Variable(name="gamma_tilde")
    n3 = ic.C_bar.shape[0]  # DG states
    rep = ic.owner  # maps DG weights to their rows
    Xp11 = cp.diag(cp.multiply(p, -nu) @ rep)
    Xp22 = cp.diag(cp.multiply(p, -rho) @ rep)
    X21Xp11 = cp.diag((p / 2) @ rep)  # (−1/(2ν))(−pν) = p/2
    Xb11 = cp.diag(cp.multiply(pb, -nu_l))
    Xb22 = cp.diag(cp.multiply(pb, -rho_l))
    Xb21Xb11 = cp.diag(pb / 2)
    E = ic.E
    Eb = np.diag(1 / arr.L_line_H)
    Ec = np.hstack([E, np.zeros((n3, L))])
    Ebc = np.hstack([np.zeros((L, n3)), Eb])
    Hc = np.vstack([np.eye(n3), np.zeros((L, n3))])
    Hbc = np.vstack([np.zeros((n3, L)), np.eye(L)])
    nz = nw = n3 + L

    def Z(r, c):
        return np.zeros((r, c))

    Cb, Cm = ic.C_bar, ic.C
    W = cp.bmat(
        [
            [Xp11, Z(n3, L), Z(n3, nz), Z(n3, n3), Xp11 @ Cb, Xp11 @ Ec],
            [Z(L, n3), Xb11, Z(L, nz), Xb11 @ Cm, Z(L, L), Xb11 @ Ebc],
            [Z(nz, n3), Z(nz, L), np.eye(nz), Hc, Hbc, Z(nz, nw)],
            [Z(n3, n3), (Xb11 @ Cm).T, Hc.T, -Xp22, -X21Xp11 @ Cb - Cm.T @ Xb21Xb11, -X21Xp11 @ Ec],
            [(Xp11 @ Cb).T, Z(L, L), Hbc.T, (-X21Xp11 @ Cb - Cm.T @ Xb21Xb11).T, -Xb22, -Xb21Xb11 @ Ebc],
            [
                (Xp11 @ Ec).T,
                (Xb11 @ Ebc).T,
                Z(nw, nz),
                (-X21Xp11 @ Ec).T,
                (-Xb21Xb11 @ Ebc).T,
                gt * np.eye(nw),
            ],
        ]
    )
    size = W.shape[0]
    # A diagonal slack (the authors' scripts penalise a slack matrix; a diagonal one is
    # enough to show that W + S > 0 does not make W positive definite, and is fast).
    s_diag = cp.Variable(size, nonneg=True, name="S_diag")
    S = cp.diag(s_diag)
    Wsym = (W + W.T) / 2
    cons = [p >= 1e-3, pb >= 1e-3, gt >= 1e-6, gt <= grid.design.gamma_bar, cp.sum(s_diag) <= 1e4]
    cons.append(Wsym + S >> 1e-6 * np.eye(size))
    status = _solve(cp.Problem(cp.Minimize(gt + 1.0 * cp.trace(S)), cons), "CLARABEL")
    if p.value is None:
        return None, None, status, "not run"
    lam = float(np.linalg.eigvalsh(Wsym.value).min())
    gamma = float(np.sqrt(gt.value))
    strict = _solve(cp.Problem(cp.Minimize(gt), [*cons, s_diag == 0]), "CLARABEL")
    return gamma, lam, status, strict


def _explain(grid: Grid, outcomes: list[StageOutcome], lam: float | None) -> tuple[str, ...]:
    notes = []
    for o in outcomes:
        if o.stage == "schur" and o.status.startswith("unbounded"):
            notes.append(
                f"stage schur: {o.item} is {o.status}: the 3 × 3 constraint does not bound ξ (erratum E10)"
            )
        if o.stage == "unified" and o.status != "optimal":
            notes.append(
                f"stage unified: Th. LocalControllerDesign with its necessary conditions: {o.status}"
            )
    local = [o for o in outcomes if o.stage == "local"]
    ok = [o for o in local if o.min_eig is not None and o.min_eig >= -1e-9 and o.status == "optimal"]
    if not ok:
        notes.append(
            "stage local: no DG and no μ gives a point of the printed local LMI (Th. LocalControllerDesign): "
            "δ̃ and ν appear only on the diagonal, the (1,2) block ½P̃ − I and the −I of the InvSchur bound "
            "cannot be balanced (errata E4–E6 in docs/theory.md)"
        )
        bad = [o for o in local if o.min_eig is not None and o.min_eig < -1e-9]
        if bad:
            worst = min(bad, key=lambda o: o.min_eig)
            notes.append(
                f"stage local: {len(bad)} solver 'solutions' violate the LMI they claim to solve "
                f"(worst λ_min = {worst.min_eig:.3g}, {worst.solver}, {worst.item})"
            )
    for k, ln in enumerate(grid.line):
        notes.append(
            f"line {k + 1}: R_l = {ln.R_ohm:.3g} Ω: with the paper's ports (η ∈ R³, y = x̃) integral action forces "
            "ν_i ≤ −C_t,i/2 and ρ_i ≤ |ν_i|/C_t,i², and W ≻ 0 then needs far larger line resistances than this"
        )
    if lam is not None and lam <= 0:
        notes.append(
            f"stage global: the slack run returns a γ, but λ_min(W) = {lam:.3g} ≤ 0 without the slack: "
            "W + S > 0 does not imply W ≻ 0, so it certifies nothing"
        )
    return tuple(notes)
