"""Passivity indices of the RL lines (Lm. "LineDissipativityStep").

A line L_l İ_l = −R_l I_l + ū_l with storage P̄_l Ĩ_l² is IF-OFP(ν̄, ρ̄) iff

    [[2 P̄ R/L − ρ̄, ½ − P̄/L], [½ − P̄/L, −ν̄]] ⪰ 0.

For ν̄ = 0 the only choice is P̄ = L/2 and ρ̄ = R. For ν̄ < 0 the largest ρ̄ is reached at
P̄ = L (½ + R|ν̄|) and equals ρ̄ = R + R²|ν̄| (the "front" of the lemma); the paper's claim
"ν̄_max = 0, ρ̄_max = R" is the special case ν̄ = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmg.physics.model import FloatArray


@dataclass(frozen=True)
class LineIndices:
    """IF-OFP indices of one line and the storage that certifies them."""

    nu_S: float
    """ν̄ (input ū in volts): −ν̄ ū² in the supply [S]; ≤ 0."""
    rho_ohm: float
    """ρ̄ (output Ĩ in amps): −ρ̄ Ĩ² in the supply [Ω]."""
    storage: float
    """P̄ in S = P̄ Ĩ² [H]."""


def line_indices(R_ohm: float, L_H: float, nu_S: float = 0.0) -> LineIndices:
    """The front point of Lm. LineDissipativityStep for a given ν̄ ≤ 0."""
    if nu_S > 0:
        raise ValueError(f"line_indices: expected ν̄ ≤ 0 S, found {nu_S} S")
    t = -nu_S
    return LineIndices(nu_S=nu_S, rho_ohm=R_ohm + R_ohm**2 * t, storage=L_H * (0.5 + R_ohm * t))


def line_lmi_matrix(R_ohm: float, L_H: float, ind: LineIndices) -> FloatArray:
    """The 2 × 2 matrix of the lemma at given values (must be ⪰ 0)."""
    off = 0.5 - ind.storage / L_H
    return np.array([[2 * ind.storage * R_ohm / L_H - ind.rho_ohm, off], [off, -ind.nu_S]])
