"""Microgrids written outside the project's generator design and certify (issue #16)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dcmg.contract.gainfile import decode, encode
from dcmg.design.export import gain_sets
from dcmg.design.pipeline import run_design
from dcmg.physics.grid import load_grid
from dcmg.simulation.certificate import certify

GRIDS = Path(__file__).parent / "data" / "grids"


def test_tucci_style_grid_certifies_with_gains_fitted_to_its_lines() -> None:
    """Resistive µH lines and 2 mH filters: the layer must be ~10× softer than on the
    built-in grid (k_P = 5 V/pu, the old list's smallest, is unstable there at +600 1/s).
    Its gain files are what a node takes (they were refused before: k_V > 0 and an 80 V
    converter limit beyond the wire's command range)."""
    result = run_design(load_grid(GRIDS / "tucci6.toml"))
    sec = result.secondary
    assert sec is not None
    assert sec.gains.k_P_V_per_pu < 5.0
    assert sec.sampled_decay_controllable_per_s < 0.0
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()
    # its gains have 0 < k_V < 1 (stiff filters); a node must take the files the designer writes
    written = gain_sets(result, cert)
    assert any(g.controller.k_V > 0 for g in written)
    assert [decode(encode(g)) for g in written] == list(written)
    # its 0–80 V converters saturate, as nodes command them, at the DBC's 65 V
    assert {g.limits.vsc_max_V for g in written} == {65.0}
    assert max(result.arrays.vsc_max_V) == 65.0
    assert any("designed as 0 … 65 V, the CAN command range" in w for w in result.warnings)


@pytest.mark.slow
def test_radial_cable_feeder_certifies() -> None:
    """2–5 mH filters need dead-zone multipliers near 1e4, far above the built-in grid's."""
    result = run_design(load_grid(GRIDS / "radial10.toml"))
    assert result.secondary is not None
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


@pytest.mark.slow
def test_stiff_ring_falls_back_to_the_whole_network_certificate_and_says_so() -> None:
    """0.004–0.03 Ω lines cannot absorb the DGs' input-feedforward shortage (ν_V = −2 mΩ):
    the compositional network LMI is infeasible, so the designer certifies the loop by the
    whole-loop storage instead and names that in its warnings (docs/theory.md §6.4)."""
    result = run_design(load_grid(GRIDS / "ring12.toml"))
    assert result.network_certificate == "whole-network"
    assert result.global_design.whole_network is not None
    assert any("compositional network LMI has no solution" in w for w in result.warnings)
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()
    assert any(c.name.startswith("whole-network LMI") for c in cert.checks)
