"""The load envelope: gains placed for its worst corner, the sharing layer certified over it."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.design.envelope import (
    BANDWIDTH_CANDIDATES,
    candidate_options,
    envelope_corners,
    envelope_sector,
    vertex_radii,
)
from dcmg.design.export import gain_sets
from dcmg.design.local import place_gains
from dcmg.design.pipeline import local_options_for
from dcmg.design.sectors import CplSector
from dcmg.physics.scenario import load_scenario
from dcmg.simulation.certificate import certify
from dcmg.simulation.metrics import compute_metrics
from dcmg.simulation.reference import simulate
from tests.settling import assert_sharing_settles


def test_envelope_sector_adds_the_lost_impedance_load_and_scales_the_cpl():
    nominal = CplSector(low_S=0.010, high_S=0.012, band_V=(43.2, 52.8))
    s = envelope_sector(nominal, Y_load_S=0.2, impedance_min=0.25, power_min=0.5, power_max=2.0)
    assert s.low_S == pytest.approx(0.005)
    assert s.high_S == pytest.approx(0.75 * 0.2 + 0.024)
    assert s.band_V == nominal.band_V
    same = envelope_sector(nominal, Y_load_S=0.2, impedance_min=1.0, power_min=1.0, power_max=1.0)
    assert (same.low_S, same.high_S) == (nominal.low_S, nominal.high_S)
    with pytest.raises(ValueError, match="power_min ≤ 1 ≤ power_max"):
        envelope_sector(nominal, 0.2, impedance_min=0.0, power_min=0.0, power_max=0.9)


def test_envelope_corners_lie_inside_the_sector_and_are_its_other_corners():
    nominal = CplSector(low_S=0.010, high_S=0.012, band_V=(43.2, 52.8))
    slope = np.sqrt(0.010 * 0.012)
    light, loaded = envelope_corners(nominal, Y_load_S=0.2, impedance_min=0.25, power_min=0.5, power_max=2.0)
    assert light == pytest.approx(0.75 * 0.2 + 0.5 * slope)  # impedance down, CPLs at their least
    assert loaded == pytest.approx(2.0 * slope)  # impedance on, CPLs at their most
    s = envelope_sector(nominal, Y_load_S=0.2, impedance_min=0.25, power_min=0.5, power_max=2.0)
    assert s.low_S < light < s.high_S and s.low_S < loaded < s.high_S
    # no impedance load and no CPL: the net load conductance is zero, which the ends do not show
    assert envelope_corners(nominal, 0.2, 0.0, 0.0, 2.0)[0] == pytest.approx(0.2)


@pytest.fixture(scope="module")
def eight(generated_8dg):
    grid, result = generated_8dg
    return grid, result, certify(result, samples=4000)


@pytest.mark.xdist_group("generated_8dg")
def test_generated_grid_rejects_the_underdamped_loop_over_the_envelope(eight):
    """On the generated 8-DG grid the default voltage loop (ζ = 0.7), placed for the worst
    corner, is unstable in the sampled loop with every CPL doubled and no impedance load;
    the designer moves on to a candidate that is stable at both ends."""
    grid, result, _ = eight
    first = candidate_options(local_options_for(grid), BANDWIDTH_CANDIDATES[0])
    assert result.local_options.damping != first.damping
    T_s = grid.design.control_period_s
    bad = np.vstack([place_gains(p, first) for p in result.plants])  # placed for the worst corner
    assert vertex_radii(result.arrays, result.plants, bad, T_s)[1] > 1.0
    good = np.vstack([d.K for d in result.local])
    radii = vertex_radii(result.arrays, result.plants, good, T_s)
    assert radii.size == 4  # the sector's two ends and the envelope's two inner corners
    assert np.all(radii < 1.0)


@pytest.mark.xdist_group("generated_8dg")
def test_generated_grid_is_certified_over_the_envelope_and_shares_with_the_cpls_doubled(eight):
    grid, result, cert = eight
    assert cert.passed, [c.name for c in cert.failures()]
    assert any("heavy end of the load envelope" in c.name for c in cert.checks)
    assert 0.0 < result.secondary.theta <= result.local_options.saturation_theta
    metrics = compute_metrics(simulate(grid, gain_sets(result, cert), load_scenario("builtin:cpl_double")))
    assert_sharing_settles(metrics, result.secondary.sampled_decay_per_s)
    for w in metrics.windows:
        assert max(abs(d.steady_error_V) for d in w.dgs) < 0.15, w.label


@pytest.mark.xdist_group("generated_8dg")
def test_generated_grid_voltage_loops_hold_the_sampled_and_the_continuous_loop(eight):
    """The chosen voltage loops keep the sampled loop stable over T_s × 0.5 … 1.25 and the
    continuous-time loop Hurwitz at every envelope vertex. On this grid the list's first
    sampled-stable candidate (ω_n = 0.6 × the default) has a line resonance unstable at the
    heavy end in continuous time, where the layer's dissipation LMI is imposed, and the
    next faster one (0.8 ×) is unstable sampled at 1.25 T_s: ω_n is bisected between them."""
    from dcmg.design.envelope import bandwidth_trial, continuous_abscissa_per_s
    from dcmg.design.sampled import T_S_FACTORS

    grid, result, _ = eight
    T_s = grid.design.control_period_s
    gains = np.vstack([d.K for d in result.local])
    assert continuous_abscissa_per_s(result.arrays, result.plants, gains) < 0.0
    for f in T_S_FACTORS:
        assert np.all(vertex_radii(result.arrays, result.plants, gains, T_s * f) < 1.0), f
    base = local_options_for(grid)
    slow = bandwidth_trial(result.arrays, result.plants, base, (0.6, 1.0, 0.2), T_s, T_S_FACTORS)
    fast = bandwidth_trial(result.arrays, result.plants, base, (0.8, 1.0, 0.2), T_s, T_S_FACTORS)
    assert slow.sampled_stable and not slow.continuous_stable, slow.why
    assert fast.continuous_stable and not fast.sampled_stable, fast.why
    wn = result.local_options.natural_frequency_per_s
    assert slow.options.natural_frequency_per_s < wn < fast.options.natural_frequency_per_s
    assert not result.warnings, result.warnings
