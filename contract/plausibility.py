"""Plausibility of a gain set: what a node checks before it stores or runs one.

The schema says every number is finite and of the right type; this says the numbers fit
together and lie inside the envelope the designer produces: k_V below the passivity
limit, stabilising signs and bounded magnitudes of the other gains, an operating point inside its own limits, a certified region and
band inside the limits, timeouts of at least one period. A node cannot re-run the design,
but it can refuse a set no design would have written — a sign flip, a gain off by orders
of magnitude, a band that does not contain its reference. The designer checks its own
output against the same rules, so a node never refuses a certified file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dcmg.contract.gainfile import GainSet

COMMAND_RANGE_V = (0.0, 65.0)
"""The DBC's Command and Voltage signal range [V]: limits outside it cannot be sent."""


def commandable_V(vsc_min_V: float, vsc_max_V: float) -> tuple[float, float]:
    """The VSC limits a node can command over the wire [V]: the converter's own limits
    inside :data:`COMMAND_RANGE_V`. A converter rated beyond the range (a 0–80 V
    converter on a 48 V grid) saturates, as the loop runs, at the range's end; the
    designer certifies and the gain file carries these limits."""
    lo, hi = COMMAND_RANGE_V
    return max(vsc_min_V, lo), min(vsc_max_V, hi)


MAX_K_V = 100.0
"""|k_V| bound [V/V] at a control period of :data:`GAIN_PERIOD_S` or longer (×(T_ref/T_s)²
below it, :func:`gain_bounds`)."""
K_V_PASSIVE_LIMIT = 1.0
"""k_V must stay below this [V/V]: the converter with its voltage feedback stays passive
(the designer's pole placement needs 1 − k_V > 0, ``design.local.place_gains``). The
unsaturated loop's polynomial L C s³ + (L g + C c) s² + (g c + 1 − k_V) s − k_I, with g the
net load conductance and c = R_t − k_C, has positive coefficients for k_V < 1 + g c, so
1 − k_V > 0 is what stability needs at no load; 0 < k_V < 1 does stabilise when the current
gain damps the loop — the designer writes such gains for grids with stiff filters (the
Tucci-style grid: k_V ≈ +0.7 … +0.96). The bound is that limit, not the sign."""
MAX_K_C_OHM = 1000.0
"""|k_C| bound [V/A] at :data:`GAIN_PERIOD_S` (×T_ref/T_s below it)."""
MAX_K_I_PER_S = 1.0e5
"""|k_I| bound [V/(V·s)] at :data:`GAIN_PERIOD_S` (×(T_ref/T_s)³ below it)."""
GAIN_PERIOD_S = 1.0e-3
"""T_ref: the control period the gain bounds are stated at [s]. The designer places the
voltage loop's bandwidth in proportion to 1/T_s (ω_n T_s = 0.25), and the placed gains
go as k_C ∝ ω L, k_V ∝ ω² L C, k_I ∝ ω³ L C: measured on the built-in grid at T_s = 0.2,
0.1, 0.05 ms, k_C −21.8, −43.2, −86.1 V/A, k_V −53.8, −214, −853 V/V, k_I −1.03e4,
−8.26e4, −6.61e5 V/(V·s) (`dcmg design` with control_period_s changed). So a faster
loop's bounds grow with the same powers of T_ref/T_s, and a gain off by orders of
magnitude for its period is still refused."""


def gain_bounds(control_period_s: float) -> tuple[float, float, float]:
    """(|k_V| [V/V], |k_C| [V/A], |k_I| [V/(V·s)]) bounds for a loop run every
    ``control_period_s`` seconds (:data:`GAIN_PERIOD_S`); a period outside
    :data:`PERIOD_RANGE_S` (refused on its own) counts as the nearest end of it, so a
    hostile 1e-263 s yields finite bounds, not an overflow."""
    lo, hi = PERIOD_RANGE_S
    period = min(max(control_period_s, lo), hi) if control_period_s == control_period_s else hi
    f = max(1.0, GAIN_PERIOD_S / period)
    return MAX_K_V * f**2, MAX_K_C_OHM * f, MAX_K_I_PER_S * f**3


MAX_K_AW = 1.0e4
"""Anti-windup gain bound [1]."""
MAX_LINK_GAIN = 1.0e4
"""|gain| bound of a consensus or sharing link [V/pu, V/(pu·s)]."""
PERIOD_RANGE_S = (1.0e-5, 10.0)
"""Control and consensus periods [s]."""
MAX_TIMEOUT_S = 60.0
"""Longest input timeout [s]."""
CURRENT_SLACK = 1.0e-6
"""Relative slack of I_t,ref ≤ P_n (rounding of the designer's arithmetic)."""
ROUNDING = 1.0e-9
"""Relative slack of bounds the designer computes from other numbers of the file."""


def _within(name: str, value: float, low: float, high: float) -> list[str]:
    if low <= value <= high:
        return []
    return [f"{name}: expected {low:g} … {high:g}, found {value:g}"]


def _below_passive_limit(k_V: float, max_k_V: float) -> list[str]:
    if -max_k_V <= k_V < K_V_PASSIVE_LIMIT:
        return []
    return [
        f"controller.k_V: expected -{max_k_V:g} ≤ k_V < {K_V_PASSIVE_LIMIT:g} (1 − k_V > 0), found {k_V:g}"
    ]


def _controller(g: GainSet) -> list[str]:
    c = g.controller
    max_k_V, max_k_C, max_k_I = gain_bounds(g.timing.control_period_s)
    return [
        *_below_passive_limit(c.k_V, max_k_V),
        *_within("controller.k_C_ohm", c.k_C_ohm, -max_k_C, 0.0),
        *_within("controller.k_I_per_s", c.k_I_per_s, -max_k_I, -1e-12),
        *_within("controller.K_aw", c.K_aw, 0.0, MAX_K_AW),
    ]


def _limits(g: GainSet) -> list[str]:
    lim = g.limits
    lo, hi = COMMAND_RANGE_V
    out = [
        *_within("limits.vsc_min_V", lim.vsc_min_V, lo, hi),
        *_within("limits.vsc_max_V", lim.vsc_max_V, lim.vsc_min_V + 1e-9, hi),
        *_within("limits.voltage_min_V", lim.voltage_min_V, lo, hi),
        *_within("limits.voltage_max_V", lim.voltage_max_V, lim.voltage_min_V + 1e-9, hi),
    ]
    half_band = (lim.voltage_max_V - lim.voltage_min_V) / 2 * (1 + ROUNDING)
    return out + _within("limits.secondary_limit_V", lim.secondary_limit_V, 0.0, max(half_band, 0.0))


def _operating_point(g: GainSet) -> list[str]:
    op, lim = g.operating_point, g.limits
    return [
        *_within("operating_point.V_ref_V", op.V_ref_V, lim.voltage_min_V, lim.voltage_max_V),
        *_within("operating_point.u_S_V", op.u_S_V, lim.vsc_min_V, lim.vsc_max_V),
        *_within("operating_point.I_t_ref_A", op.I_t_ref_A, 0.0, op.rated_current_A * (1 + CURRENT_SLACK)),
    ]


def _timing(g: GainSet) -> list[str]:
    t, to = g.timing, g.timeouts
    return [
        *_within("timing.control_period_s", t.control_period_s, *PERIOD_RANGE_S),
        *_within("timing.consensus_period_s", t.consensus_period_s, *PERIOD_RANGE_S),
        *_within("timeouts.stale_link_s", to.stale_link_s, t.consensus_period_s, MAX_TIMEOUT_S),
        *_within("timeouts.measurement_s", to.measurement_s, t.control_period_s, MAX_TIMEOUT_S),
    ]


def _certificate(g: GainSet) -> list[str]:
    cert, lim = g.certificate, g.limits
    lo, hi = cert.voltage_band_V
    return [
        *_within("certificate.gamma", cert.gamma, 1e-12, 1e12),
        *_within(
            "certificate.command_region_V", cert.command_region_V, 1e-12, 1e6
        ),  # may exceed the VSC span
        *_within("certificate.voltage_band_V[0]", lo, lim.voltage_min_V, lim.voltage_max_V),
        *_within("certificate.voltage_band_V[1]", hi, lo, lim.voltage_max_V),
    ]


def _links(g: GainSet) -> list[str]:
    out: list[str] = []
    for kind, links in (("in_neighbours", g.in_neighbours), ("secondary_neighbours", g.secondary_neighbours)):
        ids = [link.node_id for link in links]
        if g.node_id in ids:
            out.append(f"{kind}: expected other nodes only, found node {g.node_id} itself")
        if len(set(ids)) != len(ids):
            out.append(f"{kind}: expected each node once, found {sorted(ids)}")
    for link in g.in_neighbours:
        out += _within(
            f"in_neighbours[{link.node_id}].gain_V_per_pu", link.gain_V_per_pu, -MAX_LINK_GAIN, MAX_LINK_GAIN
        )
    for s in g.secondary_neighbours:
        out += _within(
            f"secondary_neighbours[{s.node_id}].gain_V_per_pu_s", s.gain_V_per_pu_s, 0.0, MAX_LINK_GAIN
        )
        out += _within(
            f"secondary_neighbours[{s.node_id}].gain_V_per_pu", s.gain_V_per_pu, 0.0, MAX_LINK_GAIN
        )
    return out


def problems(gains: GainSet) -> list[str]:
    """Every implausible value of ``gains`` (one line each, naming the field, the expected
    range and what was found); empty when the set is plausible."""
    return [
        *_controller(gains),
        *_limits(gains),
        *_operating_point(gains),
        *_timing(gains),
        *_certificate(gains),
        *_links(gains),
    ]
