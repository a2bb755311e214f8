"""topology.png draws the links the design chose: the sharing layer's and the network
design's consensus links, read back from the figure the PNG was rendered from."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from dcmg.design.export import topology_png

SHARING_COLOUR = "#55a868"


@pytest.fixture(scope="module")
def design(default_design):
    """The session's default design (tests/conftest.py)."""
    return default_design


def test_the_communication_panel_draws_every_sharing_link(design, monkeypatch):
    figures = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig: (figures.append(fig), close(fig)))
    png = topology_png(design)
    assert png[:4] == b"\x89PNG"
    (fig,) = figures
    physical, communication = fig.axes
    assert design.secondary is not None and design.secondary.links
    drawn = {
        tuple(sorted(map(tuple, np.round(line.get_xydata(), 6))))
        for line in communication.get_lines()
        if line.get_color() == SHARING_COLOUR
    }
    grid = design.grid
    ring = [(np.cos(2 * np.pi * k / grid.n_dg), np.sin(2 * np.pi * k / grid.n_dg)) for k in range(grid.n_dg)]
    pos = [d.position if d.position is not None else ring[k] for k, d in enumerate(grid.dg)]
    expected = {
        tuple(sorted((tuple(np.round(pos[i], 6)), tuple(np.round(pos[j], 6)))))
        for i, j in design.secondary.links
    }
    assert drawn == expected
    arrows = [t for t in communication.texts if getattr(t, "arrow_patch", None) is not None]
    assert len(arrows) == len(design.global_design.links)
    assert "sharing layer" in [t.get_text() for t in communication.get_legend().get_texts()]
    assert len(physical.get_lines()) == grid.n_line
