"""Shared fixtures."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def default_grid_data() -> dict:
    """The built-in default grid as a freshly parsed (mutable) TOML table."""
    text = resources.files("dcmg.physics.grids").joinpath("paper_4dg.toml").read_text(encoding="utf-8")
    return copy.deepcopy(tomllib.loads(text))
