"""The independent certificate: every check on the loop rebuilt from the code that runs.

It shares nothing with the designer's model builders (contract "Certificate" in
``.importlinter``, like the oracle's); the one check that needs the designer's model, its
comparison with the linearisation of what runs, takes it from the design result
(``DesignResult.designer_model``, built by the designer). Its model is the numerical linearisation of the
plant's vector field and of the nodes' law kernel (:mod:`dcmg.simulation.running_loop`),
with the grid's own parameters and the gain files the design writes. From the design it
reads only results: the storage matrices, multipliers and indices, the operating point, the
certified envelope, and the coordinates its storages refer to. The inequalities are
assembled here, in their own form, from that model; the designer's own re-check of its
solver against its builders is :mod:`dcmg.design.self_check`, not part of this.

A design is certified only when every check passes:

- the running code is one loop: the exact discretisation of the plant's vector field is the
  plant step's Jacobian, and with the CPLs it is the step's exponential Euler sub-steps
  (the CPL current held over each); DGs and lines meet only through the grid's line ports;
- per DG: the dissipation inequality Ṡ ≤ s(ι, Ṽ) − 2τ φ(φ + θũ) as a matrix at both CPL
  vertices (negative definite), the storage positive definite, the inequality on ≥ 10⁵
  samples with the true CPL current and the true dead-zone and on as many with arbitrary
  sector members, and the indices consistent with the DC gain;
- per line: Ṡ ≤ s̄(ū, Ĩ) as a matrix (negative semidefinite), the storage positive;
- the network: Σ p s + Σ p̄ s̄ + zᵀz − γ²|w|² negative definite over the interconnection,
  every weight p, p̄ positive (or the whole-network storage inequality the designer fell
  back to);
- the local loops (no layer): Hurwitz with the CPL at its tangent, H∞ w → z ≤ γ, the
  sampled loop (plant step, one tick of delay) stable at T_s;
- with the sharing layer: its storage inequality with the CPL and dead-zone multipliers in
  the design's coordinates (negative definite) and its storage positive definite, Σ ξ kept
  by the running law, V̇ + zᵀz − γ²|w|² ≤ 0 on 10⁵ samples with the true loads of the
  envelope and the true dead-zone, Hurwitz and H∞ ≤ its γ, the lifted sampled loop decaying
  at both ends of the envelope's sector;
- the oracle (:mod:`dcmg.simulation.oracle`): the designer's model equals the linearised
  running code to 1e-6 relative, and the lifted sampled loop is stable with a discrete
  Lyapunov certificate at the nominal loads and every envelope corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm, null_space

from dcmg.blas import single_blas_thread
from dcmg.contract.plausibility import problems
from dcmg.design.certificate import Certificate, Check, check
from dcmg.physics.model import grid_arrays
from dcmg.physics.plant import Loads, Plant
from dcmg.simulation.oracle import (
    PLANT_SUBSTEPS,
    Corner,
    conserved,
    lifted_loop,
    loop_figures,
    operating_point,
    oracle_report,
    plant_jacobian,
    provisional_gains,
    report_checks,
)
from dcmg.simulation.running_loop import (
    LoopModel,
    PlantModel,
    anti_windup_rates,
    line_inputs,
    loop_model,
    plant_model,
    running_law,
    without_links,
)

FloatArray = NDArray[np.float64]

STRUCTURE_TOLERANCE = 1e-6
"""Largest relative residual accepted where the running code must have an exact structure."""
LOSSLESS_TOLERANCE = 1e-9
"""A line's inequality is non-strict (lossless at its front point): λ_max ≤ this share of
its largest entry, the linearisation's rounding."""
MESH_FRACTION = 0.9


@dataclass(frozen=True)
class Running:
    """What the certificate works on, built once per design."""

    result: object
    plant: Plant
    gains: tuple
    incidence: FloatArray
    rated_A: FloatArray
    V_ref_V: FloatArray
    local: LoopModel
    """The local loops (no sharing, no consensus links), CPL removed (impedance loads only)."""
    local_tangent: LoopModel
    """The same with the CPL at its tangent at the nominal operating point."""
    full: LoopModel
    """The loop as the gain files run it (sharing and consensus links), CPL removed."""
    full_tangent: LoopModel
    B_l: FloatArray
    consensus_M: FloatArray
    """u_G = M y (N × N) [V/pu]."""
    point: object
    step_residual: float
    cpl_residual: float
    """:func:`_cpl_residual`: the step with the CPLs against the vector field's CPL term."""


def build(result) -> Running:
    """The running loop's models at the design's nominal operating point."""
    gains = provisional_gains(result)
    T_s = gains[0].timing.control_period_s
    plant = Plant(grid_arrays(result.grid), T_s, PLANT_SUBSTEPS)
    arr = plant.grid
    base = plant.nominal_loads()
    point = operating_point(plant, gains, base)
    no_cpl = Loads(base.Y_S, base.I_A, np.zeros_like(base.P_W))
    pm = plant_model(plant, point.state, point.command_V, no_cpl)
    pm_t = plant_model(plant, point.state, point.command_V, base)
    n_x, L = plant.layout.size, arr.n_line
    local_gains, cons_gains = without_links(gains), without_links(gains, consensus=True)
    aw = anti_windup_rates(local_gains, point)
    laws = {
        k: running_law(g, point, n_x)
        for k, g in (("local", local_gains), ("cons", cons_gains), ("full", gains))
    }

    def model(p: PlantModel, key: str) -> LoopModel:
        return loop_model(p, laws[key], aw, T_s, L)

    local, cons = model(pm, "local"), model(pm, "cons")
    N = arr.n_dg
    iI = local.index("I_t")
    rated = np.array([g.operating_point.rated_current_A for g in gains])
    M = (cons.K - local.K)[:, iI] * rated[None, :]
    return Running(
        result,
        plant,
        gains,
        arr.incidence,
        rated,
        np.array([g.operating_point.V_ref_V for g in gains]),
        local,
        model(pm_t, "local"),
        model(pm, "full"),
        model(pm_t, "full"),
        line_inputs(pm, arr.incidence),
        M if N else np.zeros((0, 0)),
        point,
        _step_residual(plant, point, no_cpl, pm),
        _cpl_residual(plant, point, pm_t, pm),
    )


def _rel(diff: FloatArray, ref: FloatArray) -> float:
    return float(np.max(np.abs(diff), initial=0.0) / max(np.max(np.abs(ref), initial=0.0), 1e-300))


def _step_residual(plant: Plant, point, loads: Loads, pm: PlantModel) -> float:
    """exp([[A, B]] T_s) of the vector field against the plant step's Jacobian (CPL removed)."""
    pj = plant_jacobian(plant, point.state, point.command_V, loads)
    n, N = pm.A.shape[0], pm.B_u.shape[1]
    blk = np.zeros((n + 2 * N, n + 2 * N))
    blk[:n, :n], blk[:n, n : n + N], blk[:n, n + N :] = pm.A, pm.B_u, pm.B_w
    E = expm(blk * plant.period_s)
    return max(_rel(pj.Phi - E[:n, :n], E[:n, :n]), _rel(pj.Gamma_u - E[:n, n : n + N], E[:n, n : n + N]))


CPL_TOLERANCE = 1e-4
"""Largest relative difference of :func:`_cpl_residual`: the vector field's central differences
linearise P/V to (VECTOR_FIELD_STEP)² ≈ 1e-6 relative (1.0e-6 on the built-in grid and a
stiff 6-DG mesh); a CPL term of the wrong sign is 2 apart."""


CPL_SHARE_FLOOR = 1e-3
"""Smallest CPL share of the step (× its largest entry) :func:`_cpl_residual` divides by."""


def _cpl_residual(plant: Plant, point, pm_t: PlantModel, pm: PlantModel) -> float:
    """The plant step's transition with the CPLs against the exponential Euler step built
    from the vector field, CPL term included (relative): over each of the step's sub-steps
    of length h the CPL current is held at its start, so the step's Jacobian is
    (e^{A₀h} + Γ_h (A − A₀))^substeps, with A₀ = ``pm.A`` the vector field's Jacobian without
    CPLs, A = ``pm_t.A`` with them, and Γ_h = ∫₀ʰ e^{A₀s} ds. Checks that the CPL conductance
    the certificate linearises is the one the running plant integrates (sign and size)."""
    A, A0 = pm_t.A, pm.A
    n, h = A.shape[0], plant.period_s / plant.substeps
    blk = np.zeros((2 * n, 2 * n))
    blk[:n, :n], blk[:n, n:] = A0, np.eye(n)
    E = expm(blk * h)
    expected = np.linalg.matrix_power(E[:n, :n] + E[:n, n:] @ (A - A0), plant.substeps)
    step = plant_jacobian(plant, point.state, point.command_V, plant.nominal_loads()).Phi
    share = np.max(np.abs(expected - np.linalg.matrix_power(E[:n, :n], plant.substeps)), initial=0.0)
    # relative to the CPLs' share of the step, or to 10⁻³ of the step where that is smaller
    # (no or tiny CPLs: the differences' rounding is then all there is to see)
    return float(np.max(np.abs(step - expected)) / max(share, CPL_SHARE_FLOOR * np.max(np.abs(expected))))


def interconnection_residual(run: Running) -> float:
    """How far the running plant is from DGs and lines meeting only through the line ports:
    ι = −𝓑 I_l into each PCC, 𝓑ᵀ V across each line, no DG–DG coupling."""
    m, B = run.local, run.incidence
    iV, iI, iL = m.index("V"), m.index("I_t"), m.index("I_l")
    A = m.A
    C_inv = np.diag(m.B_w[iV, np.arange(m.N)])
    expect_V = -C_inv @ B
    expect_L = np.diag(run.B_l[iL, np.arange(m.L)]) @ B.T if m.L else np.zeros((0, m.N))
    dg = np.concatenate([iV, iI, m.index("v")])
    cross = A[np.ix_(dg, dg)].copy()
    for i in range(m.N):
        own = m.dg(i)
        cross[np.ix_(np.searchsorted(dg, own), np.searchsorted(dg, own))] = 0.0  # dg is sorted by kind
    return max(
        _rel(A[np.ix_(iV, iL)] - expect_V, expect_V) if m.L else 0.0,
        _rel(A[np.ix_(iL, iV)] - expect_L, expect_L) if m.L else 0.0,
        _rel(A[np.ix_(iI, iL)], A[np.ix_(iV, iL)]) if m.L else 0.0,
        _rel(cross, A[np.ix_(dg, dg)]),
    )


def scaled_max_eig(M: FloatArray) -> float:
    """λ_max of the symmetric part after a diagonal congruence to unit diagonal (its sign is
    that of λ_max(M), Sylvester; its size is relative to the entries)."""
    S = (M + M.T) / 2
    d = np.sqrt(np.abs(np.diag(S)))
    d[d == 0.0] = 1.0
    return float(np.linalg.eigvalsh(S / d[:, None] / d[None, :]).max())


def _sym(a: FloatArray, b: FloatArray) -> FloatArray:
    """The symmetric matrix of the bilinear form (a ζ)ᵀ(b ζ), rows a and b."""
    X = np.atleast_2d(a).T @ np.atleast_2d(b)
    return (X + X.T) / 2


# ----------------------------------------------------------------------------- the local DGs


@dataclass(frozen=True)
class DGModel:
    """One DG with its local controller, from the running loop: x = [Ṽ, Ĩ_t, ṽ]."""

    A: FloatArray
    """Closed local loop, impedance load only (the CPL enters as a conductance below)."""
    b_iota: FloatArray
    b_G: FloatArray
    b_phi: FloatArray
    K: FloatArray
    C_y: FloatArray
    """[Ṽ; Ĩ_t / P_n]."""

    def at(self, slope_S: float) -> FloatArray:
        """A with the CPL as a negative conductance of ``slope_S`` [S] at the PCC."""
        out = self.A.copy()
        out[:, 0] += slope_S * self.b_iota
        return out


def dg_model(run: Running, i: int) -> DGModel:
    m = run.local
    ix = m.dg(i)
    C_y = np.array([[1.0, 0.0, 0.0], [0.0, 1.0 / run.rated_A[i], 0.0]])
    return DGModel(m.A[np.ix_(ix, ix)], m.B_w[ix, i], m.B_u[ix, i], m.B_phi[ix, i], m.K[i, ix], C_y)


def cpl_sector(run: Running, envelope: bool) -> tuple[FloatArray, FloatArray]:
    """Secant bounds [S] of the extra current the loads inject relative to the nominal
    impedance load, on the grid's voltage band: the CPL alone, or every load of the
    certified envelope (impedance × z ≥ z_min, CPL × p ∈ [p_min, p_max])."""
    grid, arr = run.result.grid, run.plant.grid
    lo = arr.P_load_W / (run.V_ref_V * grid.voltage.max_V)
    hi = arr.P_load_W / (run.V_ref_V * grid.voltage.min_V)
    if not envelope:
        return lo, hi
    env = run.result.certified_envelope
    return env.power_min * lo, (1.0 - env.impedance_min) * arr.Y_load_S + env.power_max * hi


def local_form(dg: DGModel, design, slope_S: float, tau_per_s: float) -> FloatArray:
    """Ṡ − s(u, y) − 2τ φ(φ + θũ) as a matrix over ζ = [x, ι, (u_G), φ] (≺ 0 certifies)."""
    p = design.ports
    m = 3 + p + 1
    E = np.eye(m)
    Ex, Eu, Ephi = E[:3], E[3 : 3 + p], E[3 + p]
    Bp = np.column_stack([dg.b_iota, dg.b_G][:p])
    F = dg.at(slope_S) @ Ex + Bp @ Eu + np.outer(dg.b_phi, Ephi)
    Y = dg.C_y[:p] @ Ex
    form = 2 * _sym(Ex, design.P @ F)
    for k in range(p):
        form -= -design.nu[k] * _sym(Eu[k], Eu[k]) + _sym(Eu[k], Y[k]) - design.rho[k] * _sym(Y[k], Y[k])
    u_cmd = dg.K @ Ex + (Eu[1] if p == 2 else 0.0)
    return form - 2 * tau_per_s * _sym(Ephi, Ephi + design.theta * u_cmd)


def multiplier_time_scale_per_s(options) -> float:
    """ω_b [rad/s]: a local design's dead-zone multiplier τ is stated per unit of the time
    its LMI was scaled by (``LocalOptions.time_scale_per_s``, else the integral pole), so
    the dissipation inequality in seconds carries ω_b τ."""
    return options.integral_pole_per_s if options.time_scale_per_s is None else options.time_scale_per_s


def local_lmi(dg: DGModel, design, sector: tuple[float, float], tau_per_s: float) -> float:
    return max(scaled_max_eig(local_form(dg, design, s, tau_per_s)) for s in sector)


def dissipation_margin(
    run: Running, i: int, samples: int, rng: np.random.Generator, arbitrary: bool
) -> float:
    """Worst (s − Ṡ) / (|x|² + |u|²) over random samples (≥ 0 certifies): states with V in
    the band and the command in the regional dead-zone sector's region, the true CPL current
    and dead-zone (or arbitrary members of both sectors)."""
    design, dg = run.result.local[i], dg_model(run, i)
    op, grid = run.result.operating_point, run.result.grid
    V_e, P_W, rated = float(run.V_ref_V[i]), float(run.plant.grid.P_load_W[i]), float(run.rated_A[i])
    lo_h, hi_h = float(op.headroom_low_V[i]), float(op.headroom_high_V[i])
    Vt = rng.uniform(grid.voltage.min_V - V_e, grid.voltage.max_V - V_e, samples)
    It = rng.normal(0.0, rated, samples)
    region = max(lo_h, hi_h) / (1.0 - design.theta)
    vt = rng.normal(0.0, min(0.2, region / max(abs(float(dg.K[2])), 1e-12)), samples)
    iota = rng.normal(0.0, rated, samples)
    uG = rng.normal(0.0, 5.0, samples) if design.consensus_port else np.zeros(samples)
    x = np.vstack([Vt, It, vt])
    u_cmd = dg.K @ x + uG
    th = design.theta
    inside = ((1 - th) * u_cmd <= hi_h) & ((1 - th) * u_cmd >= -lo_h)
    x, iota, uG, u_cmd, Vt = x[:, inside], iota[inside], uG[inside], u_cmd[inside], Vt[inside]
    if Vt.size == 0:
        return float("-inf")  # no sample inside the certified region: nothing was checked
    if arbitrary:
        lo, hi = cpl_sector(run, envelope=False)
        injected = rng.uniform(lo[i], hi[i], Vt.size) * Vt
        phi = -th * u_cmd * rng.uniform(0.0, 1.0, Vt.size)  # any φ with φ(φ + θũ) ≤ 0
    else:
        injected = -(P_W / (V_e + Vt) - P_W / V_e)
        phi = np.clip(u_cmd, -lo_h, hi_h) - u_cmd
    xdot = dg.A @ x + np.outer(dg.b_iota, iota + injected) + np.outer(dg.b_G, uG) + np.outer(dg.b_phi, phi)
    Sdot = 2 * np.einsum("in,ij,jn->n", x, design.P, xdot)
    y = dg.C_y @ x
    supply = -design.nu[0] * iota**2 - design.nu[1] * uG**2 + iota * y[0] + uG * y[1]
    supply -= design.rho[0] * y[0] ** 2 + design.rho[1] * y[1] ** 2
    scale = np.sum(x**2, axis=0) + iota**2 + uG**2
    return float(np.min((supply - Sdot) / scale))


def dc_consistency(run: Running, i: int) -> float:
    """Smallest eigenvalue of the supply's form on the DC steady states (≥ 0 needed)."""
    design, dg = run.result.local[i], dg_model(run, i)
    n = design.ports
    worst = np.inf
    for s in (cpl_sector(run, False)[0][i], cpl_sector(run, False)[1][i]):
        Bu = np.column_stack([dg.b_iota, dg.b_G])[:, :n]
        G0 = -dg.C_y[:n] @ np.linalg.solve(dg.at(s), Bu)
        form = -np.diag(design.nu[:n]) + 0.5 * (G0 + G0.T) - G0.T @ np.diag(design.rho[:n]) @ G0
        worst = min(worst, float(np.linalg.eigvalsh(form).min()))
    return worst


def local_checks(run: Running, samples: int, rng: np.random.Generator) -> list[Check]:
    lo, hi = cpl_sector(run, envelope=False)
    w_b = multiplier_time_scale_per_s(run.result.local_options)
    out = []
    for i, (dg, d) in enumerate(zip(run.result.grid.dg, run.result.local, strict=True)):
        lam = local_lmi(dg_model(run, i), d, (lo[i], hi[i]), w_b * d.tau)
        out.append(check(f"{dg.name}: local LMI λ_max", lam, 0.0, "<"))
        out.append(check(f"{dg.name}: storage λ_min", float(np.linalg.eigvalsh(d.P).min()), 0.0, ">"))
        for arbitrary in (False, True):
            what = "arbitrary sector members" if arbitrary else "true CPL and dead-zone"
            margin = dissipation_margin(run, i, samples, rng, arbitrary)
            out.append(check(f"{dg.name}: sampled dissipation ({what})", margin, -1e-9, ">="))
        out.append(check(f"{dg.name}: DC consistency of the indices", dc_consistency(run, i), -1e-9, ">="))
    return out


# ----------------------------------------------------------------------------- lines and network


def line_checks(run: Running) -> list[Check]:
    """Ṡ − s̄ ≼ 0 over [Ĩ, ū] for each line, with the line's dynamics from the running plant."""
    m = run.local
    out = []
    for l, (ln, ind) in enumerate(zip(run.result.grid.line, run.result.lines, strict=True)):
        r = m.index("I_l")[l]
        a, b = m.A[r, r], run.B_l[r, l]
        P = ind.storage
        M = np.array([[2 * P * a + ind.rho_ohm, P * b - 0.5], [P * b - 0.5, ind.nu_S]])
        scale = max(np.max(np.abs([2 * P * a, ind.rho_ohm, P * b, ind.nu_S])), 0.5)
        lam = float(np.linalg.eigvalsh(M).max()) / scale
        out.append(check(f"line {l + 1} ({ln.name}): line LMI λ_max", lam, LOSSLESS_TOLERANCE, "<="))
        out.append(check(f"line {l + 1} ({ln.name}): storage P", float(P), 0.0, ">"))
    return out


def network_form(run: Running) -> FloatArray:
    """Σ p s + Σ p̄ s̄ + zᵀz − γ²|w|² over v = [Ṽ, (y_s), Ĩ, w_v, w̄] with ι = −𝓑 Ĩ + w_v,
    ū = 𝓑ᵀ Ṽ + w̄ and u_G = M y_s (≺ 0 certifies). y_s is kept when a supply has a y_s term
    or the consensus channel is in use."""
    res, B = run.result, run.incidence
    N, L = B.shape
    g, opts = res.global_design, res.global_options
    channel = bool(np.any(run.consensus_M != 0.0))
    pays = channel or any(d.rho[1] != 0.0 for d in res.local)
    sizes = (N, N if pays else 0, L, N, L)
    S_V, S_s, S_I, S_wv, S_wl = np.split(np.eye(sum(sizes)), np.cumsum(sizes)[:-1])
    iota, ubar = -B @ S_I + S_wv, B.T @ S_V + S_wl
    form = np.zeros((sum(sizes),) * 2)
    for i, d in enumerate(res.local):
        s = -d.nu[0] * _sym(iota[i], iota[i]) + _sym(iota[i], S_V[i]) - d.rho[0] * _sym(S_V[i], S_V[i])
        if pays:
            uG = run.consensus_M[i] @ S_s
            s += -d.nu[1] * _sym(uG, uG) + _sym(uG, S_s[i]) - d.rho[1] * _sym(S_s[i], S_s[i])
        form += g.p[i] * s
    for l, ind in enumerate(res.lines):
        s = -ind.nu_S * _sym(ubar[l], ubar[l]) + _sym(ubar[l], S_I[l]) - ind.rho_ohm * _sym(S_I[l], S_I[l])
        form += g.p_bar[l] * s
    form += opts.weight_voltage**2 * S_V.T @ S_V
    if opts.consensus:
        centre = (np.eye(N) - np.ones((N, N)) / N) @ S_s
        form += opts.weight_sharing**2 * centre.T @ centre
    S_w = np.vstack([S_wv, S_wl])
    return form - g.gamma**2 * S_w.T @ S_w


def network_checks(run: Running) -> list[Check]:
    """The compositional network inequality, or the whole-network storage the designer fell back to."""
    whole = run.result.global_design.whole_network
    if whole is None:
        # Σ p_i S_i + Σ p̄_l S̄_l is a storage (positive definite) only with every weight positive.
        g = run.result.global_design
        return [
            check("network LMI λ_max", scaled_max_eig(network_form(run)), 0.0, "<"),
            check("network weights min(p, p̄)", float(np.min(np.concatenate([g.p, g.p_bar]))), 0.0, ">"),
        ]
    model = storage_model(run, whole, layer=run.result.secondary is not None)
    return [
        check("whole-network LMI λ_max (compositional LMI infeasible)", storage_lmi(model, whole), 0.0, "<"),
        check("whole-network storage λ_min", float(np.linalg.eigvalsh(whole.P).min()), 0.0, ">"),
    ]


# ----------------------------------------------------------------------------- storage inequalities


@dataclass(frozen=True)
class StorageModel:
    """The running loop in the coordinates of a design's storage: ẋ = A x + B_q q + B_φ φ +
    B_w w, ũ = K x, z = C_z x; q the extra current the loads inject (sector [lo, hi] Ṽ)."""

    A: FloatArray
    B_q: FloatArray
    B_phi: FloatArray
    B_w: FloatArray
    K: FloatArray
    C_V: FloatArray
    C_z: FloatArray
    lo: FloatArray
    hi: FloatArray
    basis: FloatArray
    """x_running = basis @ x (the storage's physical states in the running loop's order)."""
    invariance: float
    """Relative residual of the running loop leaving the basis's span (Σ ξ not kept)."""
    A_tangent: FloatArray
    """A with the CPL at its tangent at the nominal point (the performance filter included)."""


def storage_basis(m: LoopModel, design, layer: bool) -> FloatArray:
    """Π: the storage's physical states (designer's layout, scaled by its ``state_scale``,
    η with ξ = U η when ``layer``) in the running loop's state order."""
    lay, t = design.network.layout, np.asarray(design.state_scale)
    N = m.N
    size = lay.size + (N - 1 if layer else 0)
    Pi = np.zeros((m.A.shape[0], size))
    for name, cols in (("V", lay.V), ("I_t", lay.I_t), ("I_l", lay.I_l), ("v", lay.v)):
        Pi[m.index(name), cols] = t[cols]
    if layer:
        eta = lay.size + np.arange(N - 1)
        Pi[np.ix_(m.index("xi"), eta)] = design.network.U * t[eta][None, :]
    return Pi


def storage_model(run: Running, design, layer: bool) -> StorageModel:
    """The running loop (with the layer's links or without) in ``design``'s coordinates,
    with the layer's performance filter f' = ω_f (q_s (y − ȳ) − f) and z = [q_V Ṽ, f]."""
    m, mt = (run.full, run.full_tangent) if layer else (run.local, run.local_tangent)
    Pi = storage_basis(m, design, layer)
    Pinv = np.linalg.pinv(Pi)
    A, At = Pinv @ m.A @ Pi, Pinv @ mt.A @ Pi
    invariance = _rel(m.A @ Pi - Pi @ A, m.A @ Pi)
    N = m.N
    C_V = Pi[m.index("V")]
    B_w = Pinv @ np.hstack([m.B_w, np.vstack([run.B_l, np.zeros((2 * N, m.L))])])
    B_q, B_phi, K = Pinv @ m.B_w, Pinv @ m.B_phi, m.K @ Pi
    perf = design.performance
    weight = perf.weight_voltage if layer else run.result.global_options.weight_voltage
    lo, hi = cpl_sector(run, envelope=layer)
    if layer:
        C_y = Pi[m.index("I_t")] / run.rated_A[:, None]
        centre = np.eye(N) - np.ones((N, N)) / N
        w_f = perf.filter_per_s
        row = np.hstack([w_f * perf.weight_sharing_V_per_pu * centre @ C_y, -w_f * np.eye(N)])

        def grow(X: FloatArray) -> FloatArray:
            return np.vstack([np.hstack([X, np.zeros((X.shape[0], N))]), row])

        A, At = grow(A), grow(At)
        pad = np.zeros((N, N))
        B_q, B_phi, B_w = (np.vstack([X, np.zeros((N, X.shape[1]))]) for X in (B_q, B_phi, B_w))
        K, C_V = np.hstack([K, pad]), np.hstack([C_V, pad])
        C_z = np.vstack([weight * C_V, np.hstack([np.zeros((N, Pi.shape[1])), np.eye(N)])])
    else:
        C_z = weight * C_V
    return StorageModel(A, B_q, B_phi, B_w, K, C_V, C_z, lo, hi, Pi, invariance, At)


def storage_form(m: StorageModel, P: FloatArray, lam, tau, gamma_sq: float, theta: float) -> FloatArray:
    """V̇ + zᵀz − γ²|w|² + Σ λ_i σ_i + Σ 2τ_i ζ_i over ζ = [x, q, φ, w] (≺ 0 certifies), with
    σ_i = −(q_i − lo_i Ṽ_i)(q_i − hi_i Ṽ_i) and ζ_i = −φ_i(φ_i + θ ũ_i)."""
    n, N, k = m.A.shape[0], m.B_q.shape[1], m.B_w.shape[1]
    E = np.eye(n + 2 * N + k)
    Ex, Eq, Ephi, Ew = E[:n], E[n : n + N], E[n + N : n + 2 * N], E[n + 2 * N :]
    F = m.A @ Ex + m.B_q @ Eq + m.B_phi @ Ephi + m.B_w @ Ew
    Z = m.C_z @ Ex
    form = 2 * _sym(Ex, P @ F) + Z.T @ Z - gamma_sq * Ew.T @ Ew
    V, U = m.C_V @ Ex, m.K @ Ex
    for i in range(N):
        form -= lam[i] * _sym(Eq[i] - m.lo[i] * V[i], Eq[i] - m.hi[i] * V[i])
        form -= 2 * tau[i] * _sym(Ephi[i], Ephi[i] + theta * U[i])
    return form


def storage_lmi(m: StorageModel, design) -> float:
    return scaled_max_eig(storage_form(m, design.P, design.lam, design.tau, design.gamma**2, design.theta))


def sharing_dissipation_margin(
    run: Running, m: StorageModel, samples: int, rng: np.random.Generator
) -> float:
    """min over samples of −(V̇ + zᵀz − γ²|w|²) / |ζ|² from the running loop with loads of
    the envelope (impedance × z, CPL × p) and the true dead-zone, inside the certified region."""
    sec, res = run.result.secondary, run.result
    op, grid, env = res.operating_point, res.grid, res.certified_envelope
    arr = run.plant.grid
    V_e, lo_h, hi_h = run.V_ref_V, op.headroom_low_V, op.headroom_high_V
    region = np.minimum(lo_h, hi_h) / (1.0 - sec.theta)
    worst, batch, checked = np.inf, 10_000, 0
    n, k = m.A.shape[0], m.B_w.shape[1]
    # Smaller draws when none lands inside the region (many DGs: every voltage must be in
    # its band at once); a check with no sample inside has checked nothing and fails.
    rounds = [scale for scale in (3.0, 1.0, 0.3, 0.1, 0.03) for _ in range(max(1, samples // batch))]
    for r, scale in enumerate(rounds):
        if checked and r % max(1, samples // batch) == 0:
            break
        x = rng.standard_normal((batch, n)) * rng.uniform(0.0, scale, (batch, 1))
        w = rng.standard_normal((batch, k)) * rng.uniform(0.0, scale, (batch, 1))
        dV, u = x @ m.C_V.T, x @ m.K.T
        inside = np.all(
            (V_e + dV >= grid.voltage.min_V) & (V_e + dV <= grid.voltage.max_V) & (np.abs(u) <= region),
            axis=1,
        )
        x, w, dV, u = x[inside], w[inside], dV[inside], u[inside]
        checked += x.shape[0]
        if x.shape[0] == 0:
            continue
        p = rng.uniform(env.power_min, env.power_max, dV.shape) * arr.P_load_W
        z_drop = (1.0 - rng.uniform(env.impedance_min, 1.0, dV.shape)) * arr.Y_load_S
        q = -(p / (V_e + dV) - p / V_e) + z_drop * dV
        phi = np.clip(u, -lo_h, hi_h) - u
        dx = x @ m.A.T + q @ m.B_q.T + phi @ m.B_phi.T + w @ m.B_w.T
        Vdot = 2 * np.einsum("bi,ij,bj->b", x, sec.P, dx)
        total = Vdot + np.sum((x @ m.C_z.T) ** 2, axis=1) - sec.gamma**2 * np.sum(w**2, axis=1)
        size = np.sum(x**2, axis=1) + np.sum(w**2, axis=1) + np.sum(q**2, axis=1) + np.sum(phi**2, axis=1)
        worst = min(worst, float(np.min(-total / np.maximum(size, 1e-300))))
    return worst if checked else float("-inf")


# ----------------------------------------------------------------------------- linear figures


def hinf_norm(A: FloatArray, B: FloatArray, C: FloatArray, w_min: float = 1e-3, w_max: float = 1e5) -> float:
    """max_ω σ_max(C (jωI − A)⁻¹ B) by a log sweep refined around its peak, DC included
    (A Hurwitz)."""
    eye = np.eye(A.shape[0])

    def gain(w: float) -> float:
        return float(np.linalg.svd(C @ np.linalg.solve(1j * w * eye - A, B), compute_uv=False)[0])

    grid = np.logspace(np.log10(w_min), np.log10(w_max), 600)
    values = np.array([gain(w) for w in grid])
    k = int(np.argmax(values))
    best = max(float(values[k]), float(np.linalg.svd(C @ np.linalg.solve(-A, B), compute_uv=False)[0]))
    fine = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)], 400)
    return max(best, max(gain(w) for w in fine))


def zoh(A: FloatArray, B: FloatArray, T: float) -> tuple[FloatArray, FloatArray]:
    n, m = B.shape
    E = expm(np.block([[A, B], [np.zeros((m, n + m))]]) * T)
    return E[:n, :n], E[:n, n:]


def local_sampled_radius(run: Running, T: float) -> float:
    """Spectral radius of the local loops as the nodes run them at period T: the plant
    (vector field, CPL at its tangent) under ZOH, the integrators by forward Euler, the
    command applied one tick late; z = [x_p, v, u_pending]."""
    m = run.local_tangent
    N, n_p = m.N, 2 * m.N + m.L
    keep = np.arange(n_p + N)  # plant and v (ξ stays at rest without links)
    K = m.K[:, keep]
    A_open = m.A[:n_p, keep] - m.B_u[:n_p] @ K
    Ad, Bd = zoh(A_open[:, :n_p], m.B_u[:n_p], T)
    v_rows = m.A[m.index("v")][:, keep]
    top = np.hstack([Ad, np.zeros((n_p, N)), Bd])
    mid = np.hstack([T * v_rows[:, :n_p], np.eye(N) + T * v_rows[:, n_p:], np.zeros((N, N))])
    return float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, mid, np.hstack([K, np.zeros((N, N))])])))))


def step_radius(run: Running) -> float:
    """The same at T_s from the plant step's own Jacobian and the law's rows as they are."""
    m, plant = run.local, run.plant
    pj = plant_jacobian(plant, run.point.state, run.point.command_V, plant.nominal_loads())
    N, n_p = m.N, 2 * m.N + m.L
    T = plant.period_s
    K = m.K[:, : n_p + N]
    v_rows = m.A[m.index("v")][:, : n_p + N]
    top = np.hstack([pj.Phi, np.zeros((n_p, N)), pj.Gamma_u])
    mid = np.hstack([T * v_rows[:, :n_p], np.eye(N) + T * v_rows[:, n_p:], np.zeros((N, N))])
    return float(np.max(np.abs(np.linalg.eigvals(np.vstack([top, mid, np.hstack([K, np.zeros((N, N))])])))))


def largest_stable_period(run: Running, upper_s: float = 0.05) -> float:
    """Largest control period [s] with a stable local sampled loop (bisection)."""
    lo, hi = 1e-6, upper_s
    if local_sampled_radius(run, hi) < 1.0:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if local_sampled_radius(run, mid) < 1.0 else (lo, mid)
    return lo


def local_loop_checks(run: Running) -> tuple[list[Check], float, float]:
    """Hurwitz, H∞ and the sampled loop of the local loops (no layer); (checks, slowest, H∞)."""
    m = run.local_tangent
    keep = np.arange(3 * m.N + m.L)
    A = m.A[np.ix_(keep, keep)]
    slowest = float(np.max(np.linalg.eigvals(A).real))
    res = run.result
    gamma = res.global_design.gamma
    whole = res.global_design.whole_network
    if whole is not None and whole.links:
        gamma = np.inf
    B_w = np.hstack([m.B_w[keep], np.vstack([run.B_l, np.zeros((m.N, m.L))])])
    C_z = res.global_options.weight_voltage * np.eye(A.shape[0])[m.index("V")]
    peak = hinf_norm(A, B_w, C_z) if slowest < 0 else np.inf
    T_s = run.plant.period_s
    return (
        [
            check("linearised closed loop: max Re λ", slowest, 0.0, "<"),
            check("H∞ norm w → z vs certified γ", peak, gamma * (1 + 1e-6), "<="),
            check(f"sampled-data spectral radius at T_s = {T_s:g} s", step_radius(run), 1.0, "<"),
        ],
        slowest,
        peak,
    )


# ----------------------------------------------------------------------------- the sharing layer


def mesh_modes(run: Running, m: StorageModel) -> tuple[float, float, tuple[float, ...]]:
    """(slowest, slowest movable, mesh modes) of the continuous loop with the layer [1/s]."""
    n_phys = m.basis.shape[1]
    w, V = np.linalg.eig(m.A_tangent[:n_phys, :n_phys])
    lines = run.local.index("I_l")
    cycles = null_space(run.incidence) if run.incidence.shape[1] else np.zeros((0, 0))
    if cycles.size:
        full = m.basis @ V
        circ = cycles @ (cycles.T @ full[lines])
        frac = np.sum(np.abs(circ) ** 2, axis=0) / np.maximum(np.sum(np.abs(full) ** 2, axis=0), 1e-300)
    else:
        frac = np.zeros(w.size)
    mesh = frac > MESH_FRACTION
    rest = w[~mesh]
    movable = float(np.max(rest.real)) if rest.size else float("-inf")
    return float(np.max(w.real)), movable, tuple(sorted(float(x) for x in w[mesh].real))


def sector_end_decay(run: Running, slope_S: FloatArray) -> float:
    """log(spectral radius)/T_c of the lifted sampled loop (the oracle's) with every CPL
    replaced by a negative conductance ``slope_S`` [S]: the plant step at those loads."""
    plant, gains = run.plant, run.gains
    base = plant.nominal_loads()
    loads = Loads(base.Y_S - slope_S, base.I_A, np.zeros_like(base.P_W))
    n_c = gains[0].timing.consensus_ticks
    pt = run.point
    lay = plant.layout
    law = running_law(gains, pt, lay.size)
    M = lifted_loop(plant_jacobian(plant, pt.state, pt.command_V, loads), law, n_c)
    lines = slice(int(lay.I_l[0]), int(lay.I_l[-1]) + 1) if lay.I_l.size else slice(0, 0)
    cycles = null_space(run.incidence) if plant.grid.n_line else np.zeros((0, 0))
    fig = loop_figures(
        M, conserved(law, lay.size), cycles, lines, n_c * plant.period_s, Corner(1.0, 1.0), 0.0
    )
    return fig.decay_per_s


def sharing_checks(run: Running, samples: int, rng: np.random.Generator) -> tuple[list[Check], dict]:
    sec = run.result.secondary
    m = storage_model(run, sec, layer=True)
    slowest, movable, mesh = mesh_modes(run, m)
    peak = hinf_norm(m.A_tangent, m.B_w, m.C_z) if slowest < 0 else np.inf
    out = [
        check("sharing layer: network LMI λ_max", storage_lmi(m, sec), 0.0, "<"),
        check("sharing layer: storage λ_min", float(np.linalg.eigvalsh(sec.P).min()), 0.0, ">"),
        check(
            "sharing layer: the running law keeps Σ ξ (invariance residual)",
            m.invariance,
            STRUCTURE_TOLERANCE,
            "<=",
        ),
        check(
            "sharing layer: sampled dissipation (true CPL and dead-zone)",
            sharing_dissipation_margin(run, m, samples, rng),
            -1e-9,
            ">=",
        ),
        check("sharing layer: linearised loop max Re λ", slowest, 0.0, "<"),
        check("sharing layer: H∞ norm w → z vs its γ", peak, sec.gamma * (1 + 1e-6), "<="),
    ]
    for end, slope in zip(("light", "heavy"), cpl_sector(run, envelope=True), strict=True):
        out.append(
            check(
                f"sharing layer: sampled-data decay at the {end} end of the load envelope",
                sector_end_decay(run, slope),
                0.0,
                "<",
            )
        )
    figures = {
        "slowest_per_s": slowest,
        "slowest_controllable_pole_per_s": movable,
        "mesh_modes_per_s": mesh,
        "sharing_gamma": sec.gamma,
    }
    return out, figures


# ----------------------------------------------------------------------------- the certificate


def structure_checks(run: Running) -> list[Check]:
    found = [f"node {g.node_id}: {p}" for g in run.gains for p in problems(g)]
    return [
        check(
            "gain files: implausible values a node would refuse",
            len(found),
            0,
            "<=",
            ("(" + "; ".join(found) + ")") if found else "",
        ),
        check(
            "running plant: exact discretisation of its vector field vs its step, relative difference",
            run.step_residual,
            STRUCTURE_TOLERANCE,
            "<=",
        ),
        check(
            "running plant: its step with CPLs vs the exponential Euler step of its vector field, relative",
            run.cpl_residual,
            CPL_TOLERANCE,
            "<=",
        ),
        check(
            "running plant: DGs and lines meet only through the grid's line ports (relative residual)",
            interconnection_residual(run),
            STRUCTURE_TOLERANCE,
            "<=",
        ),
    ]


@single_blas_thread()
def certify(result, samples: int = 100_000, seed: int = 0) -> Certificate:
    """Run every check of the module docstring on a design result."""
    rng = np.random.default_rng(seed)
    run = build(result)
    checks = structure_checks(run) + local_checks(run, samples, rng) + line_checks(run) + network_checks(run)
    loop, slowest, peak = local_loop_checks(run)
    checks += loop
    worst = min(c.value for c in checks if "sampled dissipation" in c.name)
    extra: dict = {}
    if result.secondary is not None:
        sec_checks, extra = sharing_checks(run, samples, rng)
        checks += sec_checks
        slowest = float(extra.pop("slowest_per_s"))
    rep = oracle_report(result, result.designer_model)
    checks += report_checks(rep)
    if result.secondary is not None:
        extra["sharing_sampled_decay_per_s"] = rep.corners[0].movable_decay_per_s
    gamma = result.global_design.gamma
    whole = result.global_design.whole_network
    return Certificate(
        checks=tuple(checks),
        slowest_pole_per_s=slowest,
        hinf_norm=float(peak),
        gamma=np.inf if whole is not None and whole.links else gamma,
        largest_stable_period_s=largest_stable_period(run),
        worst_sampled_margin=worst,
        model_difference=rep.max_difference,
        **extra,
    )
