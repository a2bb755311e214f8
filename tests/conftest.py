"""Shared fixtures, and a guard that fails any test leaving processes or threads behind."""

from __future__ import annotations

import copy
import os
import signal
import threading
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from dcmg.runtime.loopback import Hub
from tests.harness import wait_for

DATA = Path(__file__).parent / "data"

#: How long a test's leftovers may take to finish after it returns [s]: a process that was
#: signalled but not waited for, a thread that was told to stop but not joined.
LEAK_GRACE_S = 20.0


#: Certificate samples of the shared default-grid design (as the runtime tests always used).
SHARED_SAMPLES = 2000


@pytest.fixture(scope="session")
def default_gains_dir(tmp_path_factory) -> Path:
    """``dcmg design`` of the built-in default grid, run once per session: node<N>.json,
    report.json, report.md, topology.png. Shared by every test that only reads it (a test
    that edits gain files copies them first)."""
    from dcmg.cli import main

    out = tmp_path_factory.mktemp("default_gains")
    assert main(["design", "--out", str(out), "--samples", str(SHARED_SAMPLES), "--quiet"]) == 0
    return out


@pytest.fixture(scope="session")
def default_design():
    """The designer's result for the built-in default grid, computed once per session (frozen
    dataclasses: tests derive broken variants with ``dataclasses.replace``, never in place)."""
    from dcmg.design.pipeline import run_design
    from dcmg.physics.grid import builtin_grid

    return run_design(builtin_grid())


@pytest.fixture(scope="session")
def generated_8dg():
    """(grid, design) of the generated meshed 8-DG grid ``random_grid(8, seed=1)``, designed
    once per session (tests of it carry ``xdist_group("generated_8dg")``: one worker designs it)."""
    from dcmg.design.pipeline import run_design
    from dcmg.physics.generate import random_grid

    grid = random_grid(8, seed=1)
    return grid, run_design(grid)


@pytest.fixture(scope="session")
def generated_8dg_layer(generated_8dg):
    """(design, layer network, T_s [s], consensus ticks) of :func:`generated_8dg`: its
    sharing layer's loop in physical units, as the gain fit builds it."""
    from dcmg.design.extended import build_extended

    _, r = generated_8dg
    sec, a = r.secondary, r.arrays
    T_s = r.grid.design.control_period_s
    n_c = round(r.grid.design.consensus_period_s / T_s)
    net = build_extended(
        r.plants, r.local, a.incidence, a.R_line_ohm, a.L_line_H, sec.links, sec.gains, sec.performance
    )
    return r, net, T_s, n_c


@pytest.fixture(scope="session")
def default_gain_sets(default_design):
    """The default design's certified gain sets (``SHARED_SAMPLES`` samples), once per session."""
    from dcmg.design.export import gain_sets
    from dcmg.simulation.certificate import certify

    return gain_sets(default_design, certify(default_design, samples=SHARED_SAMPLES))


@pytest.fixture
def default_grid_data() -> dict:
    """The built-in default grid as a freshly parsed (mutable) TOML table."""
    text = resources.files("dcmg.physics.grids").joinpath("paper_4dg.toml").read_text(encoding="utf-8")
    return copy.deepcopy(tomllib.loads(text))


def child_pids() -> set[int]:
    """Living child processes of this process, from /proc (zombies have ended: not counted)."""
    me = os.getpid()
    pids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # it ended while we looked
            continue
        state, ppid = text.rsplit(")", 1)[1].split()[:2]  # the name in (…) may hold spaces
        if int(ppid) == me and state != "Z":
            pids.add(int(stat.parent.name))
    return pids


def live_threads() -> set[threading.Thread]:
    """Running non-daemon threads: each would keep the interpreter from exiting."""
    return {t for t in threading.enumerate() if t.is_alive() and not t.daemon}


@pytest.fixture(autouse=True)
def no_leaks(request):
    """Fail the test if it leaves child processes or non-daemon threads running.

    Whatever was running before the test (module fixtures' processes, say) is not its
    doing. Leftovers get :data:`LEAK_GRACE_S` to finish; what still runs then is killed
    (children, by pid) so the next test starts clean, and the test errors naming it.
    """
    pids, threads = child_pids(), live_threads()
    yield

    def leftovers() -> tuple[set[int], set[threading.Thread]]:
        return child_pids() - pids, live_threads() - threads

    try:
        wait_for(lambda: leftovers() == (set(), set()), "leftovers to end", timeout_s=LEAK_GRACE_S)
    except AssertionError:
        procs, stray = leftovers()
        for pid in procs:
            _kill(pid)
        names = sorted(t.name for t in stray)
        pytest.fail(f"{request.node.nodeid} left running: child processes {sorted(procs)}, threads {names}")


def _kill(pid: int) -> None:
    """SIGKILL one leaked child and reap it (it may have ended meanwhile)."""
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except (ProcessLookupError, ChildProcessError):
        pass


@pytest.fixture
def hub(tmp_path):
    """A loopback hub served from a thread of this process (a test may override it)."""
    h = Hub(str(tmp_path / "can.sock"))
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(timeout=5)
