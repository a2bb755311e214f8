"""The models assembled for the plant, the designer and the paper agree with each other."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import block_diag, expm

from dcmg.design.extended import SecondaryGains, build_extended
from dcmg.design.linear import build_linear_network
from dcmg.design.local import LocalDesign, LocalOptions, default_anti_windup, place_gains, plant_matrices
from dcmg.design.pipeline import dg_plants
from dcmg.physics.grid import builtin_grid
from dcmg.physics.model import dg_matrices, grid_arrays, interconnection
from dcmg.physics.operating_point import solve_operating_point
from dcmg.physics.plant import Plant


@pytest.fixture(scope="module")
def grid():
    return builtin_grid()


@pytest.fixture(scope="module")
def arrays(grid):
    return grid_arrays(grid)


@pytest.fixture(scope="module")
def op(grid, arrays):
    return solve_operating_point(arrays, grid.voltage.min_V, grid.voltage.max_V)


def designer_network(arrays, op, gains):
    """The designer's linear network, CPL at its slope −P/V_r² at the operating point."""
    conductance = arrays.Y_load_S - arrays.P_load_W / op.V_ref_V**2
    return build_linear_network(
        arrays.incidence,
        arrays.R_t_ohm,
        arrays.L_t_H,
        arrays.C_t_F,
        conductance,
        arrays.R_line_ohm,
        arrays.L_line_H,
        gains,
    )


def to_plant_order(net):
    """Indices of the plant's states [V, I_t, I_l] in the designer's layout."""
    lay = net.layout
    return np.concatenate([lay.V, lay.I_t, lay.I_l])


def plant_one_period_jacobian(arrays, op, period_s: float, substeps: int, step: float = 1e-6):
    """∂x⁺/∂x of the plant's one-period map at the DC steady state (central differences)."""
    plant = Plant(arrays, period_s, substeps=substeps)
    loads, topo = plant.nominal_loads(), plant.full_topology()
    x0 = plant.dc_steady_state(op.V_ref_V, loads)
    u = x0.V_V + arrays.R_t_ohm * x0.I_t_A  # the command that holds it
    lay = plant.layout
    base = x0.vector(lay)
    J = np.zeros((lay.size, lay.size))
    for k in range(lay.size):
        ends = []
        for sign in (1.0, -1.0):
            x = base.copy()
            x[k] += sign * step
            nxt, _ = plant.advance(type(x0).from_vector(x, lay), u, loads, topo)
            ends.append(nxt.vector(lay))
        J[:, k] = (ends[0] - ends[1]) / (2 * step)
    return J


def test_plant_linearisation_is_the_designers_network_without_controller(arrays, op):
    net = designer_network(arrays, op, np.zeros((arrays.n_dg, 3)))
    phys = to_plant_order(net)
    T_s = 1e-3
    expected = expm(T_s * net.A_open[np.ix_(phys, phys)])
    scale = np.abs(expected).max()
    # the plant holds the CPL current over each sub-step, a first-order error in h: it must
    # shrink like 1/substeps towards the designer's linearisation
    err = [np.abs(plant_one_period_jacobian(arrays, op, T_s, m) - expected).max() / scale for m in (8, 64)]
    assert err[1] < 2e-4  # measured 8.7e-5 at 64 sub-steps
    assert err[1] < err[0] / 6


def test_plant_linear_part_is_the_designers_network_with_impedance_loads_only(arrays):
    net = build_linear_network(
        arrays.incidence,
        arrays.R_t_ohm,
        arrays.L_t_H,
        arrays.C_t_F,
        arrays.Y_load_S,
        arrays.R_line_ohm,
        arrays.L_line_H,
        np.zeros((arrays.n_dg, 3)),
    )
    phys = to_plant_order(net)
    plant = Plant(arrays, 1e-3)
    Phi, _ = plant.discretisation(plant.nominal_loads(), plant.full_topology())
    np.testing.assert_allclose(Phi, expm(0.25e-3 * net.A_open[np.ix_(phys, phys)]), rtol=0, atol=1e-12)


def test_paper_matrices_are_the_designers_open_loop(grid, arrays):
    net = build_linear_network(
        arrays.incidence,
        arrays.R_t_ohm,
        arrays.L_t_H,
        arrays.C_t_F,
        arrays.Y_load_S,
        arrays.R_line_ohm,
        arrays.L_line_H,
        np.zeros((arrays.n_dg, 3)),
    )
    lay = net.layout
    dg, lines = lay.dg_states, lay.I_l
    ic = interconnection(grid)
    np.testing.assert_array_equal(
        net.A_open[np.ix_(dg, dg)], block_diag(*(dg_matrices(d).A for d in grid.dg))
    )
    np.testing.assert_array_equal(net.A_open[np.ix_(dg, lines)], ic.C_bar)
    np.testing.assert_allclose(net.A_open[np.ix_(lines, dg)], ic.C / arrays.L_line_H[:, None], rtol=1e-15)
    np.testing.assert_allclose(ic.C, -ic.C_bar.T @ ic.C_t, rtol=1e-15)  # the paper's C = −C̄ᵀ C_t


def local_designs(plants):
    out = []
    for p in plants:
        K = place_gains(p, LocalOptions())
        K_aw = default_anti_windup(K, LocalOptions())
        one = np.ones(1)
        out.append(LocalDesign(p.name, K, K_aw, np.eye(3), one, one, 0.0, 0.75, 1.0, one, 0.0))
    return tuple(out)


def test_local_and_extended_models_are_blocks_of_the_linear_network(grid, arrays, op):
    plants = dg_plants(grid, arrays, op)
    local = local_designs(plants)
    gains = np.vstack([d.K for d in local])
    slope = arrays.P_load_W / op.V_ref_V**2
    net = designer_network(arrays, op, gains)
    lay = net.layout
    for i, (p, d) in enumerate(zip(plants, local, strict=True)):
        A, b_iota, B = plant_matrices(p, slope[i])
        own = np.array([lay.V[i], lay.I_t[i], lay.v[i]])
        np.testing.assert_allclose(net.A[np.ix_(own, own)], A + B @ d.K[None, :], rtol=1e-14)
        np.testing.assert_array_equal(net.B_w[own, i], b_iota[:, 0])
    ext = build_extended(
        plants,
        local,
        arrays.incidence,
        arrays.R_line_ohm,
        arrays.L_line_H,
        ((0, 1), (1, 2)),
        SecondaryGains(10.0, 100.0),
    )
    nx = lay.size
    no_links = ext.A_linear(np.zeros(2), slope)
    np.testing.assert_allclose(no_links[:nx, :nx], net.A, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(ext.B_w[:nx], net.B_w)
    np.testing.assert_array_equal(ext.Ku0[:, :nx], net.K)
