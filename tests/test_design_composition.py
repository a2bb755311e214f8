"""The compositional certificate sums exactly the supplies the local LMIs proved (issue #16,
docs/theory.md §4.3.2): no DG supply term is a credit the network LMI does not pay."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dcmg.design.local import (
    PORT_SCALE,
    RHO_G,
    LocalOptions,
    _time_scaling,
    dc_strictness_bound,
    design_local,
    local_lmi_matrix,
    plant_matrices,
    time_scale_per_s,
)
from dcmg.design.network_lmi import GlobalOptions, design_global, global_lmi_matrix, pays_y_s
from dcmg.errors import InfeasibleDesign
from dcmg.simulation.certificate import build, certify, network_checks


def test_default_local_supplies_have_no_consensus_term(default_design):
    """Without the consensus channel (the default) u_G = 0 and each DG is certified for
    s_V(ι, Ṽ) alone: the local LMI has no u_G row and no y_s term, so the network LMI that
    drops the y_s rows drops nothing the locals assumed."""
    result = default_design
    assert not result.global_options.consensus
    for plant, d in zip(result.plants, result.local, strict=True):
        assert not d.consensus_port and d.ports == 1
        assert d.rho[1] == 0.0 and d.nu[1] == 0.0
        assert local_lmi_matrix(plant, d, plant.cpl.high_S, result.local_options).shape == (5, 5)
    assert not pays_y_s(result.network, result.global_options)


@pytest.fixture(scope="module")
def credited(default_design):
    """The default grid's DGs certified the old way: with the consensus port and its fixed
    credit ρ_G = −10³ V/pu (Ṡ ≤ s_V + |ρ_G| y_s²), composed without the consensus channel."""
    result = default_design
    opts = dataclasses.replace(result.local_options, consensus_port=True)
    local = tuple(design_local(p, opts) for p in result.plants)
    net = dataclasses.replace(result.network, dg=local)
    return result, opts, local, net


def test_a_consensus_credit_without_the_channel_is_not_composed(credited):
    """Counterexample to the old composition: the credited local designs certify (each local
    LMI holds, with K_aw,0), yet nothing in the network pays |ρ_G| y_s². The network LMI
    keeps the y_s rows, so it has no solution; the old one dropped them and certified γ."""
    result, opts, local, net = credited
    assert all(d.rho[1] == RHO_G for d in local)
    assert pays_y_s(net, result.global_options)
    with pytest.raises(InfeasibleDesign, match="global LMI"):
        design_global(net, result.global_options)
    # The independent certificate refuses the old composition: with the default design's
    # multipliers and γ the assembled network LMI has the unpaid y_s diagonal −p|ρ_G| < 0.
    broken = dataclasses.replace(result, local=local, network=net, local_options=opts)
    M = global_lmi_matrix(net, result.global_options, result.global_design)
    N, L = net.incidence.shape
    assert M.shape[0] == 3 * N + 2 * L  # v = [Ṽ, y_s, Ĩ, w_v, w̄]: the y_s rows are there
    ys = np.arange(N, 2 * N)
    np.testing.assert_allclose(np.diag(M)[ys], result.global_design.p * RHO_G)
    lmi, weights = network_checks(build(broken))
    assert lmi.name == "network LMI λ_max" and not lmi.passed and lmi.value > 0
    assert weights.passed  # the multipliers are the default design's, all positive


def test_the_consensus_channel_needs_the_consensus_port(default_design):
    result = default_design
    with pytest.raises(InfeasibleDesign, match="consensus port"):
        design_global(result.network, GlobalOptions(consensus=True))


def test_the_dc_steady_state_bounds_the_strictness_of_every_storage(default_design):
    """At the DC steady state of a constant ι the form equals −s(ι, y_ss) whatever the
    storage, τ or K_aw (ẋ = 0, Ṽ = 0 by integral action): the bound the state-row margins
    are taken from. Without the consensus credit it is |ν_V| ι² / ω_b."""
    result = default_design
    opts = result.local_options
    w = time_scale_per_s(opts)
    T = _time_scaling(opts)
    for plant, d in zip(result.plants, result.local, strict=True):
        for gamma in (plant.cpl.low_S, plant.cpl.high_S):
            A, b, B = plant_matrices(plant, gamma)
            x_ss = -np.linalg.solve(A + B @ d.K[None, :], b)[:, 0] * PORT_SCALE[0]
            v = np.concatenate([T @ x_ss, [1.0], [0.0]])
            M = local_lmi_matrix(plant, d, gamma, opts)
            supply = abs(d.nu[0]) * PORT_SCALE[0] ** 2 / w
            assert v @ M @ v == pytest.approx(-supply, rel=1e-6)
        bound = dc_strictness_bound(plant, d.K, opts, d.nu[:1], d.rho[:1])
        assert 0 < bound < opts.margin  # the uniform ε of the credited LMI is out of reach


def test_certificate_samples_no_consensus_input_without_the_port(default_design):
    """The sampled dissipation check draws u_G only for designs that certify the port: a
    design without it claims nothing for u_G ≠ 0."""
    cert = certify(default_design, samples=5_000)
    assert cert.passed, [c.name for c in cert.failures()]
    assert all(c.passed for c in cert.checks if "DC consistency" in c.name)


def test_local_options_default_to_no_consensus_port():
    assert LocalOptions().consensus_port is False
    assert GlobalOptions().consensus is False
