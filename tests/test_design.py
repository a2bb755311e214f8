"""The default designer: certified on real grids, and the certificate catches broken designs."""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest

from dcmg.design.certificate import require
from dcmg.design.linear import sampled_spectral_radius
from dcmg.design.lines import line_indices, line_lmi_matrix
from dcmg.design.local import place_gains, plant_matrices
from dcmg.design.pipeline import run_design
from dcmg.errors import CertificateError
from dcmg.physics.generate import random_grid
from dcmg.simulation.certificate import certify

SAMPLES = 20_000


@pytest.fixture(scope="module")
def certified(default_design):
    """The session's default design (tests/conftest.py) and its certificate at SAMPLES."""
    return default_design, certify(default_design, samples=SAMPLES)


def test_default_grid_is_certified(certified):
    result, cert = certified
    assert cert.passed, [c.name for c in cert.failures()]
    assert cert.slowest_pole_per_s < 0
    assert cert.hinf_norm <= cert.gamma
    assert cert.largest_stable_period_s > result.grid.design.control_period_s
    # Every DG: positive output index on the line port, small shortage on it.
    for d in result.local:
        assert d.rho[0] > 0.05
        assert -0.01 < d.nu[0] < 0
        assert d.K_aw > 0


def test_poles_are_where_they_were_placed(certified):
    result, _ = certified
    opts = result.local_options
    wn, z, wi = opts.natural_frequency_per_s, opts.damping, opts.integral_pole_per_s
    wanted = np.sort_complex(
        np.array([-wi, -z * wn + 1j * wn * np.sqrt(1 - z**2), -z * wn - 1j * wn * np.sqrt(1 - z**2)])
    )
    for plant, d in zip(result.plants, result.local, strict=True):
        A, _, B = plant_matrices(plant, plant.load_sector.high_S)  # the envelope's worst corner
        # the characteristic polynomial: a double pole (ζ = 1) is ill-conditioned as eigenvalues
        got = np.poly(A + B @ d.K[None, :])
        np.testing.assert_allclose(got, np.real(np.poly(wanted)), rtol=1e-8)
        assert np.array_equal(place_gains(plant, opts), d.K)


def test_certificate_rejects_sign_flipped_gains(certified):
    result, _ = certified
    flipped = tuple(dataclasses.replace(d, K=-d.K) for d in result.local)
    broken = dataclasses.replace(result, local=flipped)
    cert = certify(broken, samples=SAMPLES)
    assert not cert.passed
    names = " ".join(c.name for c in cert.failures())
    assert "local LMI" in names and "closed loop" in names
    with pytest.raises(CertificateError, match="failed its independent certificate"):
        require(cert)


def test_certificate_rejects_optimistic_indices(certified):
    result, _ = certified
    optimistic = tuple(dataclasses.replace(d, rho=d.rho * np.array([5.0, 1.0])) for d in result.local)
    cert = certify(dataclasses.replace(result, local=optimistic), samples=SAMPLES)
    failed = [c.name for c in cert.failures()]
    # Five times the line-port index is claimed for every DG: the LMI re-check and the
    # independent sampled dissipation inequality must each refuse every one of them.
    for plant in result.plants:
        mine = [n for n in failed if n.startswith(f"{plant.name}:")]
        assert any("local LMI" in n for n in mine), (plant.name, failed)
        assert any("sampled dissipation" in n for n in mine), (plant.name, failed)


def test_certificate_rejects_an_optimistic_gamma(certified):
    result, _ = certified
    glob = dataclasses.replace(result.global_design, gamma=result.global_design.gamma / 10)
    cert = certify(dataclasses.replace(result, global_design=glob), samples=SAMPLES)
    assert any("network LMI" in c.name for c in cert.failures())


@pytest.mark.parametrize("nu", [0.0, -0.01, -1.0, -30.0])
def test_line_indices_are_the_front_of_the_lemma(nu):
    R, L = 0.0210746, 0.00925598
    ind = line_indices(R, L, nu)
    assert ind.rho_ohm == pytest.approx(R + R**2 * abs(nu))
    assert np.linalg.eigvalsh(line_lmi_matrix(R, L, ind)).min() >= -1e-12
    # Oracle: maximise ρ̄ over the storage P̄ with an SDP solver.
    P = cp.Variable()
    rho = cp.Variable()
    M = cp.bmat([[2 * P * R / L - rho, 0.5 - P / L], [0.5 - P / L, -nu]])
    prob = cp.Problem(cp.Maximize(rho), [(M + M.T) / 2 >> 0, P >= 0])
    prob.solve(solver="CLARABEL")
    assert rho.value == pytest.approx(ind.rho_ohm, rel=1e-5, abs=1e-7)


def test_sampled_data_loop_loses_stability_at_long_periods(certified):
    from dcmg.design.linear import build_linear_network
    from dcmg.simulation.certificate import build, local_sampled_radius

    result, cert = certified
    run = build(result)
    T_s = result.grid.design.control_period_s
    assert local_sampled_radius(run, T_s) < 1
    assert local_sampled_radius(run, 3 * cert.largest_stable_period_s) > 1
    # the designer's own sampled model agrees with the one rebuilt from the running code
    arr, op = result.arrays, result.operating_point
    net = build_linear_network(
        arr.incidence,
        arr.R_t_ohm,
        arr.L_t_H,
        arr.C_t_F,
        arr.Y_load_S - arr.P_load_W / op.V_ref_V**2,
        arr.R_line_ohm,
        arr.L_line_H,
        np.vstack([d.K for d in result.local]),
    )
    for T in (T_s, cert.largest_stable_period_s):
        assert sampled_spectral_radius(net, T) == pytest.approx(local_sampled_radius(run, T), rel=1e-6)


def test_generated_8dg_grid_is_certified():
    result = run_design(random_grid(8, seed=2))
    cert = certify(result, samples=5_000)
    assert cert.passed, [c.name for c in cert.failures()]


def test_network_lmi_solves_beyond_forty_dgs():
    """Regression: a bound on the *sum* of the storage multipliers made the network LMI
    infeasible beyond ~40 DGs (each multiplier needs 14 … 17). Each is bounded on its own."""
    from dcmg.design.network_lmi import global_lmi_matrix
    from dcmg.physics.grid import with_design

    grid = with_design(random_grid(48, seed=1), sharing_layer=False)
    result = run_design(grid)
    glob = result.global_design
    assert glob.p.sum() + glob.p_bar.sum() > 1e3  # the old normalisation could not hold it
    assert np.linalg.eigvalsh(global_lmi_matrix(result.network, result.global_options, glob)).min() > 0


def _search_log(result):
    """(DG, K_aw, status, slack) of every saturated local solve when the DGs are designed again."""
    import dcmg.design.local as local

    log = []
    solve = local._AntiWindupLmis.solve

    def spy(self, K_aw, rho_target):
        out = solve(self, K_aw, rho_target)
        log.append((self.dg.name, K_aw, out[0], out[1]))
        return out

    local._AntiWindupLmis.solve = spy
    try:
        again = [local.design_local(p, result.local_options) for p in result.plants]
    finally:
        local._AntiWindupLmis.solve = solve
    return again, log


def test_local_solves_are_optimal_and_decided_far_from_the_threshold(default_design):
    """Issue #16: every saturated local solve of the built-in grid was 'optimal_inaccurate' and
    K_aw was decided by eigenvalue checks at the 1e-6 level, so another CPU picked other gains.
    Now each solve must be 'optimal', no slack may lie near the acceptance threshold ε, and the
    same gains come out again."""
    from dcmg.design.local import design_margins, local_lmi_matrix, local_lmi_violation

    result = default_design
    again, log = _search_log(result)
    eps = result.local_options.margin
    assert log and all(status == "optimal" for _, _, status, _ in log), log
    # 0.1 ε = 1e-6: a hundred times what Clarabel's 1e-8 tolerances leave on the slack
    assert all(abs(slack - eps) > 0.1 * eps for *_, slack in log), log
    for plant, d, d2 in zip(result.plants, result.local, again, strict=True):
        assert d2.K_aw == d.K_aw and np.array_equal(d2.K, d.K)
        violation = local_lmi_violation(plant, d, result.local_options)
        # accepted at LMI ≼ −diag(m), checked at −½ diag(m): the point clears the check by
        # about the other half (not by a share of ‖M‖: without the consensus credit the DC
        # steady state bounds every storage's strictness, docs/theory.md §4.3.2)
        assert -violation >= 0.4 * design_margins(plant, d, result.local_options).min(), (
            plant.name,
            violation,
        )
        assert (
            np.linalg.eigvalsh(local_lmi_matrix(plant, d, plant.cpl.high_S, result.local_options)).max() < 0
        )


def test_the_dead_zone_scaling_is_a_congruence(default_design):
    """Scaling the dead-zone row (and τ with it) must not change what is certified: the LMI
    assembled with s_φ = 1 has the same inertia at the design's point."""
    from unittest import mock

    import dcmg.design.local as local

    result = default_design
    for plant, d in zip(result.plants, result.local, strict=True):
        M = local.local_lmi_matrix(plant, d, plant.cpl.high_S, result.local_options)
        with mock.patch.object(local, "dead_zone_scale", return_value=1.0):
            M1 = local.local_lmi_matrix(plant, d, plant.cpl.high_S, result.local_options)
        s = local.dead_zone_scale(d.K, result.local_options)
        assert s > 1.0
        S = np.diag([*np.ones(M.shape[0] - 1), s])  # the dead-zone row is the last
        np.testing.assert_allclose(S @ M1 @ S, M, rtol=1e-12, atol=1e-15)


def test_the_dense_solver_fallback_is_kept_for_small_networks() -> None:
    # measured: the dense fallback took 230 s on a 32-DG network LMI whose sparse settings
    # each stopped on a numerical error in 0.2 s; beyond DENSE_FALLBACK_MAX_DGS it is skipped
    import cvxpy as cp

    from dcmg.design import network_lmi

    x = cp.Variable()
    problem = cp.Problem(cp.Minimize(x), [x >= 1])
    tried: list[dict] = []

    def failing(**settings):
        tried.append({k: v for k, v in settings.items() if k != "solver"})
        raise cp.SolverError("numerical error")

    problem.solve = failing
    assert network_lmi._solve_robustly(problem, "CLARABEL", dense=False) == "solver_error"
    assert all(t.get("chordal_decomposition_enable", True) for t in tried) and len(tried) == 3
    tried.clear()
    assert network_lmi._solve_robustly(problem, "CLARABEL", dense=True) == "solver_error"
    assert tried[-1] == {"chordal_decomposition_enable": False}
