"""Sector bounds of the two nonlinearities (Lm. "sector_bounded", Lm. "Saturation_Sector_condition").

CPL. In error coordinates the constant-power load draws the extra current
h(Ṽ) = P/(V_r + Ṽ) − P/V_r = −Ṽ · P / (V_r (V_r + Ṽ)) [A]. On the voltage band
V_min ≤ V_r + Ṽ ≤ V_max it is a *negative conductance* with secant slope

    −h(Ṽ)/Ṽ ∈ [a, b],   a = P / (V_r V_max),   b = P / (V_r V_min)   [S].

The paper states the sector as [P/V_max², P/V_min²] and applies it to g = h/C without the
1/C factor; its interval contains the exact one whenever V_min ≤ V_r ≤ V_max, so it is
valid but looser, and the 1/C_t must be carried (erratum E1 in ``docs/theory.md``). The
sector only holds inside the band: outside it the certificate says nothing (E2).

Dead-zone. φ(ũ) = sat(u_S + ũ) − (u_S + ũ) satisfies φ (φ + ũ) ≤ 0 for every ũ as long as
the steady-state command u_S lies inside the VSC limits (the paper writes it in absolute
u, which is true only when 0 lies inside the limits).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CplSector:
    """Secant bounds of the CPL's negative conductance on the voltage band [S]."""

    low_S: float
    high_S: float
    band_V: tuple[float, float]


def cpl_sector(P_W: float, V_ref_V: float, v_min_V: float, v_max_V: float) -> CplSector:
    """Exact secant sector of one CPL on the band [v_min_V, v_max_V] around V_ref_V."""
    if not 0 < v_min_V <= V_ref_V <= v_max_V:
        raise ValueError(
            f"cpl_sector: expected 0 < v_min ≤ V_ref ≤ v_max, found {v_min_V}, {V_ref_V}, {v_max_V} V"
        )
    return CplSector(
        low_S=P_W / (V_ref_V * v_max_V),
        high_S=P_W / (V_ref_V * v_min_V),
        band_V=(v_min_V, v_max_V),
    )
