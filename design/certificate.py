"""The independent certificate: numpy/scipy checks that never take the solver's word.

A design is certified only when every check passes:

- every local LMI, assembled at the returned values over the ports the design certifies
  (ι → Ṽ, and u_G → y_s only with the consensus port), is negative definite (both CPL
  vertices), and every storage matrix is positive definite;
- every line LMI is positive semidefinite;
- the network LMI, assembled at the returned values, is positive definite; it sums every
  term of every DG's certified supply, so a −ρ_G y_s² credit with no consensus channel to
  pay it fails here (docs/theory.md §4.3.2);
- per DG, the dissipation inequality Ṡ ≤ s(u, y) holds on ≥ 10⁵ random samples with the
  *true* CPL current and the *true* dead-zone (inside the certified region), and on as
  many samples with arbitrary members of both sectors;
- the indices are consistent with the DC gain (at a steady state Ṡ = 0, so s ≥ 0);
- the linearised networked closed loop is Hurwitz, and its H∞ norm from w to z does not
  exceed the certified γ;
- the sampled-data loop (ZOH, one tick of delay) is stable at the control period;
- with an oracle (``certify(…, oracle=…)``, :mod:`dcmg.simulation.oracle`): the designer's
  model agrees with a numerical linearisation of the plant step and the node's law, and the
  sampled loop rebuilt from that linearisation is stable at every envelope corner;
- with the sharing layer: its network LMI is negative definite and its storage positive
  definite at the returned values; V̇ + zᵀz − γ²|w|² ≤ 0 on 10⁵ random samples with the
  true CPL secant and the true dead-zone inside the certified region (computed from the
  dynamics, not from the S-procedure form); the linearised loop with the layer is Hurwitz
  and its H∞ norm does not exceed the layer's γ; the sampled loop with the layer (one
  consensus period of delay) decays.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dcmg.contract.gainfile import Timing
from dcmg.design.designer_loop import DesignerLoop, designer_loop
from dcmg.design.extended import ExtendedNetwork, build_extended, classify_modes, sampled_decay_per_s
from dcmg.design.linear import build_linear_network, hinf_norm, largest_stable_period, sampled_spectral_radius
from dcmg.design.lines import line_lmi_matrix
from dcmg.design.local import (
    DGPlant,
    LocalDesign,
    dg_network,
    local_lmi_violation,
    output_matrix,
    plant_matrices,
)
from dcmg.design.network_lmi import global_lmi_matrix
from dcmg.design.pipeline import DesignResult
from dcmg.design.secondary import certificate_matrix, scaled
from dcmg.errors import CertificateError
from dcmg.physics.blocks import FloatArray, local_controllers


@dataclass(frozen=True)
class Check:
    """One check: ``value`` compared with ``threshold`` as ``relation`` says."""

    name: str
    passed: bool
    value: float
    threshold: float
    relation: str
    detail: str = ""


@dataclass(frozen=True)
class Certificate:
    checks: tuple[Check, ...]
    slowest_pole_per_s: float
    hinf_norm: float
    gamma: float
    largest_stable_period_s: float
    worst_sampled_margin: float
    slowest_controllable_pole_per_s: float = float("nan")
    """Slowest pole with the sharing layer, line-network mesh modes apart [1/s]."""
    mesh_modes_per_s: tuple[float, ...] = ()
    """Eigenvalues of the circulating line-current modes, which no node controller moves [1/s]."""
    sharing_gamma: float = float("nan")
    sharing_sampled_decay_per_s: float = float("nan")

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failures(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)


def _check(name: str, value: float, threshold: float, relation: str, detail: str = "") -> Check:
    ok = {"<": value < threshold, "<=": value <= threshold, ">": value > threshold, ">=": value >= threshold}[
        relation
    ]
    return Check(name, bool(ok), float(value), float(threshold), relation, detail)


def sampled_dissipation_margin(
    plant: DGPlant,
    design: LocalDesign,
    V_ref_V: float,
    P_load_W: float,
    headroom_low_V: float,
    headroom_high_V: float,
    samples: int,
    rng: np.random.Generator,
    arbitrary_sector_members: bool,
) -> float:
    """Worst relative margin (s − Ṡ) / (|x|² + |u|²) over random samples (≥ 0 certifies).

    States are drawn so that V stays in the CPL band and the command stays in the region
    where the regional dead-zone sector holds; ports are drawn at the scale of the DG.
    """
    v_lo, v_hi = plant.cpl.band_V
    Vt = rng.uniform(v_lo - V_ref_V, v_hi - V_ref_V, samples)
    It = rng.normal(0.0, plant.rated_current_A, samples)
    # the integrator's spread follows its gain, so fast loops (k_I ∝ ω_n³) still sample the region
    region = max(headroom_low_V, headroom_high_V) / (1.0 - design.theta)
    vt = rng.normal(0.0, min(0.2, region / max(abs(float(design.K[2])), 1e-12)), samples)
    iota = rng.normal(0.0, plant.rated_current_A, samples)
    # no consensus port: u_G = 0 (the supply the design claims is s_V(ι, Ṽ) alone)
    uG = rng.normal(0.0, 5.0, samples) if design.consensus_port else np.zeros(samples)
    x = np.vstack([Vt, It, vt])
    u_cmd = design.K @ x + uG
    th = design.theta
    inside = ((1 - th) * u_cmd <= headroom_high_V) & ((1 - th) * u_cmd >= -headroom_low_V)
    x, iota, uG, u_cmd, Vt = x[:, inside], iota[inside], uG[inside], u_cmd[inside], Vt[inside]
    if arbitrary_sector_members:
        gamma = rng.uniform(plant.cpl.low_S, plant.cpl.high_S, Vt.size)
        cpl_extra = -gamma * Vt  # h = −γ Ṽ
        frac = rng.uniform(0.0, 1.0, Vt.size)
        phi = -th * u_cmd * frac  # any φ with φ(φ + θũ) ≤ 0
    else:
        cpl_extra = P_load_W / (V_ref_V + Vt) - P_load_W / V_ref_V
        sat = np.clip(u_cmd, -headroom_low_V, headroom_high_V)
        phi = sat - u_cmd
    net = dg_network(plant, 0.0)  # the CPL enters below as its true extra current
    B_phi = local_controllers(net, design.K[None, :], np.array([design.K_aw])).B_phi
    xdot = net.A @ x + net.B_i @ (iota - cpl_extra)[None, :] + net.B_u @ u_cmd[None, :] + B_phi @ phi[None, :]
    Sdot = 2 * np.einsum("in,ij,jn->n", x, design.P, xdot)
    y = output_matrix(plant) @ x
    u = np.vstack([iota, uG])
    supply = (
        -design.nu[0] * u[0] ** 2
        - design.nu[1] * u[1] ** 2
        + u[0] * y[0]
        + u[1] * y[1]
        - design.rho[0] * y[0] ** 2
        - design.rho[1] * y[1] ** 2
    )
    scale = np.sum(x**2, axis=0) + np.sum(u**2, axis=0)
    if scale.size == 0:
        return float("-inf")  # no sample inside the certified region: nothing was checked
    return float(np.min((supply - Sdot) / scale))


def dc_consistency(plant: DGPlant, design: LocalDesign) -> float:
    """Smallest eigenvalue of the supply's quadratic form on DC steady states (≥ 0 needed),
    over the ports the design certifies."""
    worst = np.inf
    n = design.ports
    for gamma in (plant.cpl.low_S, plant.cpl.high_S):
        A, b_iota, B = plant_matrices(plant, gamma)
        Acl = A + B @ design.K[None, :]
        Bu = np.hstack([b_iota, B])[:, :n]
        G0 = -output_matrix(plant)[:n] @ np.linalg.solve(Acl, Bu)
        X11 = -np.diag(design.nu[:n])
        X22 = -np.diag(design.rho[:n])
        form = X11 + 0.5 * (G0 + G0.T) + G0.T @ X22 @ G0
        worst = min(worst, float(np.linalg.eigvalsh(form).min()))
    return worst


Oracle = Callable[[DesignResult, DesignerLoop], tuple["Check", ...]]
"""An independent check of the designer's model against the code that runs."""


def certify(
    result: DesignResult, samples: int = 100_000, seed: int = 0, oracle: Oracle | None = None
) -> Certificate:
    """Run every check on a design result (see the module docstring); ``oracle`` adds the
    independent model check (design/ cannot import it: the caller passes it)."""
    rng = np.random.default_rng(seed)
    checks: list[Check] = []
    op = result.operating_point
    arr = result.arrays
    for k, (plant, d) in enumerate(zip(result.plants, result.local, strict=True)):
        checks.append(
            _check(
                f"{plant.name}: local LMI λ_max",
                local_lmi_violation(plant, d, result.local_options),
                0.0,
                "<",
            )
        )
        checks.append(_check(f"{plant.name}: storage λ_min", float(np.linalg.eigvalsh(d.P).min()), 0.0, ">"))
        for arbitrary in (False, True):
            margin = sampled_dissipation_margin(
                plant,
                d,
                float(op.V_ref_V[k]),
                float(arr.P_load_W[k]),
                float(op.headroom_low_V[k]),
                float(op.headroom_high_V[k]),
                samples,
                rng,
                arbitrary,
            )
            what = "arbitrary sector members" if arbitrary else "true CPL and dead-zone"
            checks.append(_check(f"{plant.name}: sampled dissipation ({what})", margin, -1e-9, ">="))
        checks.append(
            _check(f"{plant.name}: DC consistency of the indices", dc_consistency(plant, d), -1e-9, ">=")
        )
    for k, (ln, ind) in enumerate(zip(result.grid.line, result.lines, strict=True)):
        lam = float(np.linalg.eigvalsh(line_lmi_matrix(ln.R_ohm, ln.L_H, ind)).min())
        checks.append(_check(f"line {k + 1} ({ln.name}): line LMI λ_min", lam, -1e-12, ">="))
    checks += network_checks(result)

    net = linear_network(result)
    eig = np.linalg.eigvals(net.A)
    slowest = float(np.max(eig.real))
    checks.append(_check("linearised closed loop: max Re λ", slowest, 0.0, "<"))
    gamma = result.global_design.gamma
    whole = result.global_design.whole_network
    if whole is not None and whole.links:
        gamma = np.inf  # the layer's certificate bounds another output; its own H∞ check follows
    if slowest < 0:
        peak, _ = hinf_norm(net.A, net.B_w, result.global_options.weight_voltage * net.C_z)
    else:
        peak = np.inf
    checks.append(_check("H∞ norm w → z vs certified γ", peak, gamma * (1 + 1e-6), "<="))
    Ts = result.grid.design.control_period_s
    rho_d = sampled_spectral_radius(net, Ts)
    checks.append(_check(f"sampled-data spectral radius at T_s = {Ts:g} s", rho_d, 1.0, "<"))
    worst = min(c.value for c in checks if "sampled dissipation" in c.name)
    extra: dict[str, object] = {}
    if result.secondary is not None:
        sec_checks, extra = sharing_layer_checks(result, samples, rng)
        checks += sec_checks
        slowest = float(extra.pop("slowest_per_s"))  # the loop as deployed, with the layer
    if oracle is not None:
        checks += oracle(result, designer_loop(result))
    return Certificate(
        checks=tuple(checks),
        slowest_pole_per_s=slowest,
        hinf_norm=float(peak),
        gamma=gamma,
        largest_stable_period_s=largest_stable_period(net),
        worst_sampled_margin=worst,
        **extra,  # type: ignore[arg-type]
    )


def network_checks(result: DesignResult) -> list[Check]:
    """The compositional network LMI, or the whole-network certificate the designer fell back to."""
    whole = result.global_design.whole_network
    if whole is None:
        M = global_lmi_matrix(result.network, result.global_options, result.global_design)
        return [_check("network LMI λ_min", float(np.linalg.eigvalsh(M).min()), 0.0, ">")]
    M = certificate_matrix(whole)
    return [
        _check(
            "whole-network LMI λ_max (compositional LMI infeasible)",
            float(np.linalg.eigvalsh((M + M.T) / 2).max()),
            0.0,
            "<",
        ),
        _check("whole-network storage λ_min", float(np.linalg.eigvalsh(whole.P).min()), 0.0, ">"),
    ]


def sharing_layer_checks(result: DesignResult, samples: int, rng: np.random.Generator):
    """The checks of the sharing layer (see the module docstring) and its figures."""
    sec = result.secondary
    assert sec is not None
    phys = rebuilt_network(result)
    net, a = scaled(phys), sec.weights
    checks = []
    sec = dataclasses.replace(sec, network=net)  # everything below uses the rebuilt model
    M = certificate_matrix(sec)
    checks.append(
        _check("sharing layer: network LMI λ_max", float(np.linalg.eigvalsh((M + M.T) / 2).max()), 0.0, "<")
    )
    checks.append(_check("sharing layer: storage λ_min", float(np.linalg.eigvalsh(sec.P).min()), 0.0, ">"))
    checks.append(
        _check(
            "sharing layer: sampled dissipation (true CPL and dead-zone)",
            sharing_dissipation_margin(result, samples, rng),
            -1e-9,
            ">=",
        )
    )
    A = net.A_linear(a)
    slowest = float(np.max(np.linalg.eigvals(A).real))
    checks.append(_check("sharing layer: linearised loop max Re λ", slowest, 0.0, "<"))
    s = net.cpl_nominal_S
    A_full = net.A(a) + net.B_q @ np.diag(s) @ net.C_V
    peak = hinf_norm(A_full, net.B_w, net.C_z)[0] if slowest < 0 else np.inf
    checks.append(_check("sharing layer: H∞ norm w → z vs its γ", peak, sec.gamma * (1 + 1e-6), "<="))
    T_s, T_c = result.grid.design.control_period_s, result.grid.design.consensus_period_s
    n_c = Timing(control_period_s=T_s, consensus_period_s=T_c).consensus_ticks
    decay, decay_movable = sampled_decay_per_s(phys, a, sec.gains, T_s, n_c)
    checks.append(_check(f"sharing layer: sampled-data decay at T_c = {T_c:g} s", decay, 0.0, "<"))
    for end, slope in (("light", phys.cpl_low_S), ("heavy", phys.cpl_high_S)):
        at_end = dataclasses.replace(phys, cpl_nominal_S=slope)
        checks.append(
            _check(
                f"sharing layer: sampled-data decay at the {end} end of the load envelope",
                sampled_decay_per_s(at_end, a, sec.gains, T_s, n_c)[0],
                0.0,
                "<",
            )
        )
    modes = classify_modes(phys, phys.A_linear(a))
    extra = {
        "slowest_per_s": slowest,
        "slowest_controllable_pole_per_s": modes.slowest_controllable_per_s,
        "mesh_modes_per_s": modes.mesh_modes_per_s,
        "sharing_gamma": sec.gamma,
        "sharing_sampled_decay_per_s": decay_movable,
    }
    return checks, extra


def rebuilt_network(result: DesignResult) -> ExtendedNetwork:
    """The loop with the sharing layer, built again from the grid, the local designs and the
    layer's links and gains (not taken from the designer)."""
    sec, arr = result.secondary, result.arrays
    assert sec is not None
    return build_extended(
        result.plants,
        result.local,
        arr.incidence,
        arr.R_line_ohm,
        arr.L_line_H,
        sec.links,
        sec.gains,
        sec.performance,
    )


def sharing_dissipation_margin(result: DesignResult, samples: int, rng: np.random.Generator) -> float:
    """min over samples of −(V̇ + zᵀz − γ²|w|²) / |ζ|², from the dynamics of the scaled
    model with the true CPL secant and the true dead-zone, inside the certified region.
    Each sample draws its loads from the envelope: impedance loads z·Y, CPLs p·P."""
    sec = result.secondary
    assert sec is not None
    net, a = scaled(rebuilt_network(result)), sec.weights
    op, arr, grid = result.operating_point, result.arrays, result.grid
    A, Ku = net.A(a), net.Ku(a)
    theta = sec.theta
    env = result.certified_envelope
    V_e = op.V_ref_V
    lo_h, hi_h = op.headroom_low_V, op.headroom_high_V
    region = np.minimum(lo_h, hi_h) / (1.0 - theta)
    worst = np.inf
    batch = 10_000
    for _ in range(max(1, samples // batch)):
        x = rng.standard_normal((batch, net.n)) * rng.uniform(0.0, 3.0, (batch, 1))
        w = rng.standard_normal((batch, net.B_w.shape[1])) * rng.uniform(0.0, 3.0, (batch, 1))
        dV = x @ net.C_V.T
        u = x @ Ku.T
        inside = np.all(
            (V_e + dV >= grid.voltage.min_V) & (V_e + dV <= grid.voltage.max_V) & (np.abs(u) <= region),
            axis=1,
        )
        x, w, dV, u = x[inside], w[inside], dV[inside], u[inside]
        if x.shape[0] == 0:
            continue
        p = rng.uniform(env.power_min, env.power_max, dV.shape) * arr.P_load_W
        z_drop = (1.0 - rng.uniform(env.impedance_min, 1.0, dV.shape)) * arr.Y_load_S
        q = -(p / (V_e + dV) - p / V_e) + z_drop * dV  # extra current relative to the nominal Y
        phi = np.clip(u, -lo_h, hi_h) - u
        dx = x @ A.T + q @ net.B_q.T + phi @ net.B_phi.T + w @ net.B_w.T
        Vdot = 2 * np.einsum("bi,ij,bj->b", x, sec.P, dx)
        z = x @ net.C_z.T
        total = Vdot + np.sum(z**2, axis=1) - sec.gamma**2 * np.sum(w**2, axis=1)
        size = np.sum(x**2, axis=1) + np.sum(w**2, axis=1) + np.sum(q**2, axis=1) + np.sum(phi**2, axis=1)
        worst = min(worst, float(np.min(-total / np.maximum(size, 1e-300))))
    return worst


def linear_network(result: DesignResult):
    """The linearised networked closed loop of a design (CPL at its equilibrium slope)."""
    arr, op = result.arrays, result.operating_point
    conductance = arr.Y_load_S - arr.P_load_W / op.V_ref_V**2
    gains: FloatArray = np.vstack([d.K for d in result.local])
    return build_linear_network(
        arr.incidence, arr.R_t_ohm, arr.L_t_H, arr.C_t_F, conductance, arr.R_line_ohm, arr.L_line_H, gains
    )


def require(certificate: Certificate) -> None:
    """Raise :class:`CertificateError` listing every failed check."""
    if certificate.passed:
        return
    lines = [
        f"{c.name}: {c.value:.6g} not {c.relation} {c.threshold:.6g} {c.detail}".rstrip()
        for c in certificate.failures()
    ]
    raise CertificateError("the design failed its independent certificate:\n  - " + "\n  - ".join(lines))
