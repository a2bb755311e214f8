"""The certificate holds the designer to the code that runs (issue #16, "an oracle that shares
nothing with the designer"): its numerical linearisation agrees with the designer's model
on every generated family, and a designer whose own model is wrong is refused."""

from __future__ import annotations

import dataclasses
import math

import pytest

import dcmg.design.pipeline as pipeline
from dcmg.design.export import gain_sets
from dcmg.physics.generate import GenerateOptions, random_grid
from dcmg.physics.grid import resolve_grid, with_design
from dcmg.simulation.certificate import build, certify
from dcmg.simulation.oracle import MODEL_TOLERANCE, oracle_report

FAMILIES = [
    pytest.param(GenerateOptions(), id="meshed"),
    pytest.param(GenerateOptions(family="radial", lines="cable", rating_spread=5.0), id="radial"),
    pytest.param(
        GenerateOptions(family="ring", lines="lv", rating_spread=10.0, vsc_headroom=0.25), id="ring"
    ),
    pytest.param(GenerateOptions(family="mesh", lines="stiff", rating_spread=10.0), id="mesh"),
]


@pytest.mark.parametrize("options", FAMILIES)
def test_the_linearised_running_code_is_the_designers_model(options: GenerateOptions) -> None:
    """One 6-DG grid per family: the designer's model equals the linearisation of the plant
    step and the law kernel to 1e-6 relative, and the certificate built on that
    linearisation passes (the stiff mesh through the whole-network fall-back)."""
    result = pipeline.run_design(random_grid(6, seed=1, options=options))
    rep = oracle_report(result, result.designer_model)
    assert rep.max_difference <= MODEL_TOLERANCE, rep.model_difference
    cert = certify(result, samples=2_000)
    assert cert.passed, cert.failures()
    assert cert.model_difference == pytest.approx(rep.max_difference)
    run = build(result)
    assert run.step_residual <= 1e-6  # the vector field the checks use is the plant step's
    # gain files can be written: with the whole-network fall-back and a layer on top the
    # network's γ is infinite, and the files carry the layer's γ, which bounds that loop
    gammas = {g.certificate.gamma for g in gain_sets(result, cert)}
    if options.lines == "stiff":
        assert result.network_certificate == "whole-network"
        assert result.secondary is not None and cert.gamma == math.inf
        assert gammas == {cert.sharing_gamma} and math.isfinite(cert.sharing_gamma)
    else:
        assert gammas == {cert.gamma} and math.isfinite(cert.gamma)


@pytest.mark.parametrize("layer", [True, False], ids=["with-layer", "no-layer"])
def test_a_designer_with_a_wrong_capacitance_is_refused(monkeypatch: pytest.MonkeyPatch, layer: bool) -> None:
    """The designer's DG model (and only it) holds DG1's capacitance 1.5× too large; the
    design goes through on that model, and the certificate refuses it by name: the plant
    that runs has the grid's capacitance."""
    real = pipeline.dg_plants

    def wrong(*args, **kwargs):
        plants = real(*args, **kwargs)
        return (dataclasses.replace(plants[0], C_t_F=1.5 * plants[0].C_t_F), *plants[1:])

    monkeypatch.setattr(pipeline, "dg_plants", wrong)
    result = pipeline.run_design(with_design(resolve_grid("builtin:paper_4dg"), sharing_layer=layer))
    assert (result.secondary is not None) == layer
    assert result.plants[0].C_t_F == pytest.approx(1.5 * result.arrays.C_t_F[0])
    cert = certify(result, samples=5_000)
    failed = {c.name for c in cert.failures()}
    assert "oracle: designer's model vs the linearised running code, max relative difference" in failed
    assert "DG1: local LMI λ_max" in failed
    assert "DG1: sampled dissipation (true CPL and dead-zone)" in failed
    assert not any(name.startswith(("DG2", "DG3", "DG4")) for name in failed), failed


def test_a_storage_with_a_negative_weight_or_line_storage_is_refused(default_design) -> None:
    """The compositional storage Σ p S + Σ p̄ S̄ is a storage only with every weight and
    every line storage positive: a design whose weight p₁ or line 1's storage is flipped is
    refused by name, and the untouched design passes those checks."""
    names = ("network weights min(p, p̄)", f"line 1 ({default_design.grid.line[0].name}): storage P")
    assert not {c.name for c in certify(default_design, samples=500).failures()} & set(names)
    g = default_design.global_design
    p = g.p.copy()
    p[0] = -p[0]
    flipped_weight = dataclasses.replace(default_design, global_design=dataclasses.replace(g, p=p))
    assert names[0] in {c.name for c in certify(flipped_weight, samples=500).failures()}
    lines = (
        dataclasses.replace(default_design.lines[0], storage=-default_design.lines[0].storage),
        *default_design.lines[1:],
    )
    flipped_line = dataclasses.replace(default_design, lines=lines)
    assert names[1] in {c.name for c in certify(flipped_line, samples=500).failures()}


def test_a_vector_field_with_the_cpl_sign_flipped_is_refused(
    monkeypatch: pytest.MonkeyPatch, default_design
) -> None:
    """The certificate linearises the plant's vector field, CPL included; the CPL term is
    held against the plant step itself (its exponential Euler sub-steps rebuilt from the
    vector field), so a vector field whose CPL current has the wrong sign is refused by
    name while the step is untouched."""
    from dcmg.physics.plant import Loads, Plant
    from dcmg.simulation import certificate

    name = "running plant: its step with CPLs vs the exponential Euler step of its vector field, relative"
    assert certificate.build(default_design).cpl_residual <= certificate.CPL_TOLERANCE
    real = Plant.vector_field

    def flipped(self, state, command_V, loads, topo=None, disturbance_A=None):
        wrong = Loads(loads.Y_S, loads.I_A, -loads.P_W)
        return real(self, state, command_V, wrong, topo, disturbance_A)

    monkeypatch.setattr(Plant, "vector_field", flipped)
    assert certificate.build(default_design).cpl_residual > 1.0
    assert name in {c.name for c in certify(default_design, samples=500).failures()}


def test_the_cpl_check_holds_on_a_grid_without_cpls() -> None:
    """Zero constant-power loads are a valid grid: the CPL check then sees only the
    differences' rounding, and the design certifies (the check once divided by zero)."""
    from dcmg.simulation import certificate

    grid = resolve_grid("builtin:paper_4dg")
    dgs = [d.model_copy(update={"load": d.load.model_copy(update={"P_W": 0.0})}) for d in grid.dg]
    no_cpl = grid.model_copy(update={"dg": type(grid.dg)(dgs)})
    result = pipeline.run_design(with_design(no_cpl, sharing_layer=False))
    assert certificate.build(result).cpl_residual <= certificate.CPL_TOLERANCE
