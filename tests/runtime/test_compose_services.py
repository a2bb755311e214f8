"""The compose stack's services run by their own commands from docker-compose.yml as shipped
(issue #20), on this host's processes instead of containers (:mod:`tests.runtime.compose_host`):
the loopback profile brings the microgrid up, the plant runs the paper scenario and exits 0,
``report`` rebuilds the run folder; and a copy of the file with one service's command or
environment name broken fails, naming that service."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from dcmg.cli import main
from tests.runtime.compose_host import ComposeError, Stack

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
LOOPBACK = {"DCMG_INTERFACE": "dcmg-loopback", "DCMG_CAN": "/bus/can.sock", "DCMG_HIL": "/bus/hil.sock"}
SHORT = """name = "compose_short"
description = "the constant-current loads switched in at 0.3 s; 1 s in all"
duration_s = 1.0

[initial]
Z = 1.0
I = 0.0
P = 1.0

[[event]]
t_s = 0.3
I = 1.0
"""
"""The scenario of the runs (DCMG_SCENARIO, a file under ./out, /out inside a container): the
paper scenario's 10 s cost minutes of lockstep on a loaded 2-core machine."""
UP_TIMEOUT_S = 900.0
"""Only turns a hang into a failure: the design, the nodes' start and the run take ≈ 30 s idle."""


def _project(tmp_path: Path, compose_text: str) -> tuple[Path, Path]:
    project = tmp_path / "p"  # short: the loopback sockets live in it (AF_UNIX paths ≤ 107 bytes)
    project.mkdir()
    compose = project / "docker-compose.yml"
    compose.write_text(compose_text, encoding="utf-8")
    assert main(["secret", "new", str(project / "secrets" / "installation")]) == 0
    (project / "out").mkdir()
    (project / "out" / "short.toml").write_text(SHORT, encoding="utf-8")
    return project, compose


def _stack(project: Path, compose: Path) -> Stack:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCMG_")}
    env |= LOOPBACK | {"DCMG_SCENARIO": "/out/short.toml"}
    return Stack(compose, project, env, profiles=("loopback",))


@pytest.mark.xdist_group("compose")
def test_the_shipped_compose_stack_runs_the_scenario_and_the_report(tmp_path):
    project, compose = _project(tmp_path, COMPOSE.read_text(encoding="utf-8"))
    stack = _stack(project, compose)
    code = stack.up(exit_code_from="plant", timeout_s=UP_TIMEOUT_S)
    assert code == 0, stack.tail("plant")
    run = project / "out" / "compose"
    plant = json.loads((run / "plant.json").read_text())
    assert plant["ticks"] == 1_000 and plant["missed_commands"] == 0  # 1 s at 1 ms, lockstep
    for n in range(1, 5):
        assert json.loads((run / f"node{n}.report.json").read_text())["node_id"] == n
        # the healthcheck's file: Ready got the plant started; the last status said Stopped
        assert (run / f"node{n}.health").read_text() == "STOPPED\n"
        assert "status 0" in (project / "logs" / f"dg{n}.health.log").read_text()
    for bus in ("can", "hil"):
        assert (run / f"bus-{bus}.log").stat().st_size > 0
    assert stack.run("report", timeout_s=UP_TIMEOUT_S) == 0, stack.tail("report")
    for name in ("metrics.md", "run.png", "summary.json", "run.rrd"):
        assert (run / name).stat().st_size > 0, name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["ticks"] == 1_000 and summary["scenario"] == "compose_short"


@pytest.mark.xdist_group("compose")
@pytest.mark.parametrize(
    ("old", "new", "service"),
    [
        ('      NODE_ID: "2"', '      NODE_NUMBER: "2"', "dg2"),  # an environment name
        ("--scenario $${DCMG_SCENARIO} --out", "--scenaro $${DCMG_SCENARIO} --out", "plant"),  # a command
    ],
)
def test_a_broken_service_fails_the_stack_naming_it(tmp_path, old, new, service):
    text = COMPOSE.read_text(encoding="utf-8")
    assert text.count(old) == 1
    project, compose = _project(tmp_path, text.replace(old, new))
    stack = _stack(project, compose)
    if service == "plant":  # the target of --exit-code-from: its status is the stack's
        assert stack.up(exit_code_from="plant", timeout_s=UP_TIMEOUT_S) == 2
        assert "unrecognized arguments: --scenaro" in stack.tail("plant")
        return
    with pytest.raises(ComposeError, match=rf"service {service}: exited with status 2 \(3 restart"):
        stack.up(exit_code_from="plant", timeout_s=UP_TIMEOUT_S)
    assert "plant" not in stack.procs  # it waits for healthy nodes
    shutil.rmtree(project / "volumes", ignore_errors=True)
