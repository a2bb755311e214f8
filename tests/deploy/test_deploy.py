"""Gain deployment over ISO-TP + UDS to running nodes, end to end over the loopback bus."""

from __future__ import annotations

import threading

import can
import pytest

from dcmg.contract.gainfile import encode
from dcmg.contract.secoc import SecOC
from dcmg.contract.states import NodeState
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import MemoryParameterStore, MonotonicClock
from dcmg.firmware_sim.node import Node, NodeConfig
from dcmg.runtime.deploy import DeployError, confirm_gains, deploy_blob, verify_readback
from tests.firmware_sim.conftest import make_gains
from tests.harness import wait_for

SECRET = bytes(range(32))
"""The installation secret of these tests (any 32 bytes)."""


class NodeThread:
    """A node polled in a background thread on its own loopback client."""

    def __init__(self, channel: str, node_id: int, blob: bytes | None, mode: str = "lockstep"):
        self.bus = can.Bus(interface="dcmg-loopback", channel=channel)
        self.store = MemoryParameterStore(blob)
        cfg = NodeConfig(node_id=node_id, mode=mode, secret=SECRET)
        self.node = Node(cfg, Wire(), self.bus, self.bus, MonotonicClock(), self.store)
        self.node.boot()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop.is_set():
            self.node.poll(0.01)

    def close(self):
        self._stop.set()
        self.thread.join(timeout=5)
        self.bus.shutdown()


@pytest.fixture
def tester(hub):
    bus = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    yield bus
    bus.shutdown()


@pytest.fixture
def nodes(hub):
    made = []

    def make(node_id, blob=None, mode="lockstep"):
        n = NodeThread(hub.channel, node_id, blob, mode)
        made.append(n)
        return n

    yield make
    for n in made:
        n.close()


def test_nodes_without_gains_receive_them_and_become_ready(nodes, tester):
    n1, n2 = nodes(1), nodes(2)
    assert n1.node.state == n2.node.state == NodeState.WAITING_FOR_GAINS
    for n, node_id in ((n1, 1), (n2, 2)):
        blob = encode(make_gains(node_id=node_id, neighbours=((3 - node_id, 0.5),)))
        back = deploy_blob(tester, node_id, blob, SECRET)
        verify_readback(node_id, blob, back)
        assert n.node.state == NodeState.READY and n.store.read() == blob
        assert back.version == 7


def test_wrong_key_is_refused_and_locks_out(nodes, tester):
    nodes(1)
    blob = encode(make_gains(node_id=1))
    wrong = bytes(range(1, 33))
    with pytest.raises(DeployError, match=r"security access refused \(NRC 0x35 invalid key\)"):
        deploy_blob(tester, 1, blob, wrong)
    with pytest.raises(DeployError, match="NRC 0x35"):
        deploy_blob(tester, 1, blob, wrong)
    with pytest.raises(DeployError, match=r"NRC 0x36 exceed number of attempts"):
        deploy_blob(tester, 1, blob, wrong)
    with pytest.raises(DeployError, match=r"NRC 0x37 required time delay not expired"):
        deploy_blob(tester, 1, blob, SECRET)  # even the right key waits out the lockout


def test_corrupted_blob_is_refused_and_old_gains_kept(nodes, tester):
    old = encode(make_gains(node_id=1))
    n = nodes(1, old)
    bad = encode(make_gains(node_id=1)).replace(b'"k_V":-0.5', b'"k_V":-9.5')
    with pytest.raises(
        DeployError, match=r"verify and activate refused \(NRC 0x72 general programming failure\)"
    ):
        deploy_blob(tester, 1, bad, SECRET)
    assert n.store.read() == old and n.node.state == NodeState.READY
    assert "checksum mismatch" in n.node.diag.last_refusal


def test_interrupted_transfer_keeps_the_old_gains(nodes, tester):
    old = encode(make_gains(node_id=1))
    n = nodes(1, old)
    new = encode(make_gains(node_id=1).model_copy(update={"version": 8}))
    with pytest.raises(DeployError, match="abandoned"):
        deploy_blob(tester, 1, new, SECRET, stop_after_bytes=200)
    assert n.store.read() == old and n.node.gains.version == 7
    back = deploy_blob(tester, 1, new, SECRET)  # the node is healthy and takes a new transfer
    assert back.version == 8


def test_gains_for_another_node_are_refused(nodes, tester):
    n = nodes(1)
    with pytest.raises(DeployError, match=r"NRC 0x31 request out of range"):
        deploy_blob(tester, 1, encode(make_gains(node_id=3)), SECRET)
    assert n.node.state == NodeState.WAITING_FOR_GAINS
    assert "gain file is for node 3, expected node 1" in n.node.diag.last_refusal


def test_running_node_refuses_activation_unless_hot_swap_and_then_does_not_jump(nodes, tester, hub):
    n = nodes(1, encode(make_gains(node_id=1)))
    wire = Wire()
    plant_secoc = SecOC(wire, SECRET)  # the plant's frames, authenticated as the plant sends them
    plant = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    try:

        def tick(k):
            for frame in plant_secoc.protect(
                "DG1_Measurement", {"Voltage": 47.9, "Current": 13.0, "Tick": k}, k
            ):
                plant.send(frame)

            def command():
                msg = plant.recv(0.05)
                f = wire.decode(msg) if msg else None
                if f is not None and f.name == "DG1_Command" and int(f.signals["Tick"]) == k:
                    return (f.signals["Command"],)
                return None

            return wait_for(command, f"the command of tick {k}")[0]

        before = [tick(k) for k in range(1, 30)]
        assert n.node.state == NodeState.RUNNING
        retuned = make_gains(node_id=1).model_copy(update={"version": 9})
        retuned = retuned.model_copy(
            update={"controller": retuned.controller.model_copy(update={"k_V": -0.8, "k_I_per_s": -60.0})}
        )
        blob = encode(retuned)
        with pytest.raises(DeployError, match=r"NRC 0x22 conditions not correct"):
            deploy_blob(tester, 1, blob, SECRET)
        assert "converter running" in n.node.diag.last_refusal
        back = deploy_blob(tester, 1, blob, SECRET, hot_swap=True)
        assert back.version == 9
        after = tick(30)
        # Bumpless: the first command with the new gains continues the old trajectory.
        step_before = abs(before[-1] - before[-2])
        assert abs(after - before[-1]) <= step_before + 0.002  # 2 mV: quantisation plus one tick of drift
    finally:
        plant.shutdown()


def test_the_tester_keeps_a_slow_transfer_alive_with_tester_present(nodes, tester):
    n = nodes(1)
    now = [0.0]

    def slow_wall():
        now[0] += 2.5  # every look at the clock: 2.5 s later, as on a slow link
        return now[0]

    blob = encode(make_gains(node_id=1, neighbours=()))
    back = deploy_blob(tester, 1, blob, SECRET, wall=slow_wall)
    assert back.version == 7 and not back.on_probation
    assert n.node.diag.tester_present >= len(blob) // 254  # about one per block
    assert n.node.diag.session == 1 and not n.node.diag.unlocked  # relocked after activation


def test_a_hot_swap_is_on_probation_until_the_node_confirms_it(nodes, tester):
    n = nodes(1, encode(make_gains(node_id=1)))
    back = deploy_blob(tester, 1, encode(make_gains(node_id=1).model_copy(update={"version": 8})), SECRET)
    assert back.on_probation and n.node.bank.pending
    confirmed = confirm_gains(tester, 1, SECRET)
    assert not confirmed.on_probation and not n.node.bank.pending and confirmed.version == 8
