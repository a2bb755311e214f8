"""The networked model against hand-computed values for the default grid."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.physics.blocks import Layout, assemble
from dcmg.physics.grid import builtin_grid
from dcmg.physics.model import dg_matrices, grid_arrays, incidence_matrix, interconnection


def test_dg1_matrices_match_the_paper_definition():
    # Eq. (DG_Matrix_definition) for DG1: R_t = 0.0499977 Ω, L_t = 10.7169 mH,
    # C_t = 2.46729 mF, Z load 4.76188 Ω. Numbers worked out by hand:
    #   −Y/C = −1/(4.76188 · 0.00246729) = −85.1141 s⁻¹,  1/C = 405.303 F⁻¹,
    #   −1/L = −93.3106 H⁻¹,  −R/L = −4.66531 s⁻¹.
    m = dg_matrices(builtin_grid().dg[0], k_aw=0.25)
    expected_A = np.array(
        [
            [-85.1141, 405.303, 0.0],
            [-93.3106, -4.66531, 0.0],
            [1.0, 0.0, 0.0],
        ]
    )
    np.testing.assert_allclose(m.A, expected_A, rtol=1e-5)
    np.testing.assert_allclose(m.B, [[0.0], [93.3106], [0.0]], rtol=1e-5)
    np.testing.assert_allclose(m.B_aw, [[0.0], [93.3106], [-0.25]], rtol=1e-5)
    np.testing.assert_allclose(m.E, np.diag([405.303, 93.3106, 1.0]), rtol=1e-5)


def test_line_block_of_the_default_grid():
    # line 1: 0.0210746 Ω, 9.25598 mH: −R/L = −2.27686 s⁻¹, 1/L = 108.038 H⁻¹
    arr = grid_arrays(builtin_grid())
    lay = Layout.by_dg(arr.n_dg, arr.n_line)
    net = assemble(
        lay, arr.C_t_F, arr.L_t_H, arr.R_t_ohm, arr.Y_load_S, arr.incidence, arr.R_line_ohm, arr.L_line_H
    )
    row = lay.I_l[0]
    assert net.A[row, row] == pytest.approx(-2.27686, rel=1e-5)
    assert net.B_l[row, 0] == pytest.approx(108.038, rel=1e-5)
    # it runs from DG1 to DG3: +V_1/L and −V_3/L drive it
    assert net.A[row, lay.V[0]] == pytest.approx(108.038, rel=1e-5)
    assert net.A[row, lay.V[2]] == pytest.approx(-108.038, rel=1e-5)


def test_incidence_matrix_of_default_grid():
    # line 1: 1→3, line 2: 2→3, line 3: 2→4, line 4: 3→4
    expected = np.array(
        [
            [1, 0, 0, 0],
            [0, 1, 1, 0],
            [-1, -1, 0, 1],
            [0, 0, -1, -1],
        ],
        dtype=float,
    )
    np.testing.assert_array_equal(incidence_matrix(builtin_grid()), expected)


def test_interconnection_blocks():
    grid = builtin_grid()
    ic = interconnection(grid)
    assert ic.C_bar.shape == (12, 4) and ic.C.shape == (4, 12)
    # C = −C̄ᵀ C_t (paper, after Eq. ubar)
    np.testing.assert_allclose(ic.C, -ic.C_bar.T @ ic.C_t, atol=1e-12)
    # Block (3, 1): line 1 enters DG3, so C̄ row of V_3 is −(−1)/C_t,3 = +532.711
    assert ic.C_bar[6, 0] == pytest.approx(532.711, rel=1e-5)
    assert np.count_nonzero(ic.C_bar[1::3]) == 0 and np.count_nonzero(ic.C_bar[2::3]) == 0


def test_kcl_through_interconnection():
    """C̄ applied to line currents equals −(1/C_t)·(net current injected into the lines)."""
    grid = builtin_grid()
    ic = interconnection(grid)
    I_line = np.array([1.0, -2.0, 0.5, 3.0])
    injected = ic.incidence @ I_line  # I_i = Σ_l B_il I_l
    arr = grid_arrays(grid)
    np.testing.assert_allclose((ic.C_bar @ I_line)[0::3], -injected / arr.C_t_F)


def test_laplacian_is_a_weighted_laplacian():
    arr = grid_arrays(builtin_grid())
    Lap = arr.laplacian_S()
    np.testing.assert_allclose(Lap @ np.ones(4), 0.0, atol=1e-9)
    assert Lap[0, 0] == pytest.approx(1 / 0.0210746)
    assert Lap[0, 2] == pytest.approx(-1 / 0.0210746)
    eig = np.linalg.eigvalsh(Lap)
    assert eig[0] == pytest.approx(0.0, abs=1e-8) and eig[1] > 1.0  # connected
