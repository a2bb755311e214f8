"""The whole-network certificate of the loop without the sharing layer, the designer's
fall-back when the compositional network LMI (:mod:`dcmg.design.network_lmi`) fails.

The compositional LMI needs every line to absorb its DGs' input-feedforward shortage; on a
stiff grid (mΩ lines) it cannot, although the loop is stable. This certificate uses one
full storage xᵀPx of every DG and line state with the S-procedure multipliers of the CPL
and dead-zone sectors over the load envelope (the sharing layer's certificate,
:func:`dcmg.design.secondary.certify_layer`, with no links), so it does not compose but it
does not need the per-channel indices either (docs/theory.md §6.4).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dcmg.design.extended import ExtendedNetwork, Performance, SecondaryGains, build_extended, classify_modes
from dcmg.design.local import DGPlant, LocalDesign
from dcmg.design.network_lmi import GlobalDesign
from dcmg.design.secondary import (
    THETA_LADDER,
    SecondaryDesign,
    _scaling,
    certify_storage,
    multiplier_shapes,
    scaled,
)
from dcmg.errors import InfeasibleDesign
from dcmg.physics.model import FloatArray

STATUS = "whole-network"
"""``GlobalDesign.status`` of a design certified by this module instead of the network LMI."""


def without_layer(net: ExtendedNetwork, weight_voltage: float) -> ExtendedNetwork:
    """The DG and line states of ``net`` only (no reference shift, no sharing filter), with
    the performance output z = q_V Ṽ of the network LMI."""
    keep = np.arange(net.layout.size)

    def rows(M: FloatArray) -> FloatArray:
        return M[keep]

    C_V = net.C_V[:, keep]
    return replace(
        net,
        n_phys=keep.size,
        links=(),
        A0=net.A0[np.ix_(keep, keep)],
        link_rows=np.zeros((keep.size, net.N)),
        Ku0=net.Ku0[:, keep],
        link_command=np.zeros((net.N, net.N)),
        B_q=rows(net.B_q),
        B_phi=rows(net.B_phi),
        B_w=rows(net.B_w),
        C_z=weight_voltage * C_V,
        C_V=C_V,
        C_y=net.C_y[:, keep],
        U=np.zeros((net.N, 0)),
    )


def no_layer_network(
    plants: tuple[DGPlant, ...],
    local: tuple[LocalDesign, ...],
    incidence: FloatArray,
    R_line_ohm: FloatArray,
    L_line_H: FloatArray,
    weight_voltage: float,
) -> ExtendedNetwork:
    """The networked loop of the local controllers alone (physical units)."""
    full = build_extended(
        plants, local, incidence, R_line_ohm, L_line_H, (), SecondaryGains(0.0, 0.0), Performance()
    )
    return without_layer(full, weight_voltage)


def certify_whole_network(net: ExtendedNetwork, theta_max: float) -> SecondaryDesign:
    """Storage, multipliers and L2 gain of the loop without the layer, at the largest
    dead-zone sector θ ≤ ``theta_max`` of :data:`THETA_LADDER` that has one.

    Raises
    ------
    InfeasibleDesign
        When no θ of the ladder has a storage.
    """
    model = scaled(net)
    a = np.zeros(0)
    thetas = (theta_max, *(t for t in THETA_LADDER if t < theta_max))
    found = certify_storage(model, a, thetas)
    if found is None:
        raise InfeasibleDesign(
            "whole-network certificate: no storage and multipliers certify the loop without the sharing "
            f"layer over the load envelope (dead-zone sector θ ∈ {thetas}, multiplier shapes "
            f"{[sh.name for sh in multiplier_shapes(model)]})"
        )
    (P, lam, tau, g), theta = found
    return SecondaryDesign(
        gains=SecondaryGains(0.0, 0.0),
        links=(),
        weights=a,
        gamma=float(np.sqrt(g)),
        communication_cost=0.0,
        P=P,
        lam=lam,
        tau=tau,
        theta=theta,
        performance=Performance(),
        modes=classify_modes(net, net.A_linear(a)),
        sampled_decay_per_s=float("nan"),
        sampled_decay_controllable_per_s=float("nan"),
        network=model,
        state_scale=_scaling(model),
    )


def whole_network_design(cert: SecondaryDesign, N: int, L: int) -> GlobalDesign:
    """A :class:`GlobalDesign` carrying the whole-network certificate (no consensus links)."""
    return GlobalDesign(
        consensus_gain=np.zeros((N, N)),
        links=(),
        gamma=cert.gamma,
        p=np.zeros(N),
        p_bar=np.zeros(L),
        Q=np.zeros((N, N)),
        communication_cost=0.0,
        status=STATUS,
        solve_time_s=0.0,
        whole_network=cert,
    )
