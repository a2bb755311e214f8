"""The node's health file (``dcmg node --health-file``): what the compose healthcheck reads."""

from __future__ import annotations

from dcmg.cli.node import HealthFile


def test_the_file_follows_the_state_of_the_nodes_status_frames(make_node, gains_bytes, tmp_path):
    path = tmp_path / "node1.health"
    path.write_text("RUNNING\n")  # a predecessor's word: a restarted node is not healthy on it
    HealthFile.clear(path)
    assert not path.exists()
    health = HealthFile(path)
    node = make_node(gains_bytes)  # boots: its first status frame says Ready
    health.update(node)
    assert path.read_text() == "READY\n"
    path.unlink()  # e.g. a new `up` cleared the run folder under the running node
    node.heartbeat()
    health.update(node)
    assert path.read_text() == "READY\n"
    node.stop()
    health.update(node)
    assert path.read_text() == "STOPPED\n"


def test_a_node_without_gains_is_never_ready(make_node, tmp_path):
    path = tmp_path / "node1.health"
    health, node = HealthFile(path), make_node(None)
    node.heartbeat()
    health.update(node)
    assert path.read_text() == "WAITING_FOR_GAINS\n"
