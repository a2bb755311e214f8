"""`dcmg up --max-missed-pct`: a run whose missed commands exceed the share is out of tolerance."""

from __future__ import annotations

from types import SimpleNamespace

from dcmg.runtime.run_result import PlantReport, Tolerances, tolerance_violations


def _result(missed: int, late: int):
    plant = PlantReport(ticks=1000, wall_s=1.0, missed_commands=missed, late_commands=late)
    return SimpleNamespace(plant=plant, grid=SimpleNamespace(n_dg=4), nodes=(), supervision=None)


def test_misses_above_the_tolerance_are_named():
    (line,) = tolerance_violations(_result(5, 2), Tolerances(max_missed_share=0.001))
    assert line == "5 of 4000 commands missed (0.12 %); expected at most 0.1 %"


def test_misses_within_the_tolerance_pass_and_late_commands_are_not_misses():
    assert tolerance_violations(_result(4, 400), Tolerances(max_missed_share=0.001)) == ()
    assert _result(4, 400).plant.deadline_misses == 404
