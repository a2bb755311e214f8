"""``dcmg node`` as a process: it boots, reports, and exits cleanly on SIGTERM and SIGINT."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from dcmg.contract.gainfile import encode
from tests.firmware_sim.conftest import make_gains


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_node_process_stops_cleanly(tmp_path, sig):
    gains = tmp_path / "node1.json"
    gains.write_bytes(encode(make_gains()))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "dcmg",
            "node",
            "--id",
            "1",
            "--gains",
            str(gains),
            "--interface",
            "virtual",
            "--channel",
            "solo",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("node 1: READY"), line
        time.sleep(0.2)
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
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
