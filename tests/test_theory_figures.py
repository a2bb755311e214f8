"""docs/theory.md's figures of the default design are the reference design's report.

The block between the ``<!-- figures: examples/paper_4dg/report.json … -->`` markers of §4.5
quotes the certificate of the reference design kept in the repository (``dcmg design --out
examples/paper_4dg``); this test reads every quoted figure and compares it with
``report.json`` at the precision printed. Regenerate the design and the block together.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
THEORY = ROOT / "docs" / "theory.md"
REPORT = ROOT / "examples" / "paper_4dg" / "report.json"
BLOCK = re.compile(r"<!-- figures: examples/paper_4dg/report\.json[^>]*-->\n(.*?)<!-- end figures -->", re.S)
NUMBER = r"([−+-]?[0-9.]+(?:e[−+-]?[0-9]+)?)"


def _block() -> str:
    found = BLOCK.search(THEORY.read_text(encoding="utf-8"))
    assert found, f"{THEORY}: expected a '<!-- figures: examples/paper_4dg/report.json -->' block"
    return " ".join(found.group(1).split())


def _quoted(pattern: str) -> str:
    text = _block()
    found = re.search(pattern.replace("{n}", NUMBER), text)
    assert found, f"{THEORY} §4.5: expected a figure matching {pattern!r} in: {text}"
    return found.group(1).replace("−", "-")


def _report() -> dict:
    return json.loads(REPORT.read_text(encoding="utf-8"))


def _digits(printed: str) -> int:
    """Decimal places of a printed number (of its mantissa for 1.3e-4)."""
    mantissa = printed.split("e")[0]
    return len(mantissa.split(".")[1]) if "." in mantissa else 0


def _same(printed: str, value: float, scale: float = 1.0) -> bool:
    if "e" in printed:
        exponent = int(printed.split("e")[1])
        return round(value / 10.0**exponent, _digits(printed)) == float(printed.split("e")[0])
    return round(value * scale, _digits(printed)) == float(printed)


def _certificate() -> dict:
    return _report()["certificate"]


FIGURES = {
    "γ": (r"γ = {n} \(bound\)", lambda: _report()["network"]["gamma"], 1.0),
    "H∞ norm": (r"H∞ norm {n}", lambda: _certificate()["hinf_norm"], 1.0),
    "worst sampled margin": (
        r"worst sampled margin {n}",
        lambda: _certificate()["worst_sampled_margin"],
        1.0,
    ),
    "largest stable period [ms]": (
        r"largest stable control period {n} ms",
        lambda: _certificate()["largest_stable_period_s"],
        1e3,
    ),
    "slowest pole": (r"slowest pole {n} 1/s", lambda: _certificate()["slowest_pole_per_s"], 1.0),
    "slowest movable mode": (
        r"slowest mode a controller moves {n} 1/s",
        lambda: _certificate()["slowest_controllable_pole_per_s"],
        1.0,
    ),
}


@pytest.mark.parametrize("name", sorted(FIGURES))
def test_each_quoted_figure_is_the_reports(name):
    pattern, value, scale = FIGURES[name]
    printed = _quoted(pattern)
    assert _same(printed, value(), scale), f"{name}: theory.md {printed}, report {value() * scale}"


def test_check_count_and_links_are_the_reports():
    checks = _certificate()["checks"]
    assert _certificate()["passed"] and all(c["passed"] for c in checks)
    assert int(_quoted(r"all {n} checks pass")) == len(checks)
    assert int(_quoted(r"{n} sharing links")) == len(_report()["sharing_layer"]["links"])
