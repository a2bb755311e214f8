"""The control law's parts: the local loop alone (droop baseline) and the hot swap's inverse."""

from __future__ import annotations

import dataclasses

import pytest

from dcmg.firmware_sim.control_law import LawParams, LawState, bumpless_state, local_step, step
from tests.firmware_sim.conftest import make_gains


def test_local_step_is_the_law_without_consensus_tracking_the_given_shift():
    """With no links, the full law tracks V_r + ξ (clipped): the local loop given the same
    shift computes the same numbers, bit for bit."""
    params = dataclasses.replace(LawParams.from_gains(make_gains()), neighbour_gains=(), secondary_gains=())
    state = LawState(integrator_Vs=0.012, xi_V=0.7)
    full, full_next = step(params, state, 47.8, 13.1, {})
    local, local_next = local_step(params, state, 47.8, 13.1, 0.7)
    assert (local.command_V, local.unlimited_V, local.u_L_V) == (full.command_V, full.unlimited_V, full.u_L_V)
    assert local_next.integrator_Vs == full_next.integrator_Vs
    assert local_next.xi_V == 0.7 and local.u_G_V == 0.0


def test_local_step_is_not_bounded_by_the_sharing_layers_limit():
    """The droop reference may move further than the sharing layer's δ limit."""
    params = LawParams.from_gains(make_gains(neighbours=()))
    far = 3 * params.secondary_limit_V
    near, _ = local_step(params, LawState(), 48.0, 12.8, params.secondary_limit_V)
    out, _ = local_step(params, LawState(), 48.0, 12.8, far)
    # e = V − (V_r + shift): the voltage term moves by k_V per volt of shift
    assert out.u_L_V - near.u_L_V == pytest.approx(-params.k_V * (far - params.secondary_limit_V), rel=1e-9)


def test_bumpless_state_makes_the_new_gains_continue_the_local_command():
    old = LawParams.from_gains(make_gains(neighbours=()))
    new = dataclasses.replace(old, k_V=-0.8, k_I_per_s=-60.0, k_C_ohm=-2.0)
    state = LawState(integrator_Vs=-0.004, xi_V=0.3)
    V, I = 47.93, 13.4
    before, _ = step(old, state, V, I, {})
    swapped = bumpless_state(new, state, V, I, before.unlimited_V - before.u_G_V)
    after, _ = step(new, swapped, V, I, {})
    assert swapped.xi_V == state.xi_V
    assert after.unlimited_V == pytest.approx(before.unlimited_V, abs=1e-9)
    assert swapped.integrator_Vs != pytest.approx(state.integrator_Vs)  # the state did change


def test_bumpless_state_without_integral_action_starts_afresh():
    new = dataclasses.replace(LawParams.from_gains(make_gains()), k_I_per_s=0.0)
    assert bumpless_state(new, LawState(integrator_Vs=1.0, xi_V=0.2), 48.0, 12.8, 49.0) == LawState()
