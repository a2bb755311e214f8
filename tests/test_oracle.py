"""The oracle rebuilds the loop from the code that runs and holds the designer's model to it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import dcmg.design.extended as extended
from dcmg.design.designer_loop import designer_loop
from dcmg.design.extended import SecondaryGains
from dcmg.design.pipeline import DesignResult, run_design
from dcmg.design.secondary import scaled
from dcmg.physics.blocks import Network
from dcmg.physics.generate import random_grid
from dcmg.physics.grid import resolve_grid, with_design
from dcmg.simulation.certificate import certify
from dcmg.simulation.oracle import MODEL_TOLERANCE, oracle_checks, oracle_report


@pytest.fixture(scope="module")
def default_design() -> DesignResult:
    return run_design(resolve_grid("builtin:paper_4dg"))


def _model_check(checks):
    return next(c for c in checks if "designer's model vs" in c.name)


def test_the_designer_agrees_with_the_running_code(default_design: DesignResult) -> None:
    rep = oracle_report(default_design, designer_loop(default_design))
    assert set(rep.model_difference) >= {"plant Φ", "plant Γ_u", "command ũ", "sharing integral η̇"}
    assert rep.max_difference <= MODEL_TOLERANCE, rep.model_difference
    assert len(rep.corners) == 5  # nominal and the four envelope corners
    assert all(f.spectral_radius < 1.0 and f.lyapunov_contraction < 1.0 for f in rep.corners)
    assert all(np.isfinite(f.movable_decay_per_s) and f.movable_decay_per_s < 0 for f in rep.corners)


def test_the_certificate_runs_the_oracle(default_design: DesignResult) -> None:
    cert = certify(default_design, samples=2_000)
    names = [c.name for c in cert.checks if c.name.startswith("oracle:")]
    assert len(names) == 16, names  # model check + 3 per corner
    assert cert.passed, cert.failures()
    assert not any("equals the model rebuilt" in c.name for c in cert.checks)
    assert cert.model_difference <= MODEL_TOLERANCE


def _designed_on(result: DesignResult, gains: SecondaryGains | None = None) -> DesignResult:
    """``result`` with the sharing layer's model rebuilt by the designer's builder as it is
    now (patched by the caller), optionally with other gains (which the gain files carry)."""
    sec, arr = result.secondary, result.arrays
    assert sec is not None
    gains = gains or sec.gains
    net = extended.build_extended(
        result.plants, result.local, arr.incidence, arr.R_line_ohm, arr.L_line_H, sec.links, gains
    )
    return dataclasses.replace(result, secondary=dataclasses.replace(sec, network=scaled(net), gains=gains))


def test_a_wrong_line_sign_in_the_designer_is_caught(
    default_design: DesignResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The designer's builder flips line 1's current in the PCC equations only (a sign
    error the plant, which assembles its own model, does not share)."""
    real = extended.assemble

    def wrong(layout, *args) -> Network:
        net = real(layout, *args)
        A = net.A.copy()
        A[layout.V, layout.I_l[0]] *= -1.0
        return dataclasses.replace(net, A=A)

    monkeypatch.setattr(extended, "assemble", wrong)
    result = _designed_on(default_design)
    check = _model_check(oracle_checks(result, designer_loop(result)))
    assert not check.passed
    assert check.value > 1e-3
    assert "plant Φ" in check.detail


def test_gain_files_other_than_the_designed_model_are_caught(default_design: DesignResult) -> None:
    """The nodes get sharing gains twice those the model was designed with (plausible
    values: only the comparison with the designed model can see it)."""
    sec = default_design.secondary
    assert sec is not None
    flipped = dataclasses.replace(
        sec.gains, k_P_V_per_pu=2 * sec.gains.k_P_V_per_pu, k_I_V_per_pu_s=2 * sec.gains.k_I_V_per_pu_s
    )
    result = dataclasses.replace(default_design, secondary=dataclasses.replace(sec, gains=flipped))
    check = _model_check(oracle_checks(result, designer_loop(result)))
    assert not check.passed, check
    assert "command" in check.detail or "integr" in check.detail


def test_an_unstable_sampled_loop_fails_the_oracle(default_design: DesignResult) -> None:
    """Sharing gains 30× the designed ones: designer and nodes agree on the model, and the
    sampled loop the oracle rebuilds diverges."""
    sec = default_design.secondary
    assert sec is not None
    loud = dataclasses.replace(
        sec.gains, k_P_V_per_pu=30 * sec.gains.k_P_V_per_pu, k_I_V_per_pu_s=30 * sec.gains.k_I_V_per_pu_s
    )
    result = _designed_on(default_design, loud)
    checks = oracle_checks(result, designer_loop(result))
    assert _model_check(checks).passed
    radius = [c for c in checks if "spectral radius" in c.name]
    assert any(not c.passed and c.value > 1.0 for c in radius), radius


def test_the_linear_model_without_a_sharing_layer_agrees() -> None:
    grid = with_design(random_grid(4, seed=3), sharing_layer=False)
    result = run_design(grid)
    assert result.secondary is None
    rep = oracle_report(result, designer_loop(result))
    assert rep.max_difference <= MODEL_TOLERANCE, rep.model_difference
    assert "sharing integral η̇" not in rep.model_difference
    assert all(f.spectral_radius < 1.0 for f in rep.corners)
