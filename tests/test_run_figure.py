"""run.png is readable: one legend naming every kind of line, the band visible, events
labelled, and per window a panel on the mV scale where regulation can be seen."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest

from dcmg.physics.grid import builtin_grid
from dcmg.physics.scenario import load_scenario
from dcmg.simulation.metrics import window_bounds
from dcmg.simulation.plots import run_figure, run_plot
from dcmg.simulation.reference import simulate


@pytest.fixture(scope="module")
def result(default_gain_sets):
    return simulate(builtin_grid(), default_gain_sets, load_scenario("builtin:paper_10s"))


@pytest.fixture
def figure(result):
    fig = run_plot(result, "paper_4dg: paper_10s")
    yield fig
    plt.close(fig)


def test_one_legend_names_the_dgs_the_band_the_limits_and_the_events(figure):
    assert len(figure.legends) == 1
    labels = [t.get_text() for t in figure.legends[0].get_texts()]
    assert labels[:4] == ["DG1", "DG2", "DG3", "DG4"]
    assert {"V_ref", "certified band 45.6–50.4 V", "VSC limits", "scenario event", "a VSC saturated"} <= set(
        labels
    )


def test_the_band_is_visible_and_every_event_labelled(figure, result):
    voltage = figure.axes[0]
    band = next(p for p in voltage.patches if p.get_label().startswith("certified band"))
    assert band.get_alpha() >= 0.15
    events = sorted({k for k, _ in result.traces.event_ticks if k > 0})
    assert [t.get_text() for t in voltage.texts] == [f"E{n + 1}" for n in range(len(events))]


def test_each_window_has_a_zoomed_millivolt_panel(figure, result):
    windows = window_bounds(result)
    zooms = figure.axes[3:]
    assert len(zooms) == len(windows) == 5
    volts_span = abs(figure.axes[0].get_ylim()[1] - figure.axes[0].get_ylim()[0])
    assert volts_span > 10  # the ±17 V transients set the main panel's range …
    for ax in zooms:
        lo, hi = ax.get_ylim()
        # … not the zoomed ones: at least ten times closer than the main panel
        assert ax.get_ylabel() == "V − V_ref [mV]" and 10 <= hi - lo < 100 * volts_span
    assert zooms[1].get_title().startswith("after E1: t=1s")


def test_the_png_renders(result):
    assert run_figure(result, "x")[:4] == b"\x89PNG"
