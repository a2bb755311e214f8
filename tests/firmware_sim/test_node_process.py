"""``dcmg node`` as a process: it boots, reports, and exits cleanly on SIGTERM and SIGINT."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import can
import pytest

from dcmg.contract.gainfile import encode
from dcmg.contract.wire import Wire
from tests.firmware_sim.conftest import make_gains
from tests.harness import wait_for


def _status_seen(bus: can.BusABC, wire: Wire) -> bool:
    """True once a DG1_Status frame (the node's idle heartbeat) has arrived."""
    while (raw := bus.recv(0.1)) is not None:
        frame = wire.decode(raw)
        if frame is not None and frame.name == "DG1_Status":
            return True
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_node_process_stops_cleanly(tmp_path, hub, sig, secret_file):
    gains = tmp_path / "node1.json"
    gains.write_bytes(encode(make_gains()))
    watcher = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    node = ["node", "--id", "1", "--gains", str(gains), "--interface", "dcmg-loopback"]
    node += ["--secret-file", str(secret_file)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "dcmg", *node, "--channel", hub.channel],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("node 1: READY"), line
        # Stop it inside its main loop: it beats while it waits for the plant's first tick.
        wire = Wire()
        wait_for(lambda: _status_seen(watcher, wire), "the node's heartbeat on the bus")
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=60)
    finally:
        watcher.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "node 1: stopped after" in err


def test_node_refuses_an_id_outside_the_dbc(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "dcmg",
            "node",
            "--id",
            "40",
            "--gains",
            str(tmp_path / "x.json"),
            "--interface",
            "virtual",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "node id: expected 1 … 16 (the DBC's DG frames), found 40" in proc.stderr


def test_a_node_refuses_to_run_unauthenticated_unless_told(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "DCMG_SECRET_FILE"}
    argv = ["node", "--id", "1", "--gains", str(tmp_path / "x.json"), "--interface", "virtual"]
    proc = subprocess.run(
        [sys.executable, "-m", "dcmg", *argv], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith(
        "error: node 1: expected an installation secret (--secret-file or $DCMG_SECRET_FILE), found none; "
        "pass --insecure to run without frame authentication"
    ), proc.stderr


def test_a_node_whose_bus_goes_away_stops_with_a_message_and_its_report(tmp_path, hub, secret_file):
    """The hub stopped under a running node (compose stopping it first, an adapter pulled):
    exit 1 naming the lost bus, the report written, no traceback."""
    gains = tmp_path / "node1.json"
    gains.write_bytes(encode(make_gains()))
    report = tmp_path / "node1.report.json"
    node = ["node", "--id", "1", "--gains", str(gains), "--interface", "dcmg-loopback"]
    rrd = tmp_path / "node1.rrd"
    node += ["--secret-file", str(secret_file), "--report", str(report), "--channel", hub.channel]
    node += ["--rrd", str(rrd)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "dcmg", *node], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("node 1: READY"), line
        hub.stop()
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1, err
    assert "node 1: stopped: the CAN bus was lost" in err and "Traceback" not in err
    assert report.exists() and rrd.stat().st_size > 0
    assert not list(tmp_path.glob("*.spool*"))  # the spool became the recording
