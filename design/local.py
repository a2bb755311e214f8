"""Local controller of one DG: gains by pole placement, dissipativity certified by an LMI.

The DG error subsystem (converter, controller, PCC capacitor and ZIP load) has state
x = [Ṽ, Ĩ_t, ṽ] (V, A, V·s) and is seen through *power-conjugate ports*:

    inputs  ι   = current injected into the PCC by the lines, −Σ_l 𝓑_il Ĩ_l     [A]
            u_G = distributed (consensus) part of the VSC command                [V]
    outputs Ṽ   = PCC voltage error                                              [V]
            y_s = Ĩ_t / P_n, per-unit converter current error                    [1]

    ẋ = A(γ) x + b_ι ι + B (ũ + φ),   ũ = K x + u_G,   ṽ̇ = Ṽ − K_aw φ,

with γ ∈ [a, b] the CPL's secant conductance on the voltage band (its two vertices are
enough: the LMI is affine in γ) and φ the VSC dead-zone around u_S.

The consensus port (u_G → y_s) is certified only with ``LocalOptions.consensus_port``, for
the network LMI's consensus channel. Without it (the default) u_G = 0 and the certified
supply is s_V(ι, Ṽ) alone: a y_s term in it would be a credit the network LMI cannot pay
(docs/theory.md §4.3.2).

Gains. K = [k_V, k_C, k_I] places the three poles of the unsaturated loop (ι = u_G = 0,
worst CPL slope b) at −ω_i and −ζω_n ± jω_n√(1−ζ²):

    L C s³ + (L g + C c) s² + (g c + a) s + b = 0,   a = 1 − k_V, c = R_t − k_C, b = −k_I,

g = Y_L − b_CPL. Such gains always satisfy k_I L_t ≤ (1 − k_V)(R_t − k_C), the condition
for the converter branch to be passive, so the DG port (ι → Ṽ) is passive too.
Gains are chosen first and certified afterwards: one Lyapunov matrix for both pole region
and dissipativity is too conservative for the network to compose (docs/theory.md §4.2).

Certificate. With K and K_aw fixed the storage xᵀPx, the per-channel IF-OFP indices
(ν, ρ) and the dead-zone multiplier enter linearly. The dead-zone is covered by the
*regional* sector φ(φ + θ ũ) ≤ 0, which holds while |(1 − θ) ũ| ≤ headroom of the VSC
command; θ = 1 is the global sector, for which no positive output index exists with
integral action (docs/theory.md §4.3), so the certificate is regional, like the CPL's.

Numerics (docs/theory.md §4.3.1). The saturated LMI is solved for its largest slack t
(LMI ≼ −t·diag(m)/ε at both vertices, m the per-row margins) with ρ_V held at its floor,
and a K_aw is accepted when t ≥ ε and the assembled matrix passes the eigenvalue check at
½·diag(m): the decision rests on an optimum value Clarabel reaches to 1e-8, not on whether
an "inaccurate" point of a degenerate problem happens to pass. The state rows' margin is
capped by what the supply pays at the DC steady state (:func:`dc_strictness_bound`). The LMI is scaled so that its rows are of one size at
every control period: time by ω_i, the dead-zone by the size of the gain row.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from dcmg.design.sectors import CplSector
from dcmg.errors import InfeasibleDesign
from dcmg.physics.blocks import FloatArray, Layout, Network, assemble

#: Solver statuses that may be used (always followed by the independent check).
ACCEPTED = ("optimal", "optimal_inaccurate")

NU_G = -10.0
"""Fixed input-feedforward index of the consensus port u_G [pu/V] (a large shortage), used
only with ``LocalOptions.consensus_port``. Left free, ν_G and ρ_G only add negative terms on
their own rows, so a slack-maximising solve drives them to whatever bound they are given,
along a flat face of optima that differs from machine to machine."""
RHO_G = -1e3
"""Fixed output-feedback index of the consensus output y_s [V/pu], used only with
``LocalOptions.consensus_port``: a supply credit |ρ_G| y_s² that the network LMI must pay
(it keeps the y_s rows then, docs/theory.md §4.3.2)."""
P_BOUNDS = (1e-6, 1e4)
"""Bounds on the eigenvalues of the scaled storage matrix (a normalisation; a floor of 1e-4,
used before, was active at 0.05 ms and halved the best ρ_V there, docs/theory.md §4.3.1)."""
SLACK_CAP = 1.0
"""Upper bound on the slack t (scaled units): keeps the slack problem bounded whatever the
data; the fixed line-port shortage caps it far below anyway (t ≤ 100 |ν_V| / ω_b)."""

#: Shares of ``rho_keep`` tried in turn: a stiff DG may hold half its best ρ_V only without
#: saturation (on the generated 32-DG grid a quarter of it certifies).
RHO_KEEP_LADDER = (1.0, 0.5, 0.25)

AW_HALVINGS = 11
"""Smallest anti-windup gain tried: K_aw,0 / 2^11."""
AW_DOUBLINGS = 4
"""Largest anti-windup gain tried after the halvings: K_aw,0 · 2^4. A slow control period
gives a slow integral pole ω_i, so a back-calculation gain K_aw,0 = ω_i / |k_I| that the
saturated loop needs faster."""


@dataclass(frozen=True)
class DGPlant:
    """What the local design needs to know about one DG (physical units)."""

    name: str
    R_t_ohm: float
    L_t_H: float
    C_t_F: float
    Y_load_S: float
    rated_current_A: float
    cpl: CplSector
    headroom_V: float
    """Smallest distance of u_S to a VSC limit [V]."""
    envelope: CplSector | None = None
    """Negative-conductance sector of the whole load envelope relative to ``Y_load_S``
    (:mod:`dcmg.design.envelope`); None: the nominal loads only."""
    envelope_corners_S: tuple[float, ...] = ()
    """The same at the envelope's inner corners (:func:`~dcmg.design.envelope.envelope_corners`),
    inside the sector: where the sharing layer's gain fit also checks the sampled loop."""

    @property
    def load_sector(self) -> CplSector:
        """The sector gains are placed for and the sharing layer is certified over."""
        return self.cpl if self.envelope is None else self.envelope


@dataclass(frozen=True)
class LocalOptions:
    """Options of the local design."""

    natural_frequency_per_s: float = 250.0
    """ω_n of the voltage/current pole pair [rad/s]."""
    damping: float = 0.7
    """ζ of that pair."""
    integral_pole_per_s: float = 50.0
    """ω_i, the real pole set by the integral action [rad/s]."""
    saturation_theta: float = 0.75
    """θ of the regional dead-zone sector: certified while |ũ| ≤ headroom / (1 − θ)."""
    nu_V_ohm: float = -2e-3
    """Fixed input-feedforward index of the line port (a tiny shortage) [Ω]."""
    rho_keep: float = 0.5
    """Share of the best output index ρ_V kept when the anti-windup gain is enlarged."""
    time_scale_per_s: float | None = None
    """ω_b used to scale the LMI [rad/s] (does not change the problem, only its conditioning);
    None: the integral pole ω_i, which balances the integrator row against the others at
    every control period (docs/theory.md §4.3.1)."""
    margin: float = 1e-5
    """Strictness ε of the LMIs (scaled units): the saturated LMI is accepted only with a
    certified slack t ≥ ε, and re-checked with ε/2 (:func:`local_lmi_violation`)."""
    solver: str = "CLARABEL"
    """cvxpy solver name; every result is re-checked numerically whatever the solver."""
    consensus_port: bool = False
    """Certify the consensus port u_G → y_s too (with the fixed indices :data:`NU_G`,
    :data:`RHO_G`), as the network LMI's consensus channel (``GlobalOptions.consensus``)
    needs. False (the default design, no channel): u_G = 0, and the DG is certified for the
    supply s_V(ι, Ṽ) alone, with no y_s term the network would have to pay (docs/theory.md
    §4.3.2)."""


@dataclass(frozen=True)
class LocalDesign:
    """Certified local controller of one DG (physical units)."""

    name: str
    K: FloatArray
    """[k_V (V/V), k_C (V/A), k_I (V/(V·s))]: ũ = k_V Ṽ + k_C Ĩ_t + k_I ṽ + u_G."""
    K_aw: float
    """Anti-windup gain of ṽ̇ = Ṽ − K_aw φ [1]."""
    P: FloatArray
    """Storage matrix in physical coordinates, S = xᵀ P x [J-like units]."""
    nu: FloatArray
    """[ν_V (Ω), ν_G (pu/V)]: input-feedforward indices (negative: shortage); ν_G = 0 without
    the consensus port."""
    rho: FloatArray
    """[ρ_V (S), ρ_G (V/pu)]: output-feedback indices; ρ_G = 0 without the consensus port (the
    supply has no y_s term)."""
    tau: float
    """S-procedure multiplier of the dead-zone sector, per unit of the LMI's time scale ω_b
    (:func:`time_scale_per_s`): the dissipation inequality in seconds carries ω_b τ."""
    theta: float
    """Regional sector parameter θ (see module docstring)."""
    command_region_V: float
    """The certificate holds while |ũ| ≤ this [V]."""
    poles_per_s: FloatArray
    """Eigenvalues of the unsaturated loop at the worst CPL slope [1/s]."""
    solve_time_s: float
    consensus_port: bool = False
    """Whether the certificate covers the consensus port u_G → y_s (else u_G = 0 and the
    supply is s_V(ι, Ṽ) alone)."""

    @property
    def ports(self) -> int:
        """Number of certified ports: 1 (ι → Ṽ) or 2 (and u_G → y_s)."""
        return 2 if self.consensus_port else 1


#: State order of the DG error subsystem, x = [Ṽ, Ĩ_t, ṽ].
LAYOUT = Layout.by_dg(1, 0)


def dg_network(dg: DGPlant, gamma_S: float) -> Network:
    """The DG block alone (no lines) with its integrator, the CPL at secant slope γ [S]."""
    return assemble(
        LAYOUT, [dg.C_t_F], [dg.L_t_H], [dg.R_t_ohm], [dg.Y_load_S - gamma_S], np.zeros((1, 0)), [], []
    )


def plant_matrices(dg: DGPlant, gamma_S: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A(γ), b_ι and B of the DG error subsystem in physical units."""
    net = dg_network(dg, gamma_S)
    return net.A, net.B_i, net.B_u


def output_matrix(dg: DGPlant) -> FloatArray:
    """C_y with y = [Ṽ, Ĩ_t / P_n] = C_y x."""
    return np.vstack([LAYOUT.picker(LAYOUT.V), LAYOUT.picker(LAYOUT.I_t) / dg.rated_current_A])


def port_count(options: LocalOptions) -> int:
    """Ports the local LMI certifies: ι → Ṽ, and u_G → y_s with ``options.consensus_port``."""
    return 2 if options.consensus_port else 1


def time_scale_per_s(options: LocalOptions) -> float:
    """ω_b of the scaled LMI [rad/s]: the option, else the integral pole ω_i."""
    return options.integral_pole_per_s if options.time_scale_per_s is None else options.time_scale_per_s


def _time_scaling(options: LocalOptions) -> FloatArray:
    """T: scaled state = T x, the integrator scaled by ω_b (see :func:`_lmi`)."""
    t = np.ones(LAYOUT.size)
    t[LAYOUT.v] = time_scale_per_s(options)
    return np.diag(t)


def place_gains(dg: DGPlant, options: LocalOptions) -> FloatArray:
    """K = [k_V, k_C, k_I] placing the unsaturated loop's poles (worst slope of the load
    sector: the envelope's when there is one).

    Raises
    ------
    InfeasibleDesign
        When the requested poles need k_C > R_t or k_V > 1 (a non-passive converter) —
        the load conductance is then too small for that bandwidth.
    """
    C, L, R = dg.C_t_F, dg.L_t_H, dg.R_t_ohm
    g = dg.Y_load_S - dg.load_sector.high_S
    wn, z, wi = options.natural_frequency_per_s, options.damping, options.integral_pole_per_s
    c = (L * C * (wi + 2 * z * wn) - L * g) / C
    a = L * C * (wn**2 + 2 * z * wi * wn) - g * c
    b = L * C * wi * wn**2
    if c <= 0 or a <= 0:
        raise InfeasibleDesign(
            f"{dg.name}: poles at ω_n = {wn:g} rad/s, ω_i = {wi:g} rad/s need R_t − k_C = {c:.4g} Ω and "
            f"1 − k_V = {a:.4g}; both must be positive"
        )
    return np.array([1.0 - a, R - c, -b])


def default_anti_windup(K: FloatArray, options: LocalOptions) -> float:
    """Back-calculation gain: the saturated integrator relaxes at ω_i (K_aw |k_I| = ω_i)."""
    return options.integral_pole_per_s / abs(K[2])


#: Scaling of the port rows in the LMI (ι in units of 10 A, u_G in volts): a congruence,
#: so it changes only the conditioning seen by the solver.
PORT_SCALE = np.array([10.0, 1.0])


def _lmi(
    dg: DGPlant,
    K: FloatArray,
    K_aw: float | cp.Parameter,
    gamma_S: float,
    options: LocalOptions,
    P,
    nu,
    rho,
    tau,
    lib,
    ports: int = 2,
):
    """The local dissipativity LMI (scaled), built with ``lib`` = cvxpy or numpy.

    Rows: scaled state (3), the ports (scaled by ``PORT_SCALE``): ι, and u_G when
    ``ports`` = 2, dead-zone (1), the dead-zone in units of s_φ = :func:`dead_zone_scale`
    (φ = s_φ φ̂). The quadratic form is Ṡ − s(u, y) + 2τ·(−φ (φ + θ ũ))  in scaled time;
    ``tau`` is τ̂ = s_φ² τ; ``nu`` and ``rho`` have one entry per port. With ``ports`` = 1
    there is no u_G (ũ = K x) and no y_s in the supply: s = s_V(ι, Ṽ).
    """
    d = _scaled_data(dg, K, gamma_S, options, ports)
    w, D, theta, s_phi = d.w_per_s, d.D, d.theta, d.s_phi
    e_v = LAYOUT.picker(LAYOUT.v).T
    diag = cp.diag if lib is cp else np.diag
    xx = P @ d.A + d.A.T @ P + d.Cy.T @ diag(rho) @ d.Cy / w
    xu = P @ d.Bu - 0.5 * d.Cy.T @ D / w
    uu = D @ diag(nu) @ D / w
    xphi = s_phi * (P @ d.Baw0 - K_aw * (P @ e_v)) - tau * theta * d.K.T / s_phi  # K_aw: maybe a Parameter
    uphi = -tau * theta * d.eG / s_phi
    phiphi = -2 * tau * np.ones((1, 1))
    if lib is cp:
        phiphi = cp.reshape(-2 * tau, (1, 1), order="C")
        return cp.bmat([[xx, xu, xphi], [xu.T, uu, uphi], [xphi.T, uphi.T, phiphi]])
    return np.block([[xx, xu, xphi], [xu.T, uu, uphi], [xphi.T, uphi.T, phiphi]])


@dataclass(frozen=True)
class _ScaledData:
    """The data of the local LMI in scaled state and scaled time, at one CPL conductance:
    closed-loop state matrix ``A`` = T(A + B K)T⁻¹/w, port inputs ``Bu`` (scaled by
    ``PORT_SCALE``), the dead-zone's input ``Baw0`` = T B/w (through the converter),
    the outputs ``Cy`` and the gain row ``K`` in scaled state, the port scaling ``D``,
    ``eG`` (the u_G port's pick), the dead-zone scale ``s_phi`` [V] and sector ``theta``,
    and the time scale ``w_per_s`` [1/s]."""

    A: FloatArray
    Bu: FloatArray
    Baw0: FloatArray
    Cy: FloatArray
    K: FloatArray
    D: FloatArray
    eG: FloatArray
    s_phi: float
    theta: float
    w_per_s: float


def _scaled_data(
    dg: DGPlant, K: FloatArray, gamma_S: float, options: LocalOptions, ports: int
) -> _ScaledData:
    """The scaled LMI data of one DG with gains ``K`` at CPL conductance ``gamma_S`` [S]."""
    w = time_scale_per_s(options)
    T = _time_scaling(options)
    Ti = np.linalg.inv(T)
    D = np.diag(PORT_SCALE[:ports])
    A, b_iota, B = plant_matrices(dg, gamma_S)
    return _ScaledData(
        A=T @ (A + B @ K[None, :]) @ Ti / w,
        Bu=T @ np.hstack([b_iota, B][:ports]) / w @ D,
        Baw0=T @ B / w,
        Cy=output_matrix(dg)[:ports] @ Ti,
        K=K[None, :] @ Ti,
        D=D,
        eG=D @ np.array([[0.0], [1.0]])[:ports],
        s_phi=dead_zone_scale(K, options),
        theta=options.saturation_theta,
        w_per_s=w,
    )


def dead_zone_scale(K: FloatArray, options: LocalOptions) -> float:
    """s_φ = ‖K T⁻¹‖ [V per unit of scaled state]: the dead-zone row of the LMI in units of the
    command's own size. Unscaled, that row is τθK while its diagonal is −2τ; with the gains of a
    fast loop (|k_I| ≈ 6.6e5 V/(V·s) at 0.05 ms) τ must shrink to ~1e-7 and with it the whole
    row (docs/theory.md §4.3.1). A congruence: the certified set does not change."""
    return float(np.linalg.norm(K @ np.linalg.inv(_time_scaling(options))))


def _certify(
    dg: DGPlant,
    K: FloatArray,
    K_aw: float | cp.Parameter,
    options: LocalOptions,
    rho_V_min: float | cp.Parameter | None,
    saturation: bool = True,
    slack: cp.Variable | None = None,
):
    """Constraints of the local LMI for fixed gains, and its variables (P scaled, ρ_V, τ).

    ``slack``: a variable t with LMI ≼ −t·diag(m)/ε at both vertices, m = :func:`_margins`
    (the saturated search: t ≥ ε is LMI ≼ −diag(m)); None: LMI ≼ −diag(m)."""
    P = cp.Variable((3, 3), symmetric=True, name="P")
    rho_V = cp.Variable(name="rho_V")
    tau = cp.Variable(name="tau")
    lo, hi = P_BOUNDS
    cons = [P >> lo * np.eye(3), P << hi * np.eye(3), tau >= 0, tau <= 1e4, rho_V >= -1e3, rho_V <= 1e3]
    if rho_V_min is not None:
        cons.append(rho_V >= rho_V_min)
    if slack is not None:
        cons.append(slack <= SLACK_CAP)
    ports = port_count(options)
    nu, rho_fixed = _port_indices(options)
    rho = cp.hstack([rho_V, *rho_fixed[1:]])
    margins = _margins(dg, K, options, nu, rho_fixed)
    for gamma in (dg.cpl.low_S, dg.cpl.high_S):
        lmi = _lmi(
            dg,
            K,
            K_aw if saturation else 0.0,
            gamma,
            options,
            P,
            nu,
            rho,
            tau if saturation else 0.0,
            cp,
            ports,
        )
        if not saturation:
            lmi = lmi[: 3 + ports, : 3 + ports]
        m = margins[: lmi.shape[0]]
        strict = -np.diag(m) if slack is None else -slack * np.diag(m / options.margin)
        cons.append((lmi + lmi.T) / 2 << strict)
    return cons, P, rho_V, tau


def _port_indices(options: LocalOptions) -> tuple[FloatArray, FloatArray]:
    """(ν, ρ) of the certified ports, ρ_V = 0 as a placeholder: [ν_V], [0] without the
    consensus port, [ν_V, ν_G], [0, ρ_G] with it."""
    if options.consensus_port:
        return np.array([options.nu_V_ohm, NU_G]), np.array([0.0, RHO_G])
    return np.array([options.nu_V_ohm]), np.array([0.0])


STATE_MARGIN_SHARE = 0.25
"""Share of the DC strictness bound (:func:`dc_strictness_bound`) asked of the state rows."""


def dc_strictness_bound(dg: DGPlant, K: FloatArray, options: LocalOptions, nu, rho) -> float:
    """Largest uniform strictness t (scaled units) any storage can give the local LMI, set by
    the DC steady state of a constant line injection ι (docs/theory.md §4.3.2).

    There ẋ = 0, so Ṡ = 0 for every storage, while the state is x_ss = −A_cl⁻¹ b_ι ι ≠ 0
    (the integrator holds the command that drives Ĩ_t = −ι) and Ṽ = 0 (integral action): the
    form equals −s(ι, y_ss) = −(|ν_V| ι² − ρ_G y_s²) − … . LMI ≼ −t·I therefore needs
    t ≤ s_dc / |v_ss|², v_ss = [T x_ss, ι/10 A, 0, …] in the LMI's scaled units. Without the
    consensus port's credit −ρ_G y_s² (|ρ_G| ≈ 3.6 Ω·P_n² on the default grid) this is a few
    1e-6 on the default grid, below ε; the state rows are therefore asked for a share of it.
    ``nu``, ``rho``: the port indices (ρ_V unused: Ṽ_ss = 0 up to rounding, and its term is
    kept exactly below)."""
    w = time_scale_per_s(options)
    T = _time_scaling(options)
    ports = len(nu)
    worst = np.inf
    for gamma in (dg.cpl.low_S, dg.cpl.high_S):
        A, b_iota, B = plant_matrices(dg, gamma)
        x_ss = -np.linalg.solve(A + B @ K[None, :], b_iota)[:, 0] * PORT_SCALE[0]  # per scaled ι
        y_ss = output_matrix(dg)[:ports] @ x_ss
        u = np.zeros(ports)
        u[0] = PORT_SCALE[0]
        supply = float(u @ y_ss - u @ (np.asarray(nu) * u) - y_ss @ (np.asarray(rho) * y_ss))
        worst = min(worst, supply / w / (float(np.sum((T @ x_ss) ** 2)) + 1.0))
    return max(worst, 0.0)


def _margins(dg: DGPlant, K: FloatArray, options: LocalOptions, nu, rho) -> FloatArray:
    """Strictness margins per row (state, ports, dead-zone): ε on the dead-zone row, a tenth of
    the fixed line-port shortage (at most ε) on the port rows (strictness must not fight the
    shortage itself), and on the state rows ε or :data:`STATE_MARGIN_SHARE` of
    :func:`dc_strictness_bound`, whichever is smaller (strictness must not ask more of the
    states than the supply pays at DC)."""
    eps = options.margin
    ports = len(nu)
    port = 0.1 * abs(options.nu_V_ohm) * PORT_SCALE[0] ** 2 / time_scale_per_s(options)
    state = min(eps, STATE_MARGIN_SHARE * dc_strictness_bound(dg, K, options, nu, rho))
    m = np.full(3 + ports + 1, eps)
    m[:3] = state
    m[3 : 3 + ports] = min(eps, port)
    return m


def design_margins(dg: DGPlant, design: LocalDesign, options: LocalOptions) -> FloatArray:
    """The margins of :func:`_margins` for a design's own ports and indices."""
    ports = design.ports
    return _margins(dg, design.K, options, design.nu[:ports], design.rho[:ports])


def local_lmi_matrix(dg: DGPlant, design: LocalDesign, gamma_S: float, options: LocalOptions) -> FloatArray:
    """The assembled local LMI at the design's values (numpy), for the independent check:
    over the ports the design certifies (:attr:`LocalDesign.ports`), with its own indices.

    A certified design has ``max eig(M + diag(design_margins)/2) < 0``.
    """
    Ti = np.linalg.inv(_time_scaling(options))
    P_s = Ti.T @ design.P @ Ti
    tau_s = design.tau * dead_zone_scale(design.K, options) ** 2
    ports = design.ports
    return _lmi(
        dg,
        design.K,
        design.K_aw,
        gamma_S,
        options,
        P_s,
        design.nu[:ports],
        design.rho[:ports],
        tau_s,
        np,
        ports,
    )


def local_lmi_violation(dg: DGPlant, design: LocalDesign, options: LocalOptions) -> float:
    """max over both CPL vertices of λ_max(M + ½·diag(margins)); negative means certified."""
    half = 0.5 * np.diag(design_margins(dg, design, options))
    return max(
        float(np.linalg.eigvalsh(local_lmi_matrix(dg, design, g, options) + half).max())
        for g in (dg.cpl.low_S, dg.cpl.high_S)
    )


def _vertex_data(dg: DGPlant, K: FloatArray, gamma_S: float, options: LocalOptions, ports: int) -> dict:
    """The numbers of :func:`_lmi` at one CPL vertex, in the form the compiled problems of
    :class:`LocalProblems` take them: every product of data with a variable of ``_lmi`` is
    one array here (the dead-zone scale s_φ folded in), so the problem stays affine in its
    parameters (cvxpy's DPP) and is canonicalised once for every DG."""
    d = _scaled_data(dg, K, gamma_S, options, ports)
    w, D, theta, s_phi = d.w_per_s, d.D, d.theta, d.s_phi
    nu, rho_fixed = _port_indices(options)
    return {
        "A": d.A,
        "rho_V": d.Cy[:1].T @ d.Cy[:1] / w,  # times ρ_V
        "rho_fixed": d.Cy[1:].T @ np.diag(rho_fixed[1:]) @ d.Cy[1:] / w,
        "Bu": d.Bu,
        "xu": 0.5 * d.Cy.T @ D / w,
        "uu": D @ np.diag(nu) @ D / w,
        "phi": s_phi * d.Baw0,  # s_φ B_aw0; the anti-windup term is s_φ K_aw P e_v
        "tau_x": theta * d.K.T / s_phi,  # times τ̂
        "tau_u": theta * d.eG / s_phi,
    }


class _CompiledLmi:
    """One form of the local LMI (unsaturated: state and port rows, maximise ρ_V; saturated:
    with the dead-zone row, maximise the slack t) as a cvxpy problem whose data are
    Parameters: canonicalised on its first solve, then only re-filled (:class:`LocalProblems`)."""

    def __init__(self, ports: int, saturated: bool) -> None:
        n = 3 + ports + (1 if saturated else 0)
        self.P = cp.Variable((3, 3), symmetric=True, name="P")
        self.rho_V = cp.Variable(name="rho_V")
        self.tau = cp.Variable(name="tau")
        self.slack = cp.Variable(name="slack") if saturated else None
        self.rho_min = cp.Parameter(name="rho_V_min") if saturated else None
        self.K_aw = cp.Parameter(nonneg=True, name="s_phi_K_aw")  # s_φ K_aw
        self.margins = cp.Parameter(n, nonneg=True, name="margins")
        shapes = {
            "A": (3, 3),
            "rho_V": (3, 3),
            "rho_fixed": (3, 3),
            "Bu": (3, ports),
            "xu": (3, ports),
            "uu": (ports, ports),
            "phi": (3, 1),
            "tau_x": (3, 1),
            "tau_u": (ports, 1),
        }
        self.data = [
            {k: cp.Parameter(shape, name=f"{k}{v}") for k, shape in shapes.items()} for v in range(2)
        ]
        lo, hi = P_BOUNDS
        P, tau = self.P, self.tau
        cons = [
            P >> lo * np.eye(3),
            P << hi * np.eye(3),
            tau >= 0,
            tau <= 1e4,
            self.rho_V >= -1e3,
            self.rho_V <= 1e3,
        ]
        if saturated:
            cons += [self.rho_V >= self.rho_min, self.slack <= SLACK_CAP]
        e_v = LAYOUT.picker(LAYOUT.v).T
        for d in self.data:
            xx = P @ d["A"] + d["A"].T @ P + self.rho_V * d["rho_V"] + d["rho_fixed"]
            xu = P @ d["Bu"] - d["xu"]
            if saturated:
                xphi = P @ d["phi"] - self.K_aw * (P @ e_v) - tau * d["tau_x"]
                uphi = -tau * d["tau_u"]
                phiphi = cp.reshape(-2 * tau, (1, 1), order="C")
                lmi = cp.bmat([[xx, xu, xphi], [xu.T, d["uu"], uphi], [xphi.T, uphi.T, phiphi]])
                strict = -self.slack * cp.diag(self.margins)
            else:
                lmi = cp.bmat([[xx, xu], [xu.T, d["uu"]]])
                strict = -cp.diag(self.margins)
            cons.append((lmi + lmi.T) / 2 << strict)
        objective = cp.Maximize(self.slack if saturated else self.rho_V)
        self.problem = cp.Problem(objective, cons)

    def fill(self, dg: DGPlant, K: FloatArray, options: LocalOptions, margins: FloatArray) -> None:
        """The data of one DG with gains K (margins: :func:`_margins`, divided by ε for the
        saturated form)."""
        ports = port_count(options)
        for d, gamma in zip(self.data, (dg.cpl.low_S, dg.cpl.high_S), strict=True):
            for k, v in _vertex_data(dg, K, gamma, options, ports).items():
                d[k].value = v
        self.margins.value = margins[: self.margins.shape[0]]


class LocalProblems:
    """The local LMIs of :func:`design_local`, compiled once for every DG that shares them
    (canonicalisation costs many times a solve: at 16 DGs of a generated grid 5.1 of the
    local stage's 5.6 s of cvxpy, the solver itself 0.14 s). One per form and port count."""

    def __init__(self) -> None:
        self._forms: dict[tuple[int, bool], _CompiledLmi] = {}

    def form(self, ports: int, saturated: bool) -> _CompiledLmi:
        key = (ports, saturated)
        if key not in self._forms:
            self._forms[key] = _CompiledLmi(ports, saturated)
        return self._forms[key]


def _solve(cons, objective, solver: str = "CLARABEL") -> tuple[str, float]:
    """Solve a new problem; see :func:`_solve_problem`."""
    return _solve_problem(cp.Problem(objective, cons), solver)


def _solve_problem(problem: cp.Problem, solver: str = "CLARABEL") -> tuple[str, float]:
    """Solve at the solver's default tolerances (Clarabel: 1e-8); returns the status and the
    solver's own time [s]. Clarabel is retried with ten times its default static
    regularisation when it stops on a numerical error. Tolerances of 1e-10, used before,
    are below what Clarabel reaches on these problems and made it stop "inaccurate"
    (docs/theory.md §4.3); the decisions need far less (slack ≥ ε = 1e-5)."""
    attempts = ({}, {"static_regularization_constant": 1e-7}) if solver == "CLARABEL" else ({},)
    for settings in attempts:
        try:
            with warnings.catch_warnings():  # "may be inaccurate": every result is re-checked
                warnings.simplefilter("ignore", UserWarning)
                problem.solve(solver=solver, **settings)
        except cp.SolverError:
            continue
        return problem.status, float(problem.solver_stats.solve_time or 0.0)
    return "solver_error", 0.0


def design_local(
    dg: DGPlant,
    options: LocalOptions = LocalOptions(),
    shares: tuple[float, ...] = RHO_KEEP_LADDER,
    problems: LocalProblems | None = None,
) -> LocalDesign:
    """Place the gains, choose the anti-windup gain and certify the DG's dissipativity.

    The anti-windup gain starts from back-calculation (:func:`default_anti_windup`) and is
    halved until the saturated LMI, with ρ_V kept at ``rho_keep`` of its best value without
    saturation (then the further ``shares`` of it, by default :data:`RHO_KEEP_LADDER`), has
    a certified slack t ≥ ε (``options.margin``).

    ``problems``: the compiled LMIs to fill and solve (:class:`LocalProblems`; pass one for
    every DG of a grid, else they are compiled for this DG alone).

    Raises
    ------
    InfeasibleDesign
        When no anti-windup gain gives a certified positive ρ_V.
    """
    problems = problems or LocalProblems()
    K = place_gains(dg, options)
    A, _, B = plant_matrices(dg, dg.load_sector.high_S)
    poles = np.linalg.eigvals(A + B @ K[None, :])
    elapsed = 0.0

    # Best ρ_V of the unsaturated loop: the reference for the anti-windup trade-off.
    nu, rho_fixed = _port_indices(options)
    unsaturated = problems.form(port_count(options), saturated=False)
    unsaturated.fill(dg, K, options, _margins(dg, K, options, nu, rho_fixed))
    status, dt = _solve_problem(unsaturated.problem, options.solver)
    rho_V = unsaturated.rho_V
    elapsed += dt
    if status not in ACCEPTED or rho_V.value is None or rho_V.value <= 0:
        raise InfeasibleDesign(
            f"{dg.name}: no positive output index ρ_V even without saturation (status {status!r}); "
            f"the load conductance {dg.Y_load_S:.4g} S minus the CPL's {dg.cpl.high_S:.4g} S is too small"
        )
    best_rho = float(rho_V.value)
    status = "not solved"
    lmis = _AntiWindupLmis(dg, K, options, problems)
    for share in shares:
        rho_target = share * options.rho_keep * best_rho
        design, status, dt = _anti_windup_search(lmis, rho_target, poles)
        elapsed += dt
        if design is not None:
            return dataclasses.replace(design, solve_time_s=elapsed)
    raise InfeasibleDesign(
        f"{dg.name}: no anti-windup gain from {default_anti_windup(K, options) * 2.0**AW_DOUBLINGS:.3g} down to "
        f"{default_anti_windup(K, options) * 0.5**AW_HALVINGS:.3g} keeps ρ_V ≥ {rho_target:.4g} S with a "
        f"certified slack ≥ {options.margin:g} under the regional dead-zone sector "
        f"θ = {options.saturation_theta:g} (last status {status!r}, best slack {lmis.best_slack:.3g})"
    )


def _anti_windup_search(
    lmis: _AntiWindupLmis,
    rho_target: float,
    poles: FloatArray,
) -> tuple[LocalDesign | None, str, float]:
    """The first K_aw = K_aw,0 / 2^k (k = 0, 1, … 11, then −1 … −4; K_aw,0 from back-calculation) whose
    saturated LMI with ρ_V ≥ ``rho_target`` [S] has a certified slack ≥ ε; returns the checked
    design (or None), the last solver status and the solver time [s].

    The halvings are stepped through one at a time because the certified set in k is not
    always an interval (docs/theory.md §6.0)."""
    K_aw0 = default_anti_windup(lmis.K, lmis.options)
    status, elapsed = "not solved", 0.0
    for k in (*range(AW_HALVINGS + 1), *range(-1, -AW_DOUBLINGS - 1, -1)):
        design, status, dt = _certify_anti_windup(lmis, K_aw0 * 0.5**k, rho_target, poles)
        elapsed += dt
        if design is not None:
            return design, status, elapsed
    return None, status, elapsed


class _AntiWindupLmis:
    """The saturated local LMI of one DG with K_aw and the ρ_V floor as cvxpy Parameters,
    compiled once for all DGs (:class:`LocalProblems`; canonicalisation costs many times a
    solve, and the anti-windup search may solve it up to 16 times per share of
    :data:`RHO_KEEP_LADDER`, 48 per DG, docs/theory.md §6.0). The objective is the
    largest slack t with LMI ≼ −t·diag(m)/ε at both CPL vertices: a well-posed problem whose
    optimum is unique and strictly inside the certified set (docs/theory.md §4.3)."""

    def __init__(
        self, dg: DGPlant, K: FloatArray, options: LocalOptions, problems: LocalProblems | None = None
    ) -> None:
        self.dg, self.K, self.options = dg, K, options
        self.compiled = (problems or LocalProblems()).form(port_count(options), saturated=True)
        self.P, self.rho_V, self.tau = self.compiled.P, self.compiled.rho_V, self.compiled.tau
        self.slack = self.compiled.slack
        self.problem = self.compiled.problem
        nu, rho_fixed = _port_indices(options)
        self._margins = _margins(dg, K, options, nu, rho_fixed) / options.margin
        self._s_phi = dead_zone_scale(K, options)
        self.best_slack = -np.inf
        """Largest slack found so far over the K_aw tried (for the error message)."""

    def solve(self, K_aw: float, rho_target: float) -> tuple[str, float, float]:
        """(status, slack t* or −inf, solver time [s]) at this K_aw and ρ_V floor [S]."""
        self.compiled.fill(self.dg, self.K, self.options, self._margins)  # the problem is shared
        self.compiled.K_aw.value = self._s_phi * K_aw
        self.compiled.rho_min.value = rho_target
        status, dt = _solve_problem(self.problem, self.options.solver)
        if status not in ACCEPTED or self.slack.value is None or self.P.value is None:
            return status, -np.inf, dt
        slack = float(self.slack.value)
        self.best_slack = max(self.best_slack, slack)
        return status, slack, dt


def _certify_anti_windup(
    lmis: _AntiWindupLmis, K_aw: float, rho_target: float, poles: FloatArray
) -> tuple[LocalDesign | None, str, float]:
    """The certified design with this K_aw and ρ_V ≥ ``rho_target``, or None: accepted when
    the certified slack is at least ε and the numerical check (ε/2) confirms the point."""
    dg, options = lmis.dg, lmis.options
    status, slack, elapsed = lmis.solve(K_aw, rho_target)
    if slack < options.margin:
        return None, status, elapsed
    T = _time_scaling(options)
    design = LocalDesign(
        name=dg.name,
        K=lmis.K,
        K_aw=K_aw,
        P=T.T @ lmis.P.value @ T,
        nu=np.array([options.nu_V_ohm, NU_G if options.consensus_port else 0.0]),
        rho=np.array([float(lmis.rho_V.value), RHO_G if options.consensus_port else 0.0]),
        tau=float(lmis.tau.value) / dead_zone_scale(lmis.K, options) ** 2,
        theta=options.saturation_theta,
        command_region_V=dg.headroom_V / (1.0 - options.saturation_theta),
        poles_per_s=poles,
        solve_time_s=elapsed,
        consensus_port=options.consensus_port,
    )
    # Never accept what the independent check refuses.
    if local_lmi_violation(dg, design, options) < 0:
        return design, status, elapsed
    return None, status, elapsed
