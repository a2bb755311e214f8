"""Deployment and the compose services on the real Linux CAN stack (issue #20), checked on
the host from what the session left: ``dcmg deploy`` (ISO-TP and UDS with security access)
and ``dcmg nodes`` against node processes on vcan1, and docker-compose.yml's own service
commands run against vcan0/vcan1 with the file's default environment."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cantools
import pytest

from dcmg.contract.gainfile import decode, short_checksum
from tests.realcan.capture import read_candump, read_steps
from tests.runtime.compose_host import Stack

pytestmark = pytest.mark.realcan

DBC = Path(__file__).parents[2] / "dbc" / "microgrid.dbc"
DEPLOYED = (1, 2)
BUS_OF_LOG = {"can": "vcan1", "hil": "vcan0"}


@pytest.fixture(scope="module")
def steps(realcan):
    return read_steps(realcan.out / "steps.tsv")


@pytest.fixture(scope="module")
def deploy(realcan):
    return realcan.out / "deploy"


def test_a_wrong_secret_is_refused_by_security_access(steps, deploy):
    err = (deploy / "wrong.err").read_text()
    assert steps["deploy-wrong-secret"].status == 2, err
    assert "error: " in err and "NRC 0x35 invalid key" in err and "Traceback" not in err


def test_deploy_over_socketcan_stores_the_gains_and_reads_them_back(realcan, steps, deploy):
    out, err = (deploy / "deploy.out").read_text(), (deploy / "deploy.err").read_text()
    assert steps["deploy"].status == 0, out + err
    assert out.count("read back and matching") == len(DEPLOYED), out
    for i in DEPLOYED:
        stored = (deploy / f"flash{i}.json").read_bytes()
        assert stored == (realcan.out / "design" / f"node{i}.json").read_bytes()
    realcan.note(f"deploy over vcan1: {len(DEPLOYED)} nodes, {steps['deploy'].seconds} s wall")


def test_dcmg_nodes_lists_the_deployed_nodes_ready_and_verified(realcan, steps, deploy):
    table = (deploy / "nodes.out").read_text()
    assert steps["nodes"].status == 0, table + (deploy / "nodes.err").read_text()
    for i in DEPLOYED:
        gains = decode((realcan.out / "design" / f"node{i}.json").read_bytes())
        row = next(line for line in table.splitlines() if line.split()[:1] == [str(i)])
        assert "READY" in row and f"{short_checksum(gains):08x}" in row, table
    assert "unauthenticated" not in table and "not verified" not in table


def test_the_deployed_nodes_stop_cleanly_on_sigterm(deploy):
    for i in DEPLOYED:
        assert (deploy / f"node{i}.status").read_text().strip() == "0", (deploy / f"node{i}.err").read_text()


@pytest.fixture(scope="module")
def compose(realcan):
    return realcan.out / "compose"


def test_the_compose_services_run_the_scenario_on_vcan(realcan, steps, compose):
    logs = compose / "logs"
    tails = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(logs.glob("*.log")))
    assert steps["compose"].status == 0, (realcan.out / "compose.err").read_text() + tails
    run = compose / "out" / "compose"
    plant = json.loads((run / "plant.json").read_text())
    assert plant["ticks"] == 300 and plant["missed_commands"] == 0
    for n in range(1, 5):
        assert json.loads((run / f"node{n}.report.json").read_text())["node_id"] == n
    realcan.note(f"compose services on vcan: {plant['ticks']} ticks, {steps['compose'].seconds} s wall")


def test_the_compose_loggers_keep_each_bus_on_its_own_interface(compose):
    db = cantools.database.load_file(str(DBC), strict=True)
    for log, dev in BUS_OF_LOG.items():
        capture = read_candump(compose / "out" / "compose" / f"bus-{log}.log")
        assert capture.frames, log
        assert {f.channel for f in capture.frames} == {dev}
        for f in capture.frames:
            db.decode_message(f.frame_id, f.data)  # raises on an unknown ID or a bad length


def test_the_compose_report_service_runs_on_the_host_from_the_run_folder(compose):
    """The report service's own command, on the folder the VM wrote (it reads files only)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCMG_")}
    env["DCMG_SCENARIO"] = "/out/short.toml"
    stack = Stack(compose / "docker-compose.yml", compose, env)
    assert stack.run("report", timeout_s=600) == 0, stack.tail("report")
    summary = json.loads((compose / "out" / "compose" / "summary.json").read_text())
    assert summary["ticks"] == 300
    named = {label: b["role"] for label, b in summary["bus"].items()}
    assert named == {"vcan1": "microgrid bus", "vcan0": "HIL I/O link"}, summary["bus"]
