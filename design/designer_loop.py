"""The designer's continuous-time loop as plain matrices, handed to an independent oracle.

The oracle (``dcmg.simulation.oracle``) compares this model with a numerical linearisation
of the code that runs; it reads only these fields and imports none of the builders. The
designer's model is the one its own checks use: the extended network with the sharing
layer (impedance loads in ``A``, the CPL as an input through ``B_i``), or the linear network
without it (the CPL as its tangent conductance −P/V_r² in ``A``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dcmg.design.extended import ExtendedNetwork, build_extended
from dcmg.design.linear import build_linear_network
from dcmg.design.pipeline import DesignResult
from dcmg.design.secondary import _scaling
from dcmg.physics.blocks import FloatArray, Layout


@dataclass(frozen=True)
class DesignerLoop:
    """ẋ = A x + B_u (u − ũ) + B_i w_v with ũ = K_u x, over x = [DG and line states, η]."""

    A: FloatArray
    """Closed loop with every local and sharing feedback, unsaturated [SI units]."""
    B_u: FloatArray
    """∂ẋ/∂u: the VSC command into the converter-current rows [1/H]."""
    B_i: FloatArray
    """∂ẋ/∂w_v: current injected at each PCC [1/F]."""
    K_u: FloatArray
    """N × n: the unsaturated command ũ = K_u x [V per state unit]."""
    layout: Layout
    """Where V, I_t, v and I_l sit among the first ``layout.size`` states."""
    U: FloatArray | None
    """ξ = U η for the sharing layer's integrals (None: no sharing layer, no η states)."""
    cpl_as_conductance: bool
    """True when ``A`` holds each CPL as its tangent conductance at V_r."""


_DG_FIELDS = ("R_t_ohm", "L_t_H", "C_t_F", "Y_load_S")


def designer_loop(result: DesignResult) -> DesignerLoop:
    """The designer's model of ``result``'s loop, built by the designer's own builders."""
    arr, sec = result.arrays, result.secondary
    if sec is None:
        # the DGs as the local designs saw them (result.plants), not the grid's own
        # numbers: a designer whose DG model is wrong must show here
        op, plants = result.operating_point, result.plants
        R_t, L_t, C_t, Y = (np.array([getattr(p, f) for p in plants]) for f in _DG_FIELDS)
        net = build_linear_network(
            arr.incidence,
            R_t,
            L_t,
            C_t,
            Y - arr.P_load_W / op.V_ref_V**2,
            arr.R_line_ohm,
            arr.L_line_H,
            np.vstack([d.K for d in result.local]),
        )
        N = arr.n_dg
        return DesignerLoop(net.A, net.B_u, net.B_w[:, :N], net.K, net.layout, None, True)
    ext = sec.network  # the model the sharing layer's LMI was solved on, in its scaled states
    t = _scaling(ext)
    T, Ti = np.diag(t), np.diag(1.0 / t)
    n = ext.n_phys
    B_u = (T @ ext.B_phi)[:n]
    B_u[ext.layout.v] = 0.0  # the anti-windup path is φ's, not the command's
    return DesignerLoop(
        A=(T @ ext.A(sec.weights) @ Ti)[:n, :n],
        B_u=B_u,
        B_i=(T @ ext.B_q)[:n],
        K_u=(ext.Ku(sec.weights) @ Ti)[:, :n],
        layout=ext.layout,
        U=ext.U,
        cpl_as_conductance=False,
    )


def rebuilt_network(result: DesignResult) -> ExtendedNetwork:
    """The loop with the sharing layer, built again by the designer's builder from the grid,
    the local designs and the layer's links and gains (physical units)."""
    sec, arr = result.secondary, result.arrays
    assert sec is not None
    return build_extended(
        result.plants,
        result.local,
        arr.incidence,
        arr.R_line_ohm,
        arr.L_line_H,
        sec.links,
        sec.gains,
        sec.performance,
    )
