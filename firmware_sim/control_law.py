"""The DG control law: local PI with current damping and anti-windup, plus consensus.

Pure and I/O-free, in the style of an interrupt-context control law: one call per control
tick with the sampled PCC voltage and converter current and the neighbours' per-unit
currents, returning the VSC command and the next state. The reference simulation and the
node firmware both call :func:`step`, so there is one implementation of the maths.

    e_s = Σ_j (y_i − y_j) over the secondary links, per link weighted (k_P | k_I) [pu]
    δ   = clip(ξ − Σ_j k_P,ij (y_i − y_j), ±δ_max)           [V]    (secondary layer)
    e   = V − (V_r + δ)                                  [V]
    u_L = k_V e + k_C (I_t − I_t,ref) + k_I v             [V]
    u_G = Σ_j k_ij (y_i − y_j),  y = I_t / P_n            [V]
    u   = u_S + u_L + u_G,  u_sat = clip(u, V_t^min, V_t^max),  φ = u_sat − u
    v  ← v + T_s (e − K_aw φ)                             [V·s]  (forward Euler)
    ξ  ← clip(ξ − T_s Σ_j k_I,ij (y_i − y_j), ±4 δ_max)     [V]    (secondary integral)

The secondary layer shifts the voltage reference by a PI of the sharing error, computed
from the snapshots of one consensus period ago (this node's own included, so both ends of
a link see the same difference); with symmetric gains Σ_i δ_i stays zero, so the average
reference is kept (``dcmg.design.secondary`` designs the gains and links).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from dcmg.gainfile import GainSet

SECONDARY_INTEGRAL_MARGIN = 4.0
"""ξ is bounded at this multiple of the δ limit. Measured on a generated 8-DG grid: with ξ
clipped at the δ limit itself, the clip was hit in a load transient and the average
voltage stayed 0.06 … 0.1 V off for the rest of the run."""


@dataclass(frozen=True)
class LawParams:
    """Everything the law needs, in physical units (built from a gain set)."""

    V_ref_V: float
    I_t_ref_A: float
    u_S_V: float
    rated_current_A: float
    k_V: float
    k_C_ohm: float
    k_I_per_s: float
    K_aw: float
    vsc_min_V: float
    vsc_max_V: float
    control_period_s: float
    neighbour_gains: tuple[tuple[int, float], ...] = ()
    """(node id, k_ij [V/pu]) of each in-neighbour of the consensus on the command."""
    secondary_gains: tuple[tuple[int, float, float], ...] = ()
    """(node id, k_P,ij [V/pu], k_I,ij [V/(pu·s)]) of each link of the secondary layer."""
    node_id: int = 0
    """This node's id: ``neighbour_pu[node_id]``, when present, is the value this node sent
    one consensus period ago, used so that both ends of a secondary link compare the same
    snapshots (and Σ δ stays zero)."""
    secondary_limit_V: float = 2.4
    """|δ| ≤ this: the secondary layer never moves a reference out of the voltage band [V]
    (its integral ξ is bounded at ``SECONDARY_INTEGRAL_MARGIN`` times this)."""

    @property
    def listen_ids(self) -> tuple[int, ...]:
        """Every node whose per-unit current this node uses."""
        return tuple(sorted({j for j, _ in self.neighbour_gains} | {j for j, *_ in self.secondary_gains}))

    @classmethod
    def from_gains(cls, gains: GainSet) -> LawParams:
        c, op, lim = gains.controller, gains.operating_point, gains.limits
        return cls(
            V_ref_V=op.V_ref_V,
            I_t_ref_A=op.I_t_ref_A,
            u_S_V=op.u_S_V,
            rated_current_A=op.rated_current_A,
            k_V=c.k_V,
            k_C_ohm=c.k_C_ohm,
            k_I_per_s=c.k_I_per_s,
            K_aw=c.K_aw,
            vsc_min_V=lim.vsc_min_V,
            vsc_max_V=lim.vsc_max_V,
            control_period_s=gains.timing.control_period_s,
            neighbour_gains=tuple((n.node_id, n.gain_V_per_pu) for n in gains.in_neighbours),
            secondary_gains=tuple(
                (n.node_id, n.gain_V_per_pu, n.gain_V_per_pu_s) for n in gains.secondary_neighbours
            ),
            node_id=gains.node_id,
        )


@dataclass(frozen=True)
class LawState:
    integrator_Vs: float = 0.0
    """v: integral of the voltage error, corrected by the anti-windup term [V·s]."""
    delta_V: float = 0.0
    """ξ: the secondary layer's integral shift of the voltage reference [V]."""


@dataclass(frozen=True)
class LawOutput:
    command_V: float
    """Limited VSC command u_sat [V]."""
    unlimited_V: float
    """u before the limits [V]."""
    u_L_V: float
    u_G_V: float
    dead_zone_V: float
    """φ = u_sat − u [V]."""
    per_unit_current: float
    """y_i = I_t / P_n, the value this node broadcasts."""
    saturated: bool
    neighbours_used: int


def per_unit(params: LawParams, I_t_A: float) -> float:
    return I_t_A / params.rated_current_A


def secondary_errors(params: LawParams, y: float, neighbour_pu: Mapping[int, float]) -> tuple[float, float]:
    """(Σ k_P,ij (y_i − y_j) [V], Σ k_I,ij (y_i − y_j) [V/s]) over the fresh secondary links;
    y_i is this node's snapshot of the same consensus tick when it has one."""
    y_sent = neighbour_pu.get(params.node_id, y)
    e_P = e_I = 0.0
    for node_id, k_P, k_I in params.secondary_gains:
        if node_id in neighbour_pu:
            d = y_sent - neighbour_pu[node_id]
            e_P += k_P * d
            e_I += k_I * d
    return e_P, e_I


def step(
    params: LawParams, state: LawState, V_V: float, I_t_A: float, neighbour_pu: Mapping[int, float]
) -> tuple[LawOutput, LawState]:
    """One control tick. ``neighbour_pu`` holds only *fresh* neighbour values; a missing
    neighbour contributes nothing (the caller has already expired stale inputs)."""
    y = per_unit(params, I_t_A)
    e_P, e_I = secondary_errors(params, y, neighbour_pu)
    lim = params.secondary_limit_V
    delta = min(max(state.delta_V - e_P, -lim), lim)
    e = V_V - (params.V_ref_V + delta)
    u_L = (
        params.k_V * e + params.k_C_ohm * (I_t_A - params.I_t_ref_A) + params.k_I_per_s * state.integrator_Vs
    )
    u_G = 0.0
    used = 0
    for node_id, k in params.neighbour_gains:
        if node_id in neighbour_pu:
            u_G += k * (y - neighbour_pu[node_id])
            used += 1
    u = params.u_S_V + u_L + u_G
    u_sat = min(max(u, params.vsc_min_V), params.vsc_max_V)
    phi = u_sat - u
    v_next = state.integrator_Vs + params.control_period_s * (e - params.K_aw * phi)
    # ξ is bounded far outside the output limit: clipping it at one end of a link breaks
    # Σ ξ = 0 (the kept average) for good, so it should only ever bound a long windup
    wide = SECONDARY_INTEGRAL_MARGIN * lim
    delta_next = min(max(state.delta_V - params.control_period_s * e_I, -wide), wide)
    out = LawOutput(
        command_V=u_sat,
        unlimited_V=u,
        u_L_V=u_L,
        u_G_V=u_G,
        dead_zone_V=phi,
        per_unit_current=y,
        saturated=phi != 0.0,
        neighbours_used=used,
    )
    return out, LawState(integrator_Vs=v_next, delta_V=delta_next)


def safe_command(V_V: float, vsc_min_V: float = 0.0, vsc_max_V: float = 65.0) -> float:
    """The command of a node without closed-loop control (no gains, or a fatal fault): the
    measured PCC voltage, so the converter drives no voltage across its filter and its
    current decays to zero — the converter is softly disabled. (0 V would short the bus
    through the filter of a voltage-source converter; it needs no gains either.)"""
    return min(max(V_V, vsc_min_V), vsc_max_V)
