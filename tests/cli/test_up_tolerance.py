"""`dcmg up --max-missed`: a run whose missed plus late commands exceed the share exits 1."""

from __future__ import annotations

from types import SimpleNamespace

from dcmg.cli.up import _tolerance
from dcmg.runtime.run_result import PlantReport


def _result(missed: int, late: int):
    plant = PlantReport(ticks=1000, wall_s=1.0, missed_commands=missed, late_commands=late)
    return SimpleNamespace(plant=plant, grid=SimpleNamespace(n_dg=4))


def test_misses_above_the_tolerance_exit_1(capsys):
    assert _tolerance(_result(3, 2), 0.001) == 1  # 5 of 4000 = 0.125 %
    assert "0.125 % of 4000, above the tolerance of 0.1 %" in capsys.readouterr().out


def test_misses_within_the_tolerance_or_without_one_exit_0():
    assert _tolerance(_result(2, 2), 0.001) == 0
    assert _tolerance(_result(400, 0), None) == 0
