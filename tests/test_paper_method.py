"""--method paper: the printed LMIs are run and their failure is reported, stage by stage."""

from __future__ import annotations

import json

import pytest

from dcmg.cli import main
from dcmg.design.paper import run_paper
from dcmg.physics.grid import builtin_grid


@pytest.fixture(scope="module")
def report():
    return run_paper(builtin_grid(), solvers=("CLARABEL", "SCS"))


def test_printed_local_lmi_gives_no_valid_point(report):
    local = [o for o in report.outcomes if o.stage == "local"]
    assert len(local) == 4 * 3 * 2  # DGs × μ values × solvers
    # No returned point satisfies the printed LMI: either no point, or one that violates it.
    assert all(o.min_eig is None or o.min_eig < -1e-6 for o in local)
    # SCS's "optimal_inaccurate" answers are not solutions (negative minimum eigenvalue).
    assert any(o.solver == "SCS" and o.min_eig is not None and o.min_eig < -0.1 for o in local)


def test_slack_hides_an_indefinite_global_lmi(report):
    assert report.gamma_with_slack is not None
    assert report.min_eig_W < 0
    assert not report.certified
    assert any("W + S > 0 does not imply W ≻ 0" in e for e in report.explanation)
    assert any(e.startswith("line 1: R_l = 0.0211 Ω") for e in report.explanation)


def test_cli_reports_failure_and_writes_no_gains(tmp_path, capsys):
    status = main(["design", "--method", "paper", "--out", str(tmp_path), "--quiet"])
    assert status == 2
    captured = capsys.readouterr()
    assert "error: the paper's method as printed produced no certified design" in captured.err
    assert "stage" in captured.out and "why:" in captured.out
    assert [p.name for p in tmp_path.iterdir()] == ["paper_report.json"]
    data = json.loads((tmp_path / "paper_report.json").read_text())
    assert data["certified"] is False


def test_schur_constraint_bounds_nothing_and_unified_lmi_fails(report):
    schur = [o for o in report.outcomes if o.stage == "schur"]
    assert [o.status for o in schur] == ["unbounded", "unbounded"]
    unified = [o for o in report.outcomes if o.stage == "unified"]
    assert len(unified) == 1 and unified[0].status != "optimal"
