"""Numerical proofs of the paper errata E16–E20 (docs/theory.md §2)."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.design.linear import build_linear_network
from dcmg.design.pipeline import OBJECTIVES, operating_point
from dcmg.physics.grid import builtin_grid
from dcmg.physics.model import grid_arrays


def kappa(v_min: float, v_max: float) -> float:
    """κ = ((V_max² + V_min²) / (2 V_max V_min))² of the printed local LMI (E16)."""
    return ((v_max**2 + v_min**2) / (2 * v_max * v_min)) ** 2


@pytest.mark.parametrize("band", [(45.6, 50.4), (40.0, 56.0), (47.9, 48.1), (10.0, 80.0)])
def test_printed_local_lmi_minor_is_positive_for_every_storage(band) -> None:
    """E16: the 2×2 minor on the integrator and λ rows needs κ p₃² + 2 p₃ + 1 ≤ 0; with
    κ > 1 the quadratic has no real root, so no p₃ makes it hold (any grid, any band)."""
    k = kappa(*band)
    assert k > 1.0
    p3 = np.concatenate([-np.logspace(-6, 6, 20_001), np.logspace(-6, 6, 20_001), [0.0, -1.0 / k]])
    worst = float(np.min(k * p3**2 + 2 * p3 + 1))
    assert worst > 0.0
    assert worst == pytest.approx(1.0 - 1.0 / k, rel=1e-6)  # the minimum, at p₃ = −1/κ


def test_scripts_objective_reproduces_the_authors_equilibrium() -> None:
    """E20: the authors' scripts weigh 0.1·I_s²; their equilibrium on the default grid is
    V_r = 47.9956, 48.0068, 47.9973, 47.9994 V, which the printed objective misses."""
    grid = builtin_grid()
    arrays = grid_arrays(grid)
    names = tuple(d.name for d in grid.dg)
    scripts = operating_point(grid, arrays, names, "scripts").V_ref_V
    printed = operating_point(grid, arrays, names, "printed").V_ref_V
    assert np.round(scripts, 4).tolist() == [47.9956, 48.0068, 47.9973, 47.9994]
    assert np.max(np.abs(printed - scripts)) > 1e-4
    assert OBJECTIVES["scripts"] == (0.1, 2.0)


def test_unknown_objective_is_named() -> None:
    grid = builtin_grid()
    with pytest.raises(ValueError, match="objective: expected one of"):
        operating_point(grid, grid_arrays(grid), (), "fancy")


def test_consensus_on_the_command_cannot_change_steady_state_sharing() -> None:
    """E19: with integral voltage action every PCC voltage returns to its reference, so the
    steady-state currents are set by the references and the loads whatever is added to the
    command: a consensus term k Σ (y_i − y_j) on u leaves them unchanged."""
    grid = builtin_grid()
    arr = grid_arrays(grid)
    gains = np.array([[-2.0, -1.0, -400.0]] * grid.n_dg)
    net = build_linear_network(
        arr.incidence, arr.R_t_ohm, arr.L_t_H, arr.C_t_F, arr.Y_load_S, arr.R_line_ohm, arr.L_line_H, gains
    )
    lay = net.layout
    N = grid.n_dg
    C_y = np.zeros((N, net.A.shape[0]))
    C_y[np.arange(N), lay.I_t] = 1.0 / arr.rated_current_A
    lap = N * np.eye(N) - np.ones((N, N))
    w = np.random.default_rng(1).standard_normal(net.B_w.shape[1])
    currents = []
    for k in (0.0, 0.5, 2.0):
        A = net.A - net.B_u @ (k * lap @ C_y)
        assert np.max(np.linalg.eigvals(A).real) < 0
        x = np.linalg.solve(A, -net.B_w @ w)
        assert np.allclose(x[lay.V], 0.0, atol=1e-9)
        currents.append(x[lay.I_t])
    assert np.allclose(currents[1], currents[0], rtol=1e-9, atol=1e-9)
    assert np.allclose(currents[2], currents[0], rtol=1e-9, atol=1e-9)
