"""Th. "Equilibrium": residual, bounds, named infeasibility, and agreement with a generic NLP."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

from dcmg.errors import InfeasibleOperatingPoint
from dcmg.physics.generate import random_grid
from dcmg.physics.grid import builtin_grid
from dcmg.physics.model import grid_arrays
from dcmg.physics.operating_point import solve_operating_point, solve_voltages

BAND = (45.6, 50.4)


def _check_point(arr, op):
    lap = arr.laplacian_S()
    kcl = (lap + np.diag(arr.Y_load_S)) @ op.V_ref_V + arr.I_load_A + arr.P_load_W / op.V_ref_V
    np.testing.assert_allclose(kcl, arr.rated_current_A * op.sharing_ratio, atol=1e-9)
    assert op.residual_A < 1e-9
    assert np.all(op.V_ref_V >= BAND[0] - 1e-12) and np.all(op.V_ref_V <= BAND[1] + 1e-12)
    assert 0.0 <= op.sharing_ratio <= 1.0
    np.testing.assert_allclose(op.u_S_V, op.V_ref_V + arr.R_t_ohm * arr.rated_current_A * op.sharing_ratio)
    assert np.all(op.u_S_V <= arr.vsc_max_V) and np.all(op.u_S_V >= arr.vsc_min_V)
    np.testing.assert_allclose(op.I_line_A, arr.incidence.T @ op.V_ref_V / arr.R_line_ohm)


def test_default_grid_operating_point():
    arr = grid_arrays(builtin_grid())
    op = solve_operating_point(arr, *BAND)
    _check_point(arr, op)
    # Close to the 48 V wish everywhere, with ~87 % loading of every DG.
    assert np.max(np.abs(op.V_ref_V - 48.0)) < 0.01
    assert op.sharing_ratio == pytest.approx(0.8684, abs=1e-3)


def test_agrees_with_a_generic_nlp():
    """Oracle: SLSQP on the paper's NLP as stated (V_r and I_s free, equality constraint)."""
    arr = grid_arrays(builtin_grid())
    op = solve_operating_point(arr, *BAND, weight_sharing=1e-3)
    lap = arr.laplacian_S() + np.diag(arr.Y_load_S)

    def eq(z):
        v, s = z[:-1], z[-1]
        return arr.rated_current_A * s - lap @ v - arr.I_load_A - arr.P_load_W / v

    def obj(z):
        return np.sum((z[:-1] - 48.0) ** 2) + 1e-3 * z[-1]

    z0 = np.r_[np.full(4, 48.0), 0.8]
    res = minimize(
        obj,
        z0,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": eq}],
        bounds=[BAND] * 4 + [(0, 1)],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    # SLSQP stalls at its iteration limit on this badly scaled problem; its point is
    # still the reference: ours must be at least as good.
    assert op.objective <= res.fun + 1e-9
    np.testing.assert_allclose(op.V_ref_V, res.x[:-1], atol=1e-4)


def test_resolve_for_new_loads():
    arr = grid_arrays(builtin_grid())
    heavier = dataclasses.replace(arr, P_load_W=2 * arr.P_load_W)
    op0 = solve_operating_point(arr, *BAND)
    op1 = solve_operating_point(heavier, *BAND)
    _check_point(heavier, op1)
    assert op1.sharing_ratio > op0.sharing_ratio


@pytest.mark.parametrize("n", [8, 16, 64])
def test_generated_grids(n):
    arr = grid_arrays(random_grid(n, seed=3))
    _check_point(arr, solve_operating_point(arr, *BAND))


def test_overload_is_named():
    arr = grid_arrays(builtin_grid())
    huge = dataclasses.replace(arr, I_load_A=arr.I_load_A * 8)
    with pytest.raises(InfeasibleOperatingPoint, match=r"loads exceed what the DGs can carry at full rating"):
        solve_operating_point(huge, *BAND)


def test_vsc_limit_is_named():
    arr = grid_arrays(builtin_grid())
    tight = dataclasses.replace(arr, vsc_max_V=np.array([60.0, 45.9, 60.0, 60.0]))
    with pytest.raises(InfeasibleOperatingPoint, match=r"DG at index 2: VSC command ≤ 45.9 V conflicts with"):
        solve_operating_point(tight, *BAND, dg_names=None)


def test_voltage_band_is_named():
    arr = grid_arrays(builtin_grid())
    with pytest.raises(InfeasibleOperatingPoint, match=r"V_r ≤ 48.001 V conflicts with .*V_r ≥ 47.999 V"):
        solve_operating_point(arr, 47.999, 48.001, dg_names=("DG1", "DG2", "DG3", "DG4"))


def test_voltage_collapse_is_reported():
    arr = grid_arrays(builtin_grid())
    collapsing = dataclasses.replace(arr, P_load_W=arr.P_load_W * 400)
    with pytest.raises(InfeasibleOperatingPoint):
        solve_voltages(collapsing, 0.5)


def test_cpl_dominated_loads_fall_back_to_the_generic_nlp():
    """Without impedance loads the CPLs dominate; voltages no longer rise with I_s."""
    arr = grid_arrays(builtin_grid())
    cpl_only = dataclasses.replace(arr, Y_load_S=np.zeros(4), P_load_W=2 * arr.P_load_W)
    op = solve_operating_point(cpl_only, *BAND)
    _check_point(cpl_only, op)
    assert op.interval_limits == ("generic NLP", "generic NLP")


def test_current_loads_only_fix_the_sharing_ratio_by_kcl():
    arr = grid_arrays(builtin_grid())
    only_i = dataclasses.replace(arr, Y_load_S=np.zeros(4), P_load_W=np.zeros(4))
    op = solve_operating_point(only_i, *BAND)
    assert op.sharing_ratio == pytest.approx(arr.I_load_A.sum() / arr.rated_current_A.sum())
    assert op.residual_A < 1e-9
