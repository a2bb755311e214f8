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
from dataclasses import dataclass

import numpy as np

from dcmg.design.linear import LinearNetwork, build_linear_network, sampled_spectral_radius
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


def _vertex_networks(
    arrays: GridArrays, plants: Sequence[DGPlant], gains: FloatArray, ends: bool, inner: bool
) -> list[LinearNetwork]:
    """The linear loop (no sharing layer) at the two ends of every DG's envelope sector (all
    DGs at their low end, then all at their high end; with ``ends``), then at the envelope's
    inner corners (:attr:`~dcmg.design.local.DGPlant.envelope_corners_S`, when every DG has
    them; with ``inner``), which the oracle checks too."""
    slopes = []
    if ends:
        slopes += [[p.load_sector.low_S for p in plants], [p.load_sector.high_S for p in plants]]
    if inner and all(p.envelope_corners_S for p in plants):
        slopes += [list(c) for c in zip(*(p.envelope_corners_S for p in plants), strict=True)]
    Y_load_S = np.array([p.Y_load_S for p in plants])
    return [
        build_linear_network(
            arrays.incidence,
            arrays.R_t_ohm,
            arrays.L_t_H,
            arrays.C_t_F,
            Y_load_S - np.array(end),
            arrays.R_line_ohm,
            arrays.L_line_H,
            gains,
        )
        for end in slopes
    ]


def vertex_radii(
    arrays: GridArrays,
    plants: Sequence[DGPlant],
    gains: FloatArray,
    T_s: float,
    ends: bool = True,
    inner: bool = True,
) -> FloatArray:
    """Spectral radius of the sampled loop (no sharing layer) at the vertices of
    :func:`_vertex_networks`: the sector's two ends, then the envelope's inner corners."""
    return np.array(
        [sampled_spectral_radius(net, T_s) for net in _vertex_networks(arrays, plants, gains, ends, inner)]
    )


def continuous_abscissa_per_s(arrays: GridArrays, plants: Sequence[DGPlant], gains: FloatArray) -> float:
    """Largest real part [1/s] of the continuous-time loop (no sharing layer) over the
    vertices of :func:`_vertex_networks`: the loop the network LMI and the layer's
    dissipation LMI certify, which must be Hurwitz wherever they are imposed."""
    return max(
        float(np.linalg.eigvals(net.A).real.max())
        for net in _vertex_networks(arrays, plants, gains, True, True)
    )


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


@dataclass(frozen=True)
class BandwidthTrial:
    """One voltage-loop bandwidth tried by :func:`choose_bandwidth`."""

    options: LocalOptions
    sampled_stable: bool
    """The sampled loop is stable at every vertex and control period asked."""
    continuous_stable: bool
    """The continuous-time loop is Hurwitz at every vertex."""
    why: str
    """What failed, for the error message ("" when both hold)."""

    @property
    def passed(self) -> bool:
        return self.sampled_stable and self.continuous_stable


def bandwidth_trial(
    arrays: GridArrays,
    plants: Sequence[DGPlant],
    base: LocalOptions,
    candidate: tuple[float, float, float],
    T_s: float,
    period_factors: tuple[float, ...],
) -> BandwidthTrial:
    """Place the gains of ``candidate`` (at the envelope's worst corner) and check both loops."""
    options = candidate_options(base, candidate)
    name = f"ω_n = {options.natural_frequency_per_s:.4g} rad/s, ζ = {options.damping:g}"
    try:
        gains = np.vstack([place_gains(p, options) for p in plants])
    except InfeasibleDesign as exc:
        return BandwidthTrial(options, False, False, f"{name}: {exc}")
    radii = _worst_radii(arrays, plants, gains, T_s, period_factors)
    sampled = bool(np.all(radii < 1.0))
    abscissa = continuous_abscissa_per_s(arrays, plants, gains)
    why = []
    if not sampled:
        why.append(
            f"sampled spectral radius {radii[0]:.5f} (light loads), {radii[1]:.5f} (heavy loads)"
            + (f", {np.max(radii[2:]):.5f} (inner corners)" if radii.size > 2 else "")
            + ", expected < 1"
        )
    if abscissa >= 0.0:
        why.append(
            f"continuous-time loop unstable at an envelope vertex (pole {abscissa:+.4g} 1/s, expected < 0)"
        )
    return BandwidthTrial(options, sampled, abscissa < 0.0, f"{name}: " + "; ".join(why) if why else "")


BISECT_SHAPES: tuple[tuple[float, float], ...] = ((1.0, 0.2), (1.2, 0.1), (1.2, 0.2), (1.0, 0.1))
"""(ζ, ω_i share of ω_n) whose ω_n is bisected between two neighbours of
:data:`BANDWIDTH_CANDIDATES` when none of the list holds both loops (:func:`choose_bandwidth`)."""
BISECT_STEPS = 5
"""Halvings of the ω_n bracket per shape: the bracket 0.6 … 0.8 to 0.006 of the default ω_n."""


def _bracket(trials: list[BandwidthTrial], base: LocalOptions) -> tuple[float, float] | None:
    """(slow, fast) ω_n shares of the default between which to bisect, read off the list's
    trials of the first shape of :data:`BISECT_SHAPES` (the list's own ω_n ladder): the
    fastest that holds only the sampled loop and the slowest faster one that holds only the
    continuous one; None when the ladder shows no such pair. The other shapes start from
    the same bracket (each midpoint is classified again at its own shape)."""
    damping, integral_share = BISECT_SHAPES[0]
    share = lambda t: t.options.natural_frequency_per_s / base.natural_frequency_per_s  # noqa: E731
    ladder = [
        t
        for t in trials
        if np.isclose(t.options.damping, damping)
        and np.isclose(t.options.integral_pole_per_s, integral_share * t.options.natural_frequency_per_s)
    ]
    slow = [share(t) for t in ladder if t.sampled_stable and not t.continuous_stable]
    if not slow:
        return None
    fast = [share(t) for t in ladder if t.continuous_stable and not t.sampled_stable and share(t) > max(slow)]
    return (max(slow), min(fast)) if fast else None


def _bisect_shape(arrays, plants, base, shape, bracket, T_s, period_factors, trials) -> LocalOptions | None:
    """The first bisection point of ω_n in ``bracket`` at ``shape`` that holds both loops."""
    slow, fast = bracket
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (slow + fast)
        trial = bandwidth_trial(arrays, plants, base, (mid, *shape), T_s, period_factors)
        trials.append(trial)
        if trial.passed:
            return trial.options
        if trial.sampled_stable:  # too slow for the continuous loop
            slow = mid
        elif trial.continuous_stable:  # too fast for the sampling
            fast = mid
        else:
            return None
    return None


def choose_bandwidth(
    arrays: GridArrays,
    plants: Sequence[DGPlant],
    base: LocalOptions,
    T_s: float,
    period_factors: tuple[float, ...] = (1.0,),
) -> LocalOptions:
    """The voltage-loop bandwidth whose gains (placed for the envelope's worst corner) keep
    the sampled loop stable at every vertex of the envelope and every control period
    T_s × ``period_factors`` (the sampled certificate's range, :mod:`dcmg.design.sampled`),
    and the continuous-time loop Hurwitz at the same vertices (the network LMI and the
    sharing layer's dissipation LMI are continuous-time: where that loop is unstable they
    have no solution, whatever the layer's gains).

    The first candidate of :data:`BANDWIDTH_CANDIDATES` that holds both; else, when the list
    brackets a window (a slower candidate held only the sampled loop, a faster one only the
    continuous one), ω_n bisected in it for each shape of :data:`BISECT_SHAPES`; else the
    first candidate that holds the sampled loop (the continuous certificates then fail at the
    heavy end and the pipeline backs off). Measured on the generated 8-DG grid (seed 1), the
    list's ω_n = 150 rad/s held the sampled loop over T_s × 0.5 … 1.25 but its
    continuous-time loop had a pole at +2.88 1/s (a 94 Hz line resonance at the heavy end)
    and 200 rad/s was unstable sampled at 1.25 T_s; 175 rad/s holds both.

    Raises
    ------
    NoStableBandwidth
        When no candidate holds even the sampled loop, naming what each one found.
    """
    trials: list[BandwidthTrial] = []
    for candidate in BANDWIDTH_CANDIDATES:
        trials.append(bandwidth_trial(arrays, plants, base, candidate, T_s, period_factors))
        if trials[-1].passed:
            return trials[-1].options
    bracket = _bracket(trials, base)
    for shape in BISECT_SHAPES if bracket is not None else ():
        found = _bisect_shape(arrays, plants, base, shape, bracket, T_s, period_factors, trials)
        if found is not None:
            return found
    sampled = next((t for t in trials if t.sampled_stable), None)
    if sampled is not None:
        return sampled.options
    raise NoStableBandwidth(
        f"local gains: no bandwidth keeps the sampled loop at T_s = {T_s:g} s stable over the load "
        "envelope (narrow design.load_envelope or shorten the control period):\n  "
        + "\n  ".join(t.why for t in trials)
    )
