"""Microgrids written outside the project's generator design and certify (issue #16)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dcmg.design.certificate import certify
from dcmg.design.pipeline import run_design
from dcmg.errors import InfeasibleDesign
from dcmg.physics.grid import load_grid

GRIDS = Path(__file__).parent / "data" / "grids"


def test_tucci_style_grid_certifies_with_gains_fitted_to_its_lines() -> None:
    """Resistive µH lines and 2 mH filters: the layer must be ~10× softer than on the
    built-in grid (k_P = 5 V/pu, the old list's smallest, is unstable there at +600 1/s)."""
    result = run_design(load_grid(GRIDS / "tucci6.toml"))
    sec = result.secondary
    assert sec is not None
    assert sec.gains.k_P_V_per_pu < 5.0
    assert sec.sampled_decay_controllable_per_s < 0.0
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


@pytest.mark.slow
def test_radial_cable_feeder_certifies() -> None:
    """2–5 mH filters need dead-zone multipliers near 1e4, far above the built-in grid's."""
    result = run_design(load_grid(GRIDS / "radial10.toml"))
    assert result.secondary is not None
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


def test_stiff_ring_names_the_compositional_limit() -> None:
    """0.004–0.03 Ω lines cannot absorb the DGs' input-feedforward shortage (ν_V = −2 mΩ):
    the compositional network LMI is infeasible and says so (docs/theory.md §6.4)."""
    with pytest.raises(InfeasibleDesign, match="global LMI"):
        run_design(load_grid(GRIDS / "ring12.toml"))
