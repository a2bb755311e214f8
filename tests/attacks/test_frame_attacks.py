"""Frame attacks on a running lockstep microgrid (issue #17's probes): every one is
refused and counted, no process dies, nothing is lost from can.log, and regulation holds
(voltages within 0.05 V of the no-attack run 0.5 s after the attack began, sharing spread
below 1 %).

Two attacked runs share the probes: the spoofs run (forged PlantStatus, consensus,
measurement, command, tick jump, wrong DLC, all at once) and the replay-and-floods run (two
attackers, each with its own count: the replay's refusals are counted on consensus frames,
which the floods never send).
"""

from __future__ import annotations

import json
import os

import pytest

from dcmg.runtime.run_result import RunFolder, RunResult
from tests.attacks.conftest import ATTACK_TICK, Attacker, assert_survived, run_with

SPOOF_TICKS = 200
"""How many ticks the spoofs run attacks (200 frames of each kind)."""
CONSENSUS_IDS = tuple(range(0x201, 0x205))
"""DG1…DG4_Consensus, the frames the replay captures and sends again."""


def _spoofs(att: Attacker, tick: int) -> None:
    """From ATTACK_TICK on: every kind of forged frame, with made-up MACs."""
    if not ATTACK_TICK <= tick < ATTACK_TICK + SPOOF_TICKS:
        return
    w, mac = att.wire, int.from_bytes(os.urandom(3), "big")
    att.send(att.net, w.encode("PlantStatus", {"SimTime": tick / 1000, "GridHash": 0}))
    if tick % 2:  # half with a forged authenticator, half without
        att.send(att.net, w.encode("PlantStatusAuth", {"Freshness": tick, "Mac": mac}))
    seq = tick // 10
    att.send(att.net, w.encode("DG2_Consensus", {"PerUnitCurrent": 1.5, "Seq": seq, "Mac": mac >> 4}))
    low = {"Voltage": 45.0, "Current": 10.0, "Tick": tick, "Mac": mac}
    att.send(att.hil, w.encode("DG1_Measurement", low))
    att.send(
        att.hil,
        w.encode("DG1_Command", {"Command": 60.0, "Tick": tick, "Saturated": 0, "Safe": 0, "Mac": mac}),
    )
    if tick == ATTACK_TICK:
        jump = {"Voltage": 48.0, "Current": 10.0, "Tick": tick + 30000, "Mac": mac}
        att.send(att.hil, w.encode("DG1_Measurement", jump))
        att.send(att.hil, w.encode("PlantSync", {"Tick": tick + 30000, "Mode": 0, "Running": 1, "Mac": mac}))
    if tick == ATTACK_TICK + 1:  # an over-long consensus frame (8 bytes for 5)
        att.send_raw(att.net, w.frame_id("DG2_Consensus"), bytes(8))


def _replay(att: Attacker, tick: int) -> None:
    """Capture every node's consensus frames until ATTACK_TICK, then send them all again."""
    if tick == ATTACK_TICK:
        for msg in list(att.captured):
            att.send(att.net if msg.arbitration_id >= 0x200 else att.hil, msg)


def _floods(att: Attacker, tick: int) -> None:
    """At ATTACK_TICK: a burst on the diagnostic IDs of DG1 and DG2 and on an unused ID."""
    if tick != ATTACK_TICK:
        return
    for k in range(500):
        att.send_raw(att.net, 0x601, bytes([0x10, 0xFF, k % 256]) + bytes(5))
        att.send_raw(att.net, 0x602, bytes([0x02, 0x27, 0x01]) + bytes(5))
        att.send_raw(att.net, 0x123, bytes(8))


@pytest.fixture(scope="module")
def spoofed(attack_gains, tmp_path_factory) -> tuple[RunResult, Attacker]:
    att = Attacker(_spoofs)
    return run_with(attack_gains, tmp_path_factory.mktemp("spoofs"), att), att


@pytest.fixture(scope="module")
def replayed_and_flooded(attack_gains, tmp_path_factory) -> tuple[RunResult, Attacker, Attacker]:
    """The replay and the floods in one run, each from its own attacker: the floods send no
    consensus frame and the replay is counted on consensus frames only, so neither probe's
    figures include the other's frames."""
    replay, floods = Attacker(_replay, capture_ids=CONSENSUS_IDS), Attacker(_floods)
    return run_with(attack_gains, tmp_path_factory.mktemp("replay_floods"), replay, floods), replay, floods


def _node_refused(run: RunResult, node_id: int) -> dict:
    return json.loads(RunFolder(run.run_dir).node_report(node_id).read_text())["refused_frames"]


def _plant_refused(run: RunResult) -> dict:
    return json.loads(RunFolder(run.run_dir).plant_report.read_text())["refused_frames"]


def _listeners_of(run: RunResult, sender: int) -> list[int]:
    """The nodes that read ``sender``'s consensus frames (consensus and sharing links)."""
    return [
        g.node_id
        for g in run.gains
        if sender in {n.node_id for n in (*g.in_neighbours, *g.secondary_neighbours)} and g.node_id != sender
    ]


def test_the_spoofs_run_survives(spoofed, baseline):
    run, att = spoofed
    assert att.sent >= 4 * SPOOF_TICKS
    assert_survived(run, baseline)


def test_a_plant_status_with_grid_hash_0_is_refused_and_no_node_faults(spoofed):
    run, _ = spoofed
    for node in run.nodes:
        refused = _node_refused(run, node.node_id)
        assert refused["bad_mac"].get("PlantStatusAuth", 0) + refused["unpaired"].get("PlantStatus", 0) >= 100
        assert "FOREIGN_GRID" not in node.faults


def test_spoofed_dg2_consensus_is_refused_by_every_listener(spoofed):
    run, _ = spoofed
    listeners = _listeners_of(run, 2)
    assert listeners
    for node_id in listeners:
        assert _node_refused(run, node_id)["bad_mac"]["DG2_Consensus"] >= SPOOF_TICKS


def test_an_extra_low_measurement_and_the_tick_jump_are_refused(spoofed):
    run, _ = spoofed
    refused = _node_refused(run, 1)
    assert refused["bad_mac"]["DG1_Measurement"] == SPOOF_TICKS + 1  # the low ones and the jump
    assert refused["bad_mac"]["PlantSync"] == 1
    node1 = run.nodes[0]
    assert node1.counters["ticks"] == run.plant.ticks  # its time did not jump


def test_a_spoofed_command_is_refused_by_the_plant(spoofed):
    run, _ = spoofed
    assert _plant_refused(run)["bad_mac"]["DG1_Command"] == SPOOF_TICKS
    assert run.plant.late_commands == 0


def test_an_over_long_frame_is_refused(spoofed):
    run, _ = spoofed
    for node_id in _listeners_of(run, 2):
        assert _node_refused(run, node_id)["wrong_length"]["DG2_Consensus"] == 1


def test_replayed_consensus_frames_are_refused(replayed_and_flooded, baseline):
    run, att, _ = replayed_and_flooded
    assert att.sent >= 4 * ATTACK_TICK // 10 - 4  # every node's frames of the first rounds
    assert {m.arbitration_id for m in att.captured} == set(CONSENSUS_IDS)
    assert_survived(run, baseline)
    total = 0
    for node in run.nodes:
        refused = _node_refused(run, node.node_id)
        for kind in ("bad_mac", "replayed"):
            total += sum(n for name, n in refused[kind].items() if name.endswith("_Consensus"))
    assert total >= att.sent  # each is heard by at least one node, which refuses it


def test_floods_on_diagnostic_and_unused_ids_lose_nothing(replayed_and_flooded, baseline):
    run, _, att = replayed_and_flooded
    assert att.sent == 1500
    assert_survived(run, baseline)
