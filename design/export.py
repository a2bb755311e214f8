"""Turn a certified design into per-node gain sets and a design report (pure: no files)."""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

from dcmg import __version__
from dcmg.contract.gainfile import (
    CertificateSummary,
    ControllerGains,
    GainSet,
    InNeighbour,
    Limits,
    OperatingPointGains,
    SecondaryLink,
    Timeouts,
    Timing,
    checksum,
)
from dcmg.contract.plausibility import commandable_V, problems
from dcmg.design.certificate import Certificate
from dcmg.design.pipeline import DesignResult
from dcmg.design.sampled import LOST_FRAMES, stale_link_timeout_s
from dcmg.errors import CertificateError
from dcmg.physics.grid import DG, Grid


def certified_gamma(certificate: Certificate) -> float:
    """The L2 gain (w → z) the gain files carry: the network's γ, or — when the design was
    certified by the whole-network fall-back with a sharing layer on top, whose network γ
    is infinite (that certificate covers the loop without the layer) — the sharing layer's
    γ, which bounds the loop that runs.

    Raises
    ------
    CertificateError
        When neither is finite: no L2 gain was certified, and a gain file needs one.
    """
    for gamma in (certificate.gamma, certificate.sharing_gamma):
        if math.isfinite(gamma):
            return float(gamma)
    raise CertificateError(
        "gain files: expected a certified L2 gain (the network's γ or the sharing layer's), found "
        f"γ = {certificate.gamma} and the layer's γ = {certificate.sharing_gamma}"
    )


def gain_sets(
    result: DesignResult, certificate: Certificate, version: int = 1, plausible: bool = True
) -> tuple[GainSet, ...]:
    """One :class:`GainSet` per DG; refuses an uncertified design, and (``plausible``) a gain
    set a node would refuse. ``plausible=False`` is for the certificate, which runs the law
    on the gain sets as designed and reports their plausibility as a check of its own."""
    if not certificate.passed:
        raise ValueError("gain_sets: refusing to export a design whose certificate failed")
    grid, op = result.grid, result.operating_point
    k = result.global_design.consensus_gain
    out = []
    for i, (dg, local) in enumerate(zip(grid.dg, result.local, strict=True)):
        neighbours = tuple(
            InNeighbour(node_id=grid.dg[j].id, gain_V_per_pu=float(k[i, j]))
            for j in range(grid.n_dg)
            if j != i and k[i, j] != 0.0
        )
        out.append(
            GainSet(
                node_id=dg.id,
                name=dg.name,
                grid_name=grid.name,
                grid_hash=result.grid_hash,
                version=version,
                operating_point=OperatingPointGains(
                    V_ref_V=float(op.V_ref_V[i]),
                    sharing_ratio=op.sharing_ratio,
                    rated_current_A=float(result.arrays.rated_current_A[i]),
                    I_t_ref_A=float(op.I_t_A[i]),
                    u_S_V=float(op.u_S_V[i]),
                ),
                controller=ControllerGains(
                    k_V=float(local.K[0]),
                    k_C_ohm=float(local.K[1]),
                    k_I_per_s=float(local.K[2]),
                    K_aw=local.K_aw,
                ),
                limits=node_limits(grid, dg),
                timing=Timing(
                    control_period_s=grid.design.control_period_s,
                    consensus_period_s=grid.design.consensus_period_s,
                ),
                timeouts=node_timeouts(grid),
                in_neighbours=neighbours,
                secondary_neighbours=secondary_links(result, i),
                certificate=CertificateSummary(
                    method=result.method,
                    gamma=certified_gamma(certificate),
                    command_region_V=local.command_region_V,
                    voltage_band_V=(grid.voltage.min_V, grid.voltage.max_V),
                ),
            )
        )
    for gs in out if plausible else ():
        found = problems(gs)
        if found:  # a node would refuse it: never write it
            raise CertificateError(f"gain set of node {gs.node_id} is implausible: " + "; ".join(found))
    return tuple(out)


MEASUREMENT_TIMEOUT_PERIODS = 5
"""Real time: a node without a measurement for this many control periods goes to Fault."""


def node_limits(grid: Grid, dg: DG) -> Limits:
    """DG ``dg``'s command limits (within the wire's command range) and the sharing layer's reference-shift limit: the half
    band around the grid's nominal reference, so a shifted reference stays inside the
    band (the same limit at every node, so both ends of a link clip alike)."""
    v = grid.voltage
    vsc_min_V, vsc_max_V = commandable_V(dg.vsc_min_V, dg.vsc_max_V)
    return Limits(
        vsc_min_V=vsc_min_V,
        vsc_max_V=vsc_max_V,
        voltage_min_V=v.min_V,
        voltage_max_V=v.max_V,
        secondary_limit_V=min(v.reference_V - v.min_V, v.max_V - v.reference_V),
    )


def node_timeouts(grid: Grid) -> Timeouts:
    """The node's input timeouts, from the periods the design is certified for."""
    return Timeouts(
        stale_link_s=stale_link_timeout_s(LOST_FRAMES, grid.design.consensus_period_s),
        measurement_s=MEASUREMENT_TIMEOUT_PERIODS * grid.design.control_period_s,
    )


def secondary_links(result: DesignResult, i: int) -> tuple[SecondaryLink, ...]:
    """DG i's links of the designed sharing layer (symmetric: both ends carry the link)."""
    sec = result.secondary
    if sec is None:
        return ()
    grid = result.grid
    out = []
    for (a, b), w in zip(sec.links, sec.weights, strict=True):
        if i in (a, b):
            other = b if i == a else a
            out.append(
                SecondaryLink(
                    node_id=grid.dg[other].id,
                    gain_V_per_pu=float(w * sec.gains.k_P_V_per_pu),
                    gain_V_per_pu_s=float(w * sec.gains.k_I_V_per_pu_s),
                )
            )
    return tuple(sorted(out, key=lambda s: s.node_id))


def _f(x: float) -> float:
    return float(x)


def report_data(result: DesignResult, certificate: Certificate, gains: tuple[GainSet, ...]) -> dict[str, Any]:
    """The design report as a JSON-ready dict."""
    op = result.operating_point
    g = result.grid
    return {
        "tool": f"dcmg-hil {__version__}",
        "grid": {"name": g.name, "hash": result.grid_hash, "dgs": g.n_dg, "lines": g.n_line},
        "method": result.method,
        "solver": "Clarabel (via cvxpy)",
        "stage_seconds": {k: _f(v) for k, v in result.stage_seconds.items()},
        "operating_point": {
            "V_ref_V": op.V_ref_V.tolist(),
            "sharing_ratio": op.sharing_ratio,
            "sharing_interval": list(op.sharing_interval),
            "interval_limits": list(op.interval_limits),
            "u_S_V": op.u_S_V.tolist(),
            "headroom_low_V": op.headroom_low_V.tolist(),
            "headroom_high_V": op.headroom_high_V.tolist(),
            "residual_A": op.residual_A,
        },
        "local": [
            {
                "dg": d.name,
                "K": d.K.tolist(),
                "K_aw": d.K_aw,
                "nu": d.nu.tolist(),
                "rho": d.rho.tolist(),
                "poles_per_s": [[_f(p.real), _f(p.imag)] for p in d.poles_per_s],
                "command_region_V": d.command_region_V,
                "cpl_sector_S": [p.cpl.low_S, p.cpl.high_S],
                "load_envelope_sector_S": [p.load_sector.low_S, p.load_sector.high_S],
            }
            for d, p in zip(result.local, result.plants, strict=True)
        ],
        "lines": [
            {"line": ln.name, "nu_S": ind.nu_S, "rho_ohm": ind.rho_ohm}
            for ln, ind in zip(g.line, result.lines, strict=True)
        ],
        "network": {
            "gamma": result.global_design.gamma,
            "links": [[g.dg[i].id, g.dg[j].id] for i, j in result.global_design.links],
            "communication_cost": result.global_design.communication_cost,
            "consensus_channel": result.global_options.consensus,
            "graph_mode": g.design.graph,
        },
        "sharing_layer": _sharing_data(result),
        "certificate": {
            "passed": certificate.passed,
            "slowest_pole_per_s": certificate.slowest_pole_per_s,
            "slowest_controllable_pole_per_s": certificate.slowest_controllable_pole_per_s,
            "mesh_modes_per_s": list(certificate.mesh_modes_per_s),
            "hinf_norm": certificate.hinf_norm,
            "largest_stable_period_s": certificate.largest_stable_period_s,
            "worst_sampled_margin": certificate.worst_sampled_margin,
            "model_difference": certificate.model_difference,
            "checks": [
                {
                    "name": c.name,
                    "passed": c.passed,
                    "value": c.value,
                    "relation": c.relation,
                    "threshold": c.threshold,
                }
                for c in certificate.checks
            ],
        },
        "gain_files": [{"node_id": gs.node_id, "sha256": checksum(gs)} for gs in gains],
    }


def _sharing_data(result: DesignResult) -> dict[str, Any] | None:
    sec, g = result.secondary, result.grid
    if sec is None:
        return None
    return {
        "k_P_V_per_pu": sec.gains.k_P_V_per_pu,
        "k_I_V_per_pu_s": sec.gains.k_I_V_per_pu_s,
        "links": [
            [g.dg[i].id, g.dg[j].id, float(w)] for (i, j), w in zip(sec.links, sec.weights, strict=True)
        ],
        "gamma": sec.gamma,
        "communication_cost": sec.communication_cost,
        "cost_weight": g.design.link_cost_weight,
        "graph_mode": g.design.graph,
        "sampled_decay_per_s": sec.sampled_decay_controllable_per_s,
        "theta": sec.theta,
        "load_envelope": result.certified_envelope.model_dump(),
        "voltage_loop": {
            "natural_frequency_per_s": result.local_options.natural_frequency_per_s,
            "damping": result.local_options.damping,
            "integral_pole_per_s": result.local_options.integral_pole_per_s,
        },
    }


def _sharing_lines(sh: dict[str, Any] | None) -> list[str]:
    if sh is None:
        return ["", "## Sharing layer", "", "Off (grid design option `sharing_layer = false`)."]
    links = ", ".join(f"DG{a}–DG{b}" for a, b, _ in sh["links"])
    return [
        "",
        "## Sharing layer",
        "",
        f"PI on the per-unit sharing error, k_P = {sh['k_P_V_per_pu']:g} V/pu, k_I = {sh['k_I_V_per_pu_s']:g} V/(pu·s) "
        f"per link; links ({sh['graph_mode']} graph, cost weight {sh['cost_weight']:g}): {links}; "
        f"communication cost {sh['communication_cost']:.4g}; certified L2 gain to the filtered sharing error "
        f"γ = {sh['gamma']:.4g}; sampled-data decay (mesh modes apart) {sh['sampled_decay_per_s']:.3g} 1/s.",
        "",
        _envelope_line(sh),
    ]


def _envelope_line(sh: dict[str, Any]) -> str:
    env, loop = sh.get("load_envelope"), sh.get("voltage_loop")
    if env is None or loop is None:
        return ""
    return (
        f"Load envelope: impedance loads {env['impedance_min']:g}–1 × nominal, constant-power loads "
        f"{env['power_min']:g}–{env['power_max']:g} × nominal. Voltage loop placed for its worst corner: "
        f"ω_n = {loop['natural_frequency_per_s']:g} rad/s, ζ = {loop['damping']:g}, "
        f"ω_i = {loop['integral_pole_per_s']:g} rad/s. The sharing layer is certified over the envelope "
        f"with the dead-zone sector θ = {sh['theta']:g}."
    )


def report_markdown(data: dict[str, Any]) -> str:
    """The design report as Markdown."""
    op, cert, net = data["operating_point"], data["certificate"], data["network"]
    lines = [
        f"# Design report — grid `{data['grid']['name']}`",
        "",
        f"Method **{data['method']}**, solver {data['solver']}, {data['tool']}. "
        f"Grid hash `{data['grid']['hash'][:16]}…`. Certificate: **{'PASSED' if cert['passed'] else 'FAILED'}**.",
        "",
        "## Operating point",
        "",
        f"Sharing ratio I_s = {op['sharing_ratio']:.5f} (admissible {op['sharing_interval'][0]:.5f} … "
        f"{op['sharing_interval'][1]:.5f}, set by “{op['interval_limits'][0]}” and “{op['interval_limits'][1]}”); "
        f"KCL residual {op['residual_A']:.2e} A.",
        "",
        "| DG | V_r [V] | u_S [V] | headroom ↓/↑ [V] |",
        "|---|---|---|---|",
    ]
    for k, loc in enumerate(data["local"]):
        lines.append(
            f"| {loc['dg']} | {op['V_ref_V'][k]:.4f} | {op['u_S_V'][k]:.3f} | "
            f"{op['headroom_low_V'][k]:.2f} / {op['headroom_high_V'][k]:.2f} |"
        )
    lines += [
        "",
        "## Local controllers",
        "",
        "| DG | k_V | k_C [V/A] | k_I [1/s] | K_aw | ν_V [Ω] | ρ_V [S] | CPL sector [S] | command region ± [V] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for loc in data["local"]:
        kv, kc, ki = loc["K"]
        lines.append(
            f"| {loc['dg']} | {kv:.4f} | {kc:.4f} | {ki:.3f} | {loc['K_aw']:.4f} | {loc['nu'][0]:.2e} | "
            f"{loc['rho'][0]:.4f} | {loc['cpl_sector_S'][0]:.4f} … {loc['cpl_sector_S'][1]:.4f} | "
            f"{loc['command_region_V']:.1f} |"
        )
    lines += ["", "## Lines", "", "| line | ν̄ [S] | ρ̄ [Ω] |", "|---|---|---|"]
    lines += [f"| {ln['line']} | {ln['nu_S']:.2e} | {ln['rho_ohm']:.5f} |" for ln in data["lines"]]
    links = ", ".join(f"DG{a}←DG{b}" for a, b in net["links"]) or "none"
    lines += [
        "",
        "## Network",
        "",
        f"Certified L2 gain γ = {net['gamma']:.4g} (w = PCC current and line voltage disturbances → z = voltage errors). "
        f"Consensus channel {'co-designed' if net['consensus_channel'] else 'not used'}; links: {links}; "
        f"communication cost {net['communication_cost']:.4g}; graph mode {net['graph_mode']}.",
        *_sharing_lines(data.get("sharing_layer")),
        "",
        "## Certificate",
        "",
        f"Slowest pole of the linearised loop {cert['slowest_pole_per_s']:.4g} 1/s "
        f"(line-network mesh modes {', '.join(f'{m:.3g}' for m in cert['mesh_modes_per_s']) or 'none'}; "
        f"slowest mode the nodes can move {cert['slowest_controllable_pole_per_s']:.4g} 1/s); H∞ norm {cert['hinf_norm']:.4g} ≤ γ; "
        f"largest stable control period {cert['largest_stable_period_s'] * 1e3:.3g} ms; worst sampled dissipation "
        f"margin {cert['worst_sampled_margin']:.3g}.",
        "",
        "| check | value | | threshold | |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {c['name']} | {c['value']:.4g} | {c['relation']} | {c['threshold']:.3g} | {'ok' if c['passed'] else 'FAIL'} |"
        for c in cert["checks"]
    ]
    lines += ["", "## Stage times", ""]
    lines += [f"- {k}: {v * 1e3:.1f} ms" for k, v in data["stage_seconds"].items()]
    return "\n".join(lines) + "\n"


def topology_png(result: DesignResult) -> bytes:
    """PNG of the physical graph (lines) and the communication graph, side by side: the
    consensus links of the network design (arrows, speaker → listener) and the sharing
    layer's links (undirected: both ends exchange per-unit currents)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = result.grid
    ring = np.array([(np.cos(2 * np.pi * k / g.n_dg), np.sin(2 * np.pi * k / g.n_dg)) for k in range(g.n_dg)])
    pos = np.array(
        [d.position if d.position is not None else ring[k] for k, d in enumerate(g.dg)], dtype=float
    )
    gaps = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
    gaps[np.diag_indices(g.n_dg)] = np.inf
    if g.n_dg > 1 and gaps.min() < 0.08 * np.ptp(pos, axis=0).max():
        pos = ring  # positions that put two DGs on top of each other hide links: draw a ring
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2))
    for ax, title in zip(axes, ("physical topology (lines)", "communication topology (links)"), strict=True):
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.margins(0.15)
        ax.scatter(pos[:, 0], pos[:, 1], s=500, c="#4c72b0", zorder=3)
        for k, d in enumerate(g.dg):
            ax.annotate(d.name, pos[k], ha="center", va="center", color="white", fontsize=8, zorder=4)
    for ln in g.line:
        a, b = pos[g.index_of(ln.from_dg)], pos[g.index_of(ln.to_dg)]
        axes[0].plot([a[0], b[0]], [a[1], b[1]], color="#333333", lw=2)
    for i, j in result.global_design.links:
        axes[1].annotate(
            "", xy=pos[i], xytext=pos[j], arrowprops={"arrowstyle": "->", "color": "#dd8452", "lw": 1.5}
        )
    sharing = result.secondary.links if result.secondary is not None else ()
    for n, (i, j) in enumerate(sharing):
        axes[1].plot(
            [pos[i][0], pos[j][0]],
            [pos[i][1], pos[j][1]],
            color="#55a868",
            lw=2,
            label="sharing layer" if n == 0 else None,
        )
    if result.global_design.links:
        axes[1].plot([], [], color="#dd8452", label="consensus (speaker → listener)")
    if sharing or result.global_design.links:
        axes[1].legend(loc="lower center", bbox_to_anchor=(0.5, -0.12), fontsize=8, frameon=False)
    else:
        axes[1].text(0.5, 0.02, "no links selected", transform=axes[1].transAxes, ha="center")
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
