"""The load envelope: which loads the design is placed for and certified over.

The nominal design (paper, §4) linearises around the nominal loads: its gains are placed
for the nominal impedance conductance Y minus the CPL's worst slope. With the impedance
loads switched off and the CPLs doubled, the net conductance is far more negative than
that, and on the generated grids the loop is then unstable (docs/theory.md §6.0).

Envelope. Impedance loads z·Y with z ∈ [z_min, 1], constant-power loads p·P with
p ∈ [p_min, p_max]. Relative to the nominal impedance load, the extra current drawn
is (in error coordinates, see :mod:`dcmg.design.sectors`)

    q = ((1 − z) Y + p s) Ṽ,   s ∈ [P/(V_r V_max), P/(V_r V_min)],

a negative conductance in the sector

    [p_min · P/(V_r V_max),  (1 − z_min) Y + p_max · P/(V_r V_min)]   [S],

which holds for every load of the envelope, also while it switches. The sharing layer's
network certificate (:mod:`dcmg.design.secondary`) is imposed over that sector with one
S-procedure multiplier per DG. The compositional certificate of the local and network LMIs
stays at the nominal load: a DG whose net conductance Y − s is negative has no positive
output index ρ_V at all (at high frequency its admittance tends to Y − s; docs/theory.md §6.2).

Gains. Placed for the envelope's worst net conductance; the first bandwidth candidate
whose sampled loop (one tick of computation delay) is stable at both ends of the sector
is kept (:func:`choose_bandwidth`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from dcmg.design.linear import build_linear_network, sampled_spectral_radius
from dcmg.design.local import DGPlant, LocalOptions, place_gains
from dcmg.design.sectors import CplSector
from dcmg.errors import InfeasibleDesign
from dcmg.physics.model import FloatArray, GridArrays

#: (ω_n [rad/s] as a multiple of the grid's default, ζ, ω_i as a share of ω_n), tried in order.
BANDWIDTH_CANDIDATES: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.7, 0.2),
    (1.0, 0.85, 0.2),
    (1.0, 1.0, 0.2),
    (0.8, 1.0, 0.2),
    (0.6, 1.0, 0.2),
    (0.4, 1.0, 0.2),
)


class NoStableBandwidth(InfeasibleDesign):
    """No voltage-loop bandwidth keeps the sampled loop stable over the load envelope: the
    designer may narrow the envelope (the pipeline's first back-off) before giving up."""


def envelope_sector(
    nominal: CplSector, Y_load_S: float, impedance_min: float, power_min: float, power_max: float
) -> CplSector:
    """Negative-conductance sector [S] of the loads of the envelope, relative to the nominal
    impedance load ``Y_load_S`` (``nominal`` is the CPL's own sector at nominal power)."""
    if not (0.0 <= impedance_min <= 1.0 and 0.0 <= power_min <= 1.0 <= power_max):
        raise ValueError(
            "envelope_sector: expected 0 ≤ impedance_min ≤ 1 and 0 ≤ power_min ≤ 1 ≤ power_max, found "
            f"{impedance_min}, {power_min}, {power_max}"
        )
    return CplSector(
        low_S=power_min * nominal.low_S,
        high_S=(1.0 - impedance_min) * Y_load_S + power_max * nominal.high_S,
        band_V=nominal.band_V,
    )


def envelope_corners(
    nominal: CplSector, Y_load_S: float, impedance_min: float, power_min: float, power_max: float
) -> tuple[float, float]:
    """Negative conductance [S] relative to ``Y_load_S`` at the envelope's two inner corners,
    the CPLs at their slope at nominal voltage (the geometric mean of ``nominal``): the
    impedance loads down to ``impedance_min`` with the CPLs at ``power_min`` (the lightest
    net load, no damping left at z_min = p_min = 0), and the impedance loads on with the
    CPLs at ``power_max``. Both lie inside :func:`envelope_sector`, but the sampled loop
    with the sharing layer is not convex in the load: stable at the sector's ends, it was
    measured unstable at the first of them (generated 64-DG grid, ρ = 1.0115), which the
    oracle checks (:func:`dcmg.simulation.oracle.envelope_corners`)."""
    slope = float(np.sqrt(nominal.low_S * nominal.high_S))
    return (1.0 - impedance_min) * Y_load_S + power_min * slope, power_max * slope


def candidate_options(base: LocalOptions, candidate: tuple[float, float, float]) -> LocalOptions:
    scale, damping, integral_share = candidate
    wn = scale * base.natural_frequency_per_s
    return dataclasses.replace(
        base, natural_frequency_per_s=wn, damping=damping, integral_pole_per_s=integral_share * wn
    )


def vertex_radii(
    arrays: GridArrays,
    plants: Sequence[DGPlant],
    gains: FloatArray,
    T_s: float,
    ends: bool = True,
    inner: bool = True,
) -> FloatArray:
    """Spectral radius of the sampled loop (no sharing layer) at the two ends of every DG's
    envelope sector (all DGs at their low end, then all at their high end; with ``ends``),
    then at the envelope's inner corners (:attr:`~dcmg.design.local.DGPlant.envelope_corners_S`,
    when every DG has them; with ``inner``), which the oracle checks too."""
    slopes = []
    if ends:
        slopes += [[p.load_sector.low_S for p in plants], [p.load_sector.high_S for p in plants]]
    if inner and all(p.envelope_corners_S for p in plants):
        slopes += [list(c) for c in zip(*(p.envelope_corners_S for p in plants), strict=True)]
    out = []
    for end in slopes:
        conductance = np.array([p.Y_load_S for p in plants]) - np.array(end)
        net = build_linear_network(
            arrays.incidence,
            arrays.R_t_ohm,
            arrays.L_t_H,
            arrays.C_t_F,
            conductance,
            arrays.R_line_ohm,
            arrays.L_line_H,
            gains,
        )
        out.append(sampled_spectral_radius(net, T_s))
    return np.array(out)


def _worst_radii(arrays, plants, gains: FloatArray, T_s: float, period_factors) -> FloatArray:
    """:func:`vertex_radii`, the largest over the periods T_s × ``period_factors``; the inner
    corners only once both ends are stable at every period (they seldom decide, and a
    candidate that fails at an end needs no more)."""
    radii = np.max(
        [vertex_radii(arrays, plants, gains, T_s * f, inner=False) for f in period_factors], axis=0
    )
    if np.any(radii >= 1.0):
        return radii
    inner = [vertex_radii(arrays, plants, gains, T_s * f, ends=False) for f in period_factors]
    return np.concatenate([radii, np.max(inner, axis=0)]) if inner[0].size else radii


def choose_bandwidth(
    arrays: GridArrays,
    plants: Sequence[DGPlant],
    base: LocalOptions,
    T_s: float,
    period_factors: tuple[float, ...] = (1.0,),
) -> LocalOptions:
    """The options of the first candidate of :data:`BANDWIDTH_CANDIDATES` whose gains
    (placed for the envelope's worst corner) keep the sampled loop stable at both ends of
    the envelope, at every control period T_s × ``period_factors`` (the sampled
    certificate's range, :mod:`dcmg.design.sampled`).

    Raises
    ------
    InfeasibleDesign
        When no candidate does, naming the spectral radii found.
    """
    tried = []
    for candidate in BANDWIDTH_CANDIDATES:
        options = candidate_options(base, candidate)
        try:
            gains = np.vstack([place_gains(p, options) for p in plants])  # at the worst corner
        except InfeasibleDesign as exc:
            tried.append(f"ω_n = {options.natural_frequency_per_s:g} rad/s, ζ = {options.damping:g}: {exc}")
            continue
        radii = _worst_radii(arrays, plants, gains, T_s, period_factors)
        if np.all(radii < 1.0):
            return options
        tried.append(
            f"ω_n = {options.natural_frequency_per_s:g} rad/s, ζ = {options.damping:g}: sampled spectral "
            f"radius {radii[0]:.5f} (light loads), {radii[1]:.5f} (heavy loads)"
            + (f", {np.max(radii[2:]):.5f} (inner corners)" if radii.size > 2 else "")
            + ", expected < 1"
        )
    raise NoStableBandwidth(
        f"local gains: no bandwidth keeps the sampled loop at T_s = {T_s:g} s stable over the load "
        "envelope (narrow design.load_envelope or shorten the control period):\n  " + "\n  ".join(tried)
    )
