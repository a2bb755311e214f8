"""``dcmg nodes`` believes a Status heartbeat only when its authenticator verifies: a node
whose status is forged (another key) or unauthenticated (no authenticator) is listed as
"unauthenticated", and the refused frames are counted by reason and message."""

from __future__ import annotations

import threading
import uuid

import can
import pytest

from dcmg.cli import main
from dcmg.contract.secoc import SecOC
from dcmg.contract.secrets import installation_secret, new_secret_file
from dcmg.contract.wire import Wire
from dcmg.runtime.discovery import listen_for_status


def _status(wire: Wire, node_id: int) -> dict:
    signals = {"State": 3, "SatActive": 0, "GainVersion": 7, "GainChecksum": 0xA1B2C3D4}
    return signals | {
        s.name: 0 for s in wire.message(f"DG{node_id}_Status").signals if s.name.startswith("Fault")
    }


def _heartbeats(wire: Wire, genuine: SecOC, forger: SecOC) -> list[can.Message]:
    """Node 1 genuine; node 2 with an authenticator under another key; node 3 without one."""
    frames = genuine.protect("DG1_Status", _status(wire, 1))
    frames += forger.protect("DG2_Status", _status(wire, 2))
    frames += [wire.encode("DG3_Status", _status(wire, 3))]
    return frames


@pytest.fixture
def keys(tmp_path):
    """The installation's secret file and another installation's secret (the forger's)."""
    return new_secret_file(tmp_path / "secret"), new_secret_file(tmp_path / "other")


def _secret(path) -> bytes:
    return installation_secret(str(path))


def test_only_a_verified_status_is_taken_and_the_rest_is_counted(keys):
    secret_path, other_path = keys
    wire, channel = Wire(), f"nodes-{uuid.uuid4().hex}"
    genuine = SecOC(wire, _secret(secret_path))
    forger = SecOC(wire, _secret(other_path))
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        for _ in range(3):
            for msg in _heartbeats(wire, genuine, forger):
                tx.send(msg)
        seen = listen_for_status(rx, 0.3, _secret(secret_path), wire)
    by_id = {n.node_id: n for n in seen.nodes}
    assert by_id.keys() == {1, 2, 3}
    assert by_id[1].authenticated and by_id[1].signals["GainVersion"] == 7
    assert not by_id[2].authenticated and by_id[2].signals is None and by_id[2].frames == 3
    assert not by_id[3].authenticated and by_id[3].signals is None
    assert seen.unauthenticated() == (2, 3)
    assert seen.refused["bad_mac"] == {"DG2_StatusAuth": 3}
    # without the secret nothing is verified: every status is shown as claimed
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        for msg in _heartbeats(wire, SecOC(wire, _secret(secret_path)), forger):
            tx.send(msg)
        blind = listen_for_status(rx, 0.3, None, wire)
    assert {n.node_id for n in blind.nodes if n.signals is not None} == {1, 2, 3}
    assert blind.unauthenticated() == () and not any(n.authenticated for n in blind.nodes)


def test_dcmg_nodes_lists_a_forged_status_as_unauthenticated(keys, capsys):
    secret_path, other_path = keys
    wire, channel = Wire(), f"nodes-{uuid.uuid4().hex}"
    genuine = SecOC(wire, _secret(secret_path))
    forger = SecOC(wire, _secret(other_path))
    stop = threading.Event()

    def beat() -> None:  # heartbeats every 20 ms, as nodes send them, until the listing is done
        with can.Bus(interface="virtual", channel=channel) as tx:
            while not stop.wait(0.02):
                for msg in _heartbeats(wire, genuine, forger):
                    tx.send(msg)

    sender = threading.Thread(target=beat)
    sender.start()
    try:
        rc = main(["nodes", "--listen", "0.5", "--interface", "virtual", "--channel", channel,
                   "--secret-file", str(secret_path)])  # fmt: skip
    finally:
        stop.set()
        sender.join()
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines() if line.split() and line.split()[0].isdigit()}
    assert rc == 1
    assert "RUNNING" in rows["1"] and "a1b2c3d4" in rows["1"] and "(claimed)" not in rows["1"]
    assert "unauthenticated" in rows["2"] and "a1b2c3d4" not in rows["2"]
    assert "unauthenticated" in rows["3"]
    assert "refused (bad mac):" in out and "DG2_StatusAuth" in out


def test_dcmg_nodes_refuses_a_listen_time_out_of_range(capsys):
    assert main(["nodes", "--listen", "nan", "--interface", "virtual"]) == 2
    assert "--listen: expected more than 0" in capsys.readouterr().err
