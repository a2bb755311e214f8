"""UDS as ISO 14229 promises it, on an in-process node with an injected wall clock: the S3
timer, relock after activation, TesterPresent, the attempt counter and delay timer across
a restart, signed and plausible gain sets only, and the A/B bank's confirm-or-revert.

Requests go straight to the node's :class:`DiagServer` (the ISO-TP path is covered by
``test_deploy.py``); time moves only when a test moves it.
"""

from __future__ import annotations

import itertools
import json

import can
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from dcmg.contract.faults import Fault
from dcmg.contract.gainfile import encode
from dcmg.contract.secoc import SecOC
from dcmg.contract.signing import raw_public
from dcmg.contract.states import NodeState
from dcmg.contract.uds import S3_SERVER_S, access_key, node_key
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import MemoryParameterStore, TickClock
from dcmg.firmware_sim.node import Node, NodeConfig
from tests.contract.test_gain_signing import rechecksummed
from tests.firmware_sim.conftest import make_gains

SECRET = bytes(range(32))
KEY = Ed25519PrivateKey.generate()
TRUST = raw_public(KEY.public_key())
_channels = itertools.count()
NRC_CONDITIONS, NRC_SECURITY_DENIED, NRC_OUT_OF_RANGE = 0x22, 0x33, 0x31
NRC_INVALID_KEY, NRC_EXCEEDED, NRC_DELAY, NRC_PROGRAMMING = 0x35, 0x36, 0x37, 0x72


class Wall:
    """A monotonic wall clock the test moves by hand [s]."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def gains(version: int = 7, **certificate):
    g = make_gains(neighbours=()).model_copy(update={"version": version})
    if certificate:
        g = g.model_copy(update={"certificate": g.certificate.model_copy(update=certificate)})
    return g


class Rig:
    """One node on a virtual bus with a plant-side bus, its store and wall clock."""

    def __init__(self, store: MemoryParameterStore, wall: Wall, trust: bytes | None = None) -> None:
        name = f"uds{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.plant = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        self.wire, self.store, self.wall = Wire(), store, wall
        config = NodeConfig(node_id=1, secret=SECRET, trust=trust, confirm_after_s=0.05)
        self.node = Node(config, self.wire, self.bus, self.bus, TickClock(), store, wall=wall)
        self.node.boot()
        self.diag = self.node.diag
        self.tick = 0
        self.secoc = SecOC(self.wire, SECRET)
        """Signs the plant's frames as the plant does."""

    def plant_frame(self, name: str, signals: dict) -> can.Message:
        """``name`` authenticated as the plant sends it (freshness: its tick)."""
        (frame,) = self.secoc.protect(name, signals, int(signals["Tick"]))
        return frame

    def close(self) -> None:
        self.bus.shutdown()
        self.plant.shutdown()

    def ask(self, request: bytes) -> bytes:
        return self.diag.handle(request)

    def unlock(self) -> bytes:
        assert self.ask(b"\x10\x02")[:2] == b"\x50\x02"
        seed = self.ask(b"\x27\x01")[2:]
        return self.ask(b"\x27\x02" + access_key(node_key(SECRET, 1), seed))

    def wrong_key(self) -> bytes:
        if self.diag.session != 2:
            self.ask(b"\x10\x02")
        seed = self.ask(b"\x27\x01")
        if seed[0] == 0x7F:
            return seed
        return self.ask(b"\x27\x02" + bytes(16))

    def download(self, blob: bytes, hot: bool = False) -> bytes:
        """Unlock, download ``blob`` and ask for activation; the routine's response."""
        assert self.unlock() == b"\x67\x02"
        size = len(blob).to_bytes(4, "big")
        assert self.ask(b"\x34\x00\x44" + bytes(4) + size)[0] == 0x74
        for seq, start in enumerate(range(0, len(blob), 254), start=1):
            assert self.ask(bytes([0x36, seq % 256]) + blob[start : start + 254])[0] == 0x76
        assert self.ask(b"\x37") == b"\x77"
        return self.ask(b"\x31\x01\xff\x00" + (b"\x01" if hot else b"\x00"))

    def run(self, ticks: int, V: float = 47.9, I: float = 13.0) -> None:
        """``ticks`` lockstep ticks (one measurement each)."""
        for _ in range(ticks):
            self.tick += 1
            self.node.on_raw(
                self.plant_frame("DG1_Measurement", {"Voltage": V, "Current": I, "Tick": self.tick})
            )


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(store=None, wall=None, trust=None):
        rig = Rig(store if store is not None else MemoryParameterStore(), wall or Wall(), trust)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()


ACTIVATED = b"\x71\x01\xff\x00\x00"


def negative(nrc: int, sid: int) -> bytes:
    return bytes([0x7F, sid, nrc])


# --- sessions and security access -------------------------------------------------------------


def test_the_session_ends_and_relocks_after_s3_without_a_request(rigs):
    rig = rigs()
    assert rig.unlock() == b"\x67\x02"
    rig.wall.t += S3_SERVER_S - 0.1
    rig.diag.check_timers()
    assert rig.diag.session == 2 and rig.diag.unlocked  # not yet
    rig.wall.t += 0.2
    rig.diag.check_timers()
    assert rig.diag.session == 1 and not rig.diag.unlocked
    assert rig.diag.s3_timeouts == 1
    # no download without a new session and a new key
    assert rig.ask(b"\x34\x00\x44" + bytes(8)) == negative(NRC_CONDITIONS, 0x34)


def test_the_node_checks_s3_on_every_poll(rigs):
    rig = rigs()
    rig.unlock()
    rig.wall.t += S3_SERVER_S + 1
    rig.node.poll(0.0)
    assert rig.diag.session == 1 and not rig.diag.unlocked


def test_tester_present_keeps_the_session_alive(rigs):
    rig = rigs()
    rig.unlock()
    for _ in range(5):
        rig.wall.t += S3_SERVER_S - 1
        assert rig.ask(b"\x3e\x00") == b"\x7e\x00"
        rig.diag.check_timers()
    assert rig.ask(b"\x3e\x80") == b""  # suppressed positive response
    assert rig.diag.session == 2 and rig.diag.unlocked and rig.diag.tester_present == 6
    assert rig.ask(b"\x3e\x01") == negative(0x12, 0x3E)


def test_a_download_in_progress_is_dropped_at_s3(rigs):
    rig = rigs()
    rig.unlock()
    blob = encode(gains())
    assert rig.ask(b"\x34\x00\x44" + bytes(4) + len(blob).to_bytes(4, "big"))[0] == 0x74
    assert rig.ask(b"\x36\x01" + blob[:254])[0] == 0x76
    rig.wall.t += S3_SERVER_S + 0.5
    assert rig.ask(b"\x36\x02" + blob[254:508]) == negative(0x24, 0x36)


def test_the_node_relocks_after_an_activation(rigs):
    rig = rigs()
    assert rig.download(encode(gains())) == ACTIVATED
    assert rig.diag.session == 1 and not rig.diag.unlocked
    # the probe of the issue: gains with k_V = +5 without a key — refused at once
    rig.ask(b"\x10\x02")
    assert rig.ask(b"\x34\x00\x44" + bytes(8)) == negative(NRC_SECURITY_DENIED, 0x34)
    assert rig.node.gains.version == 7


def test_wrong_keys_lock_out_and_the_lockout_survives_a_restart(rigs):
    store, wall = MemoryParameterStore(), Wall()
    rig = rigs(store, wall)
    assert rig.wrong_key() == negative(NRC_INVALID_KEY, 0x27)
    assert rig.wrong_key() == negative(NRC_INVALID_KEY, 0x27)
    assert rig.wrong_key() == negative(NRC_EXCEEDED, 0x27)
    restarted = rigs(store, wall)  # same flash, same wall clock: a node restart
    restarted.ask(b"\x10\x02")
    assert restarted.ask(b"\x27\x01") == negative(NRC_DELAY, 0x27)
    wall.t += 10.1
    assert restarted.unlock() == b"\x67\x02"


def test_the_attempt_counter_survives_a_restart(rigs):
    store, wall = MemoryParameterStore(), Wall()
    rig = rigs(store, wall)
    rig.wrong_key()
    rig.wrong_key()
    restarted = rigs(store, wall)
    assert restarted.wrong_key() == negative(NRC_EXCEEDED, 0x27)


def test_a_tick_jump_does_not_lift_a_lockout(rigs):
    rig = rigs(MemoryParameterStore(encode(gains())))
    for _ in range(3):
        rig.wrong_key()
    rig.tick = 30_000
    rig.run(1)  # the lockstep clock jumps 30 s; the delay timer runs on the wall clock
    assert rig.wrong_key() == negative(NRC_DELAY, 0x27)


@pytest.mark.parametrize("record", [b"garbage", b'{"failed": -1, "locked_until_s": null}', b"[]", b"x" * 300])
def test_an_unreadable_security_record_counts_as_a_lockout(rigs, record):
    store = MemoryParameterStore()
    store.sibling("uds").write(record)
    rig = rigs(store)
    rig.ask(b"\x10\x02")
    assert rig.ask(b"\x27\x01") == negative(NRC_DELAY, 0x27)


def test_a_lockout_from_before_a_clock_restart_lasts_one_delay_at_most(rigs):
    store = MemoryParameterStore()
    store.sibling("uds").write(json.dumps({"failed": 0, "locked_until_s": 1e9}).encode())
    wall = Wall()
    rig = rigs(store, wall)
    rig.ask(b"\x10\x02")
    assert rig.ask(b"\x27\x01") == negative(NRC_DELAY, 0x27)
    wall.t += 10.1
    assert rig.unlock() == b"\x67\x02"


# --- what a node accepts -----------------------------------------------------------------------


def test_with_a_trusted_key_only_signed_gain_sets_are_taken(rigs):
    rig = rigs(trust=TRUST)
    assert rig.download(encode(gains())) == negative(NRC_SECURITY_DENIED, 0x31)
    assert "unsigned" in rig.diag.last_refusal
    raw = json.loads(encode(gains(), KEY))
    raw["controller"]["k_V"] = -5.0
    assert rig.download(rechecksummed(raw)) == negative(NRC_SECURITY_DENIED, 0x31)
    assert "does not verify" in rig.diag.last_refusal
    assert rig.store.read() is None and rig.node.state == NodeState.WAITING_FOR_GAINS
    signed = encode(gains(), KEY)
    assert rig.download(signed) == ACTIVATED
    assert rig.store.read() == signed and rig.node.state == NodeState.READY


def test_a_stored_set_that_is_not_signed_is_not_booted(rigs):
    rig = rigs(MemoryParameterStore(encode(gains())), trust=TRUST)
    assert rig.node.state == NodeState.WAITING_FOR_GAINS and rig.node.faults & Fault.BAD_GAINS
    assert "unsigned" in rig.node.gain_refusal


@pytest.mark.parametrize(
    ("edit", "nrc"),
    [
        (lambda raw: raw["controller"].update(k_V=5.0), NRC_OUT_OF_RANGE),
        (lambda raw: raw["limits"].update(vsc_max_V=1e300), NRC_OUT_OF_RANGE),
        (lambda raw: raw["controller"].update(k_V=float("nan")), NRC_PROGRAMMING),
        (lambda raw: raw["controller"].update(k_I_per_s=float("inf")), NRC_PROGRAMMING),
    ],
)
def test_implausible_and_nan_gains_are_refused_and_nothing_is_stored(rigs, edit, nrc):
    old = encode(gains())
    rig = rigs(MemoryParameterStore(old))
    raw = json.loads(encode(gains(version=8)))
    edit(raw)
    assert rig.download(rechecksummed(raw)) == negative(nrc, 0x31)
    assert rig.store.read() == old and rig.node.gains.version == 7
    assert rig.node.report()["uds"]["refused"] == 1
    again = rigs(rig.store)  # and it boots again, on the old set
    assert again.node.state == NodeState.READY and again.node.gains.version == 7


# --- the A/B bank ------------------------------------------------------------------------------


def running(rigs, store=None):
    rig = rigs(store or MemoryParameterStore(encode(gains())))
    rig.run(20)
    assert rig.node.state == NodeState.RUNNING
    return rig


def test_a_hot_swapped_set_is_confirmed_after_running_without_a_fault(rigs):
    rig = running(rigs)
    new = encode(gains(version=8))
    assert rig.download(new, hot=True) == ACTIVATED
    assert rig.node.probation.active and rig.ask(b"\x22\xd0\x04") == b"\x62\xd0\x04\x01"
    rig.run(40)  # 40 ms of the 50 ms probation
    assert rig.node.probation.active
    rig.run(20)
    assert not rig.node.probation.active and not rig.node.bank.pending
    assert rig.ask(b"\x22\xd0\x04") == b"\x62\xd0\x04\x00"
    assert rig.store.read() == new and rig.node.gains.version == 8


def test_a_set_that_faults_on_probation_is_reverted(rigs):
    old = encode(gains())
    rig = running(rigs, MemoryParameterStore(old))
    last = rig.node.output.command_V
    # a certified region too small for this operating point: the first tick leaves it
    assert rig.download(encode(gains(version=8, command_region_V=1e-3)), hot=True) == ACTIVATED
    rig.run(1)
    assert rig.node.gains.version == 7 and rig.store.read() == old
    assert rig.node.bank.reverts == 1 and "faulted on probation: reverted" in rig.node.gain_refusal
    assert rig.node.state == NodeState.RUNNING
    rig.run(1)
    assert abs(rig.node.output.command_V - last) < 0.05  # back on the old set, no jump


def test_a_set_still_on_probation_at_a_restart_is_not_booted(rigs):
    old = encode(gains())
    store = MemoryParameterStore(old)
    rig = running(rigs, store)
    assert rig.download(encode(gains(version=8)), hot=True) == ACTIVATED
    restarted = rigs(store)
    assert restarted.node.gains.version == 7 and store.read() == old
    assert "version 8 was not confirmed" in restarted.node.boot_note


def test_a_tick_jump_does_not_shorten_probation(rigs):
    rig = running(rigs)
    assert rig.download(encode(gains(version=8)), hot=True) == ACTIVATED
    rig.tick += 30_000  # a spoofed measurement 30 s ahead
    rig.run(1)
    assert rig.node.probation.active  # one tick is one tick, whatever its number


def test_the_confirm_routine_ends_probation_at_once(rigs):
    rig = running(rigs)
    assert rig.download(encode(gains(version=8)), hot=True) == ACTIVATED
    rig.unlock()
    assert rig.ask(b"\x31\x01\xff\x01") == b"\x71\x01\xff\x01\x00"
    assert not rig.node.probation.active and not rig.node.bank.pending
    rig.unlock()
    assert rig.ask(b"\x31\x01\xff\x01") == negative(NRC_CONDITIONS, 0x31)  # nothing on probation
    restarted = rigs(rig.store)
    assert restarted.node.gains.version == 8


def test_the_first_set_is_not_on_probation(rigs):
    rig = rigs()
    assert rig.download(encode(gains())) == ACTIVATED
    assert not rig.node.probation.active and not rig.node.bank.pending


def test_a_hard_reset_boots_the_confirmed_set_and_is_refused_while_running(rigs):
    old = encode(gains())
    rig = rigs(MemoryParameterStore(old))
    rig.node.on_raw(rig.plant_frame("PlantSync", {"Running": 0, "Mode": 0, "Tick": 0}))  # plant halted
    assert rig.download(encode(gains(version=8))) == ACTIVATED
    assert rig.node.state == NodeState.READY
    assert rig.node.probation.active and rig.node.gains.version == 8
    rig.unlock()
    assert rig.ask(b"\x11\x01") == b"\x51\x01"
    assert rig.node.gains.version == 7 and rig.store.read() == old and not rig.node.probation.active
    assert rig.diag.session == 1 and not rig.diag.unlocked
    assert rig.ask(b"\x11\x01") == negative(NRC_SECURITY_DENIED, 0x11)
    rig.node.on_raw(rig.plant_frame("PlantSync", {"Running": 1, "Mode": 0, "Tick": 1}))
    rig.run(20)
    rig.unlock()
    assert rig.ask(b"\x11\x01") == negative(NRC_CONDITIONS, 0x11)
    assert rig.node.state == NodeState.RUNNING
