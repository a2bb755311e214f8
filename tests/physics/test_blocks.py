"""The block assembly against a 2-DG / 1-line grid worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.physics.blocks import Layout, assemble, closed_loop, local_controllers

# DG1: C_t = 0.5 F, L_t = 0.1 H, R_t = 1 Ω, g = 2 S; DG2: 0.25 F, 0.2 H, 2 Ω, 4 S;
# one line from DG1 to DG2: R = 3 Ω, L = 0.5 H.
C_T, L_T, R_T, G = [0.5, 0.25], [0.1, 0.2], [1.0, 2.0], [2.0, 4.0]
INCIDENCE = np.array([[1.0], [-1.0]])
R_LINE, L_LINE = [3.0], [0.5]


def network(layout: Layout):
    return assemble(layout, C_T, L_T, R_T, G, INCIDENCE, R_LINE, L_LINE)


def test_plant_order_by_hand():
    net = network(Layout.by_signal(2, 1))
    # rows/cols: V1, V2, I_t1, I_t2, I_l
    #   V̇1 = (−2 V1 + I_t1 − I_l)/0.5,   V̇2 = (−4 V2 + I_t2 + I_l)/0.25
    #   İ_t1 = (−V1 − I_t1 + u1)/0.1,    İ_t2 = (−V2 − 2 I_t2 + u2)/0.2
    #   İ_l = (V1 − V2 − 3 I_l)/0.5
    expected = np.array(
        [
            [-4.0, 0.0, 2.0, 0.0, -2.0],
            [0.0, -16.0, 0.0, 4.0, 4.0],
            [-10.0, 0.0, -10.0, 0.0, 0.0],
            [0.0, -5.0, 0.0, -10.0, 0.0],
            [2.0, -2.0, 0.0, 0.0, -6.0],
        ]
    )
    np.testing.assert_array_equal(net.A, expected)
    np.testing.assert_array_equal(net.B_u, [[0, 0], [0, 0], [10, 0], [0, 5], [0, 0]])
    np.testing.assert_array_equal(net.B_i, [[2, 0], [0, 4], [0, 0], [0, 0], [0, 0]])
    np.testing.assert_array_equal(net.B_l, [[0], [0], [0], [0], [2]])
    np.testing.assert_array_equal(net.C_V @ np.arange(5.0), [0.0, 1.0])
    np.testing.assert_array_equal(net.C_I @ np.arange(5.0), [2.0, 3.0])


def test_designer_order_is_a_permutation_plus_the_integrators():
    by_signal, by_dg = network(Layout.by_signal(2, 1)), network(Layout.by_dg(2, 1))
    lay = by_dg.layout
    assert lay.size == 7 and list(lay.V) == [0, 3] and list(lay.v) == [2, 5] and list(lay.I_l) == [6]
    perm = np.concatenate([lay.V, lay.I_t, lay.I_l])  # by-signal state k sits at perm[k]
    np.testing.assert_array_equal(by_dg.A[np.ix_(perm, perm)], by_signal.A)
    np.testing.assert_array_equal(by_dg.B_u[perm], by_signal.B_u)
    # v̇_i = V_i and nothing else; nothing reads v in the open loop
    np.testing.assert_array_equal(by_dg.A[lay.v], [[1, 0, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0, 0]])
    assert not by_dg.A[:, lay.v].any()
    np.testing.assert_array_equal(lay.physical, [0, 1, 3, 4, 6])


def test_local_controllers_by_hand():
    net = network(Layout.by_dg(2, 1))
    gains = np.array([[-0.5, -3.0, -80.0], [0.25, -1.0, -40.0]])
    ctrl = local_controllers(net, gains, np.array([0.5, 2.0]))
    np.testing.assert_array_equal(ctrl.K[0], [-0.5, -3.0, -80.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ctrl.K[1], [0, 0, 0, 0.25, -1.0, -40.0, 0])
    np.testing.assert_array_equal(ctrl.D_delta, np.diag([0.5, -0.25]))
    # δ: −k_V/L_t into İ_t, −1 into v̇;  φ: 1/L_t into İ_t, −K_aw into v̇
    np.testing.assert_array_equal(ctrl.B_delta[:, 0], [0, 5.0, -1.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(ctrl.B_delta[:, 1], [0, 0, 0, 0, -1.25, -1.0, 0])
    np.testing.assert_array_equal(ctrl.B_phi[:, 0], [0, 10.0, -0.5, 0, 0, 0, 0])
    np.testing.assert_array_equal(ctrl.B_phi[:, 1], [0, 0, 0, 0, 5.0, -2.0, 0])
    # İ_t1 = (−V1 − I_t1 + ũ1)/0.1 with ũ1 = −0.5 V1 − 3 I_t1 − 80 v1
    np.testing.assert_array_equal(closed_loop(net, ctrl)[1], [-15.0, -40.0, -800.0, 0, 0, 0, 0])


def test_controllers_need_the_integrators():
    with pytest.raises(ValueError, match="expected a layout with 2 integrators, found 0"):
        local_controllers(network(Layout.by_signal(2, 1)), np.zeros((2, 3)), np.zeros(2))
