"""The conventional baseline: droop with a distributed secondary layer (pure, one call per tick).

The paper authors' comparison controller (from their public simulation scripts), per DG:

    V*  = V_ref + u_s − R_d I_t                                   [V]   droop reference
    e_s = (V_ref − V̄) + Σ_j (u_s,j − u_s,i)                        [V]   secondary error
    u_s = k_sp e_s + k_si ∫ e_s   (k_sp = 5, k_si = 30 1/s)          [V]   (on from t_on)

with V* tracked by a voltage PI → current PI cascade. How it is scaled to this project's
voltage-command model, at the same 1 kHz control and 10 ms consensus rates as the proposed
controller (docs/theory.md §7):

- The cascade is replaced by the proposed controller's certified local voltage loop
  (:func:`dcmg.firmware_sim.control_law.step`) tracking V*. As printed, the authors' inner
  PI drives a duty on a 120 V supply, K_pc = 5·120 = 600 V/A: with L_t ≈ 10 mH a 1 kHz loop
  has its discrete pole at 1 − T_s K_pc/L_t ≈ −55 (unstable; it needs T_s ≲ 35 µs). Using
  the same primary loop also makes the comparison one of sharing mechanisms only.
- R_d,i = 5 % of V_ref at DG i's rated current (proportional sharing), measured from the
  operating point, V* = V_ref + u_s − R_d (I_t − I_t,ref): the printed 2 … 6 Ω would droop
  this grid's ~15 A converters by 30 … 90 V.
- Secondary: k_si = 30 1/s as printed; the proportional gain acts on the restoration term
  V_ref − V̄ only and is 0.5. As printed, k_sp = 5 on e_s closes two loops through one
  consensus period of delay: on the consensus term an iteration u_s ← −5·Lap·u_s (spectral
  radius 5·4 = 20 on a ring) and on the restoration term a loop gain of about 5 through V̄.
  Measured on the default grid: the printed gains diverge as soon as the layer starts at
  1 s (mean voltage error 12 … 17 V in every later window).
- The ring runs through the DGs by their angle around the grid's centroid — the authors'
  1–2–4–3–1 on the default grid. V̄ is the mean of the DG's own voltage and its ring
  neighbours' (one consensus period old): the authors do not say how the average is known.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field

from dcmg.firmware_sim.control_law import LawOutput, LawParams, LawState, local_step


@dataclass(frozen=True)
class DroopParams:
    local: LawParams
    """The local voltage loop (its secondary links are not used)."""
    droop_ohm: float
    secondary_kp: float
    secondary_ki_per_s: float
    consensus_period_s: float
    ring: tuple[int, ...] = ()
    """Node ids of this DG's ring neighbours."""


@dataclass(frozen=True)
class DroopState:
    local: LawState = field(default_factory=LawState)
    secondary_V: float = 0.0
    """u_s, the secondary correction [V]."""
    secondary_integral_Vs: float = 0.0


def step(params: DroopParams, state: DroopState, V_V: float, I_t_A: float) -> tuple[LawOutput, DroopState]:
    """One control tick: the local loop tracks the droop reference V*."""
    shift = state.secondary_V - params.droop_ohm * (I_t_A - params.local.I_t_ref_A)
    out, local = local_step(params.local, state.local, V_V, I_t_A, shift)
    return out, dataclasses.replace(state, local=local)


def secondary_step(
    params: DroopParams, state: DroopState, V_V: float, snapshots: Mapping[int, tuple[float, float]]
) -> DroopState:
    """One consensus tick of the secondary layer. ``snapshots`` maps node id → (V [V],
    u_s [V]) as published one consensus period ago (this node's own included)."""
    own = snapshots.get(params.local.node_id, (V_V, state.secondary_V))
    peers = [snapshots[j] for j in params.ring if j in snapshots]
    V_avg = (own[0] + sum(v for v, _ in peers)) / (1 + len(peers))
    restore = params.local.V_ref_V - V_avg
    e = restore + sum(u - own[1] for _, u in peers)
    integral = state.secondary_integral_Vs + params.consensus_period_s * e
    u_s = params.secondary_kp * restore + params.secondary_ki_per_s * integral
    return dataclasses.replace(state, secondary_V=u_s, secondary_integral_Vs=integral)
