"""Runs the runtime tests share: one ``dcmg up`` of the default grid, read by every test that
only checks what it left (its folder and what it printed)."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import pytest

from dcmg.cli import main

UP_DURATION_S = 1.2
"""The paper scenario's first event (1 s) and 0.2 s after it [s of simulated time]."""
UP_BITRATE_BPS = 250_000
"""Not the default (500 kbit/s): the run shows the option reaches the bus-load figures [bit/s]."""


@dataclass(frozen=True)
class UpRun:
    """A finished ``dcmg up``: its run folder and what it printed."""

    folder: Path
    out: str
    err: str


@pytest.fixture(scope="session")
def default_up_run(default_gains_dir, tmp_path_factory) -> UpRun:
    """``dcmg up`` of the session's default gains for UP_DURATION_S, once per session."""
    folder = tmp_path_factory.mktemp("up") / "run"
    argv = ["up", "--gains", str(default_gains_dir), "--duration", str(UP_DURATION_S), "--out", str(folder)]
    argv += ["--keep-rrd-parts"]  # test_run_outputs rebuilds a folder from the processes' parts
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main([*argv, "--bitrate", str(UP_BITRATE_BPS)])
    assert status == 0, err.getvalue()
    return UpRun(folder, out.getvalue(), err.getvalue())
