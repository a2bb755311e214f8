"""The real-CAN tests (issue #20): options, the ``realcan`` marker, and the one session that
runs everything on the real Linux CAN stack.

Deselected unless asked for, so a plain ``pytest`` stays fast:

    pytest tests/realcan --realcan          # in a VM booted under qemu (tools/realcan/)
    pytest tests/realcan --realcan-native   # on this host's vcan0 and vcan1, no VM
    pytest tests/realcan --realcan-from DIR # analyse an earlier session's folder again

The session designs the gains on the host, makes the secrets and the compose project (its
one-shot design service run on the host), warms numba's cache on the host for a generic
x86-64 (so nothing compiles under emulation), then runs tests/realcan/session.sh once — in
the VM, or natively — and hands its output folder to the tests, which analyse it on the
host. What it measured is printed at the end of the run (kernel, links, frame counts,
where the time went).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.realcan.compose_run import project_stack

HERE = Path(__file__).parent
REPO = HERE.parents[1]
TOOLS = REPO / "tools" / "realcan"
SCENARIO = HERE / "short_step.toml"
COMPOSE = REPO / "docker-compose.yml"

#: The whole VM part (boot, both runs, the error case) within this many seconds; the
#: issue's budget is 600 s on an idle 2-core machine, the rest is slack for a loaded one.
VM_TIMEOUT_S = int(os.environ.get("DCMG_REALCAN_TIMEOUT", "2400"))
HOST_STEP_TIMEOUT_S = 900
PACKAGES = (
    "cli",
    "contract",
    "dbc",
    "dcmg",
    "design",
    "firmware_sim",
    "physics",
    "runtime",
    "simulation",
    "tests",
)
"""The project's top-level packages (pyproject maps them into dcmg.*) and the tests' helpers."""

REPORT = pytest.StashKey["list[str]"]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("realcan", "real Linux CAN stack (tests/realcan)")
    group.addoption(
        "--realcan",
        action="store_true",
        help="run the realcan tests in a VM under qemu (provisions it with tools/realcan/provision.sh)",
    )
    group.addoption(
        "--realcan-from",
        metavar="DIR",
        help="analyse the output folder of an earlier realcan session again, without running one",
    )
    group.addoption(
        "--realcan-native",
        action="store_true",
        help="run the realcan tests on this host's vcan0 and vcan1, without a VM (needs root for candump)",
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "realcan: runs on a real Linux CAN stack (vcan); needs --realcan or --realcan-native"
    )
    config.stash[REPORT] = []


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """``-n auto`` (the suite's default) runs the real-CAN tests in this process: one VM
    boot or one pair of vcan interfaces per session, not one per worker."""
    return 0 if _mode(config) is not None else None


def _mode(config: pytest.Config) -> str | None:
    if config.getoption("--realcan-from", default=None):
        return "from"
    if config.getoption("--realcan", default=False):
        return "vm"
    if config.getoption("--realcan-native", default=False):
        return "native"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if _mode(config) is not None:
        return
    skip = pytest.mark.skip(reason="real CAN stack: pass --realcan (VM) or --realcan-native (vcan host)")
    for item in items:
        # The marker, not item.keywords: keywords hold every folder name above the test,
        # and a checkout in a folder called "realcan" would skip the whole suite.
        if item.get_closest_marker("realcan") is not None:
            item.add_marker(skip)


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    lines = config.stash.get(REPORT, [])
    if lines:
        terminalreporter.section("realcan: what the real CAN stack showed")
        for line in lines:
            terminalreporter.write_line(line)


@dataclass
class RealcanRun:
    """What one session on the real stack left behind, and where."""

    mode: str
    out: Path
    status: int
    log: str
    report: list[str] = field(default_factory=list)

    def note(self, line: str) -> None:
        """A line for the end-of-run summary (measurements, not assertions)."""
        self.report.append(line)

    def plant(self, run: str) -> dict:
        """What the plant process reported for one run (plant.json: ticks, wall_s, commands)."""
        return json.loads((self.out / run / "plant.json").read_text())


def _run(argv: list[str], what: str, timeout_s: int, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run a host step; fail the session with its output when it fails."""
    try:
        proc = subprocess.run(
            argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"realcan: {what} did not finish within {timeout_s} s:\n{exc.stdout}\n{exc.stderr}")
    if proc.returncode != 0:
        pytest.fail(f"realcan: {what} failed (status {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def _host_env(out: Path) -> dict:
    """numba's cache in the output folder, compiled for a generic x86-64: the guest's CPU
    model differs from the host's, and the cache is keyed by CPU name and features."""
    return {
        **os.environ,
        "NUMBA_CACHE_DIR": str(out / "numba"),
        "NUMBA_CPU_NAME": "generic",
        "MPLBACKEND": "Agg",
        # the session's matplotlib folder: its font cache is built here, not under emulation
        "MPLCONFIGDIR": str(out / "mpl"),
    }


def _prepare_compose_project(out: Path, dcmg: list[str]) -> None:
    """The folder the compose services run in (tests/realcan/compose_run.py): the shipped
    compose file, an installation secret, and the session's scenario as ./out/short.toml."""
    project = out / "compose"
    (project / "out").mkdir(parents=True)
    shutil.copy(COMPOSE, project / "docker-compose.yml")
    shutil.copy(SCENARIO, project / "out" / "short.toml")
    _run([*dcmg, "secret", "new", str(project / "secrets" / "installation")], "dcmg secret new", 60)
    # The one-shot design service, by its own command, here rather than under emulation.
    stack = project_stack(project)
    if stack.run("design", timeout_s=HOST_STEP_TIMEOUT_S) != 0:
        pytest.fail(f"realcan: the compose design service failed on the host:\n{stack.tail('design')}")


def _prepare_on_host(out: Path) -> None:
    """Gains for the built-in grid, the secrets and the compose project, and one loopback
    run of the scenario on the host, which fills numba's cache for the processes in the VM;
    every module of the project byte-compiled, so none is compiled under emulation."""
    dcmg = [sys.executable, "-m", "dcmg"]
    for name in ("secret", "wrong-secret"):
        _run([*dcmg, "secret", "new", str(out / name)], "dcmg secret new", 60)
    _prepare_compose_project(out, dcmg)
    # The compose design service's gains (`dcmg design`, the built-in grid) are the session's
    # too: a second design of the same grid on the host would only cost its time.
    shutil.copytree(out / "compose" / "volumes" / "gains", out / "design")
    _run(
        [sys.executable, "-m", "compileall", "-q", *(str(REPO / d) for d in PACKAGES)],
        "byte-compiling the project",
        HOST_STEP_TIMEOUT_S,
    )
    _run(
        [
            *dcmg,
            "up",
            "--gains",
            str(out / "design"),
            "--scenario",
            str(SCENARIO),
            "--out",
            str(out / "host"),
            # as the runs in the VM: only the plant trace is compared
            "--no-recording",
            "--no-plot",
        ],
        "the warm-up run on the host (loopback hub)",
        HOST_STEP_TIMEOUT_S,
        env=_host_env(out),
    )


def _session_argv(out: Path) -> list[str]:
    return [str(HERE / "session.sh"), str(out), str(out / "design"), str(SCENARIO)]


def _provision() -> None:
    _run(
        ["bash", str(TOOLS / "provision.sh")],
        "provisioning (tools/realcan/provision.sh)",
        HOST_STEP_TIMEOUT_S,
    )


def _check_native_links() -> None:
    missing = [dev for dev in ("vcan0", "vcan1") if not Path("/sys/class/net", dev).exists()]
    if missing:
        pytest.fail(
            f"realcan: --realcan-native needs vcan0 and vcan1 up on this host; missing: {', '.join(missing)} "
            "(modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0; the same for vcan1)"
        )


def _run_in_vm(out: Path) -> subprocess.CompletedProcess:
    argv = ["bash", str(TOOLS / "vm-run.sh"), "--out", str(out), "--timeout", str(VM_TIMEOUT_S), "--"]
    return subprocess.run(
        [*argv, *_session_argv(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=VM_TIMEOUT_S + 120,
        check=False,
    )


def _run_natively(out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["bash", *_session_argv(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=VM_TIMEOUT_S,
        check=False,
    )


def _earlier_session(config: pytest.Config) -> RealcanRun:
    out = Path(config.getoption("--realcan-from")).resolve()
    status_file, guest_log, native_log = out / "status", out / "guest.log", out / "session.log"
    if not (out / "steps.tsv").exists():
        pytest.fail(f"realcan: {out} holds no finished session (no steps.tsv)")
    mode = "vm" if guest_log.exists() else "native"
    log = (guest_log if mode == "vm" else native_log).read_text()
    status = int(status_file.read_text()) if status_file.exists() else 0
    run = RealcanRun(mode, out, status, log, config.stash[REPORT])
    run.note(f"mode {mode} (analysed again), output folder {out}")
    return run


@pytest.fixture(scope="session")
def realcan(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> RealcanRun:
    """The one session on the real CAN stack that every realcan test reads from."""
    mode = _mode(request.config)
    if mode is None:
        pytest.skip("real CAN stack not requested")
    if mode == "from":
        return _earlier_session(request.config)
    # What can fail fast does, before the minutes of design and warm-up on the host.
    if mode == "vm":
        _provision()
    else:
        _check_native_links()
    out = tmp_path_factory.mktemp("realcan")
    _prepare_on_host(out)
    proc = _run_in_vm(out) if mode == "vm" else _run_natively(out)
    log_path = out / ("guest.log" if mode == "vm" else "session.log")
    if mode == "native":
        log_path.write_text(proc.stdout + proc.stderr)
    log = log_path.read_text() if log_path.exists() else proc.stdout + proc.stderr
    if proc.returncode in (124, 125, 126) and mode == "vm":
        pytest.fail(f"realcan: the VM failed (status {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    if not (out / "steps.tsv").exists():
        pytest.fail(f"realcan: the session did not run (status {proc.returncode}):\n{log}\n{proc.stderr}")
    run = RealcanRun(mode, out, proc.returncode, log, request.config.stash[REPORT])
    run.note(f"mode {mode}, output folder {out}")
    return run
