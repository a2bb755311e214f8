"""The loopback transport behaves like a CAN bus for python-can users."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from dcmg.runtime.loopback import Hub


@pytest.fixture
def hub(tmp_path):
    h = Hub(str(tmp_path / "bus.sock"), queue_frames=64)
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(timeout=5)


def _bus(hub, **kw):
    return can.Bus(interface="dcmg-loopback", channel=hub.channel, **kw)


def _msg(i, data=b"\x01"):
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def test_frames_reach_other_clients_with_receive_timestamps(hub):
    a, b = _bus(hub), _bus(hub)
    try:
        before = time.time()
        a.send(_msg(0x123, b"\x01\x02\x03"))
        got = b.recv(2.0)
        assert got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03" and got.is_rx
        assert before <= got.timestamp <= time.time()
        assert got.channel == "bus"
        assert a.recv(0.2) is None  # no echo by default
    finally:
        a.shutdown()
        b.shutdown()


def test_echo_of_own_frames_is_marked_tx(hub):
    a = _bus(hub, receive_own_messages=True)
    try:
        a.send(_msg(0x10))
        echo = a.recv(2.0)
        assert echo.arbitration_id == 0x10 and echo.is_rx is False
    finally:
        a.shutdown()


def test_one_total_order_for_all_receivers(hub):
    s1, s2, r1, r2 = (_bus(hub) for _ in range(4))
    try:
        for k in range(40):
            (s1 if k % 2 else s2).send(_msg(0x100 + k))
        seq1 = [r1.recv(2.0).arbitration_id for _ in range(40)]
        seq2 = [r2.recv(2.0).arbitration_id for _ in range(40)]
        assert seq1 == seq2
    finally:
        for b in (s1, s2, r1, r2):
            b.shutdown()


def test_filters(hub):
    a, b = _bus(hub), _bus(hub, can_filters=[{"can_id": 0x200, "can_mask": 0x7FF}])
    try:
        a.send(_msg(0x123))
        a.send(_msg(0x200))
        assert b.recv(2.0).arbitration_id == 0x200
    finally:
        a.shutdown()
        b.shutdown()


def test_slow_receiver_queue_is_bounded_and_drops_are_counted(hub):
    a, slow = _bus(hub), _bus(hub)
    try:
        for k in range(5000):
            a.send(_msg(0x100, k.to_bytes(2, "little")))
        time.sleep(0.5)
        assert hub.dropped > 0
        # every frame is either delivered or counted as dropped; the hub may still be
        # forwarding when the sender is done (a loaded CI machine), so wait for the account
        received = 0
        deadline = time.monotonic() + 20.0
        while received + hub.dropped < 5000 and time.monotonic() < deadline:
            if slow.recv(0.05) is not None:
                received += 1
        while slow.recv(0.2) is not None:  # nothing may arrive beyond the 5000
            received += 1
        assert received + hub.dropped == 5000
    finally:
        a.shutdown()
        slow.shutdown()


def test_fileno_signals_readable_data(hub):
    import select

    a, b = _bus(hub), _bus(hub)
    try:
        assert b.fileno() >= 0
        a.send(_msg(0x1))
        ready, _, _ = select.select([b.fileno()], [], [], 2.0)
        assert ready and b.recv(0.0) is not None
    finally:
        a.shutdown()
        b.shutdown()


def test_lost_hub_raises_a_python_can_error(tmp_path):
    h = Hub(str(tmp_path / "gone.sock"))
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    b = can.Bus(interface="dcmg-loopback", channel=h.channel)
    h.stop()
    t.join(timeout=5)
    with pytest.raises(can.CanOperationError):
        b.recv(1.0)
    b.shutdown()


def test_no_hub_is_a_clear_initialisation_error(tmp_path):
    with pytest.raises(can.CanInitializationError, match="no loopback hub at"):
        can.Bus(interface="dcmg-loopback", channel=str(tmp_path / "none.sock"), connect_timeout=0.2)


def test_python_can_logger_records_from_the_hub(hub, tmp_path):
    log = tmp_path / "out.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "dcmg-loopback", "-c", hub.channel, "-f", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        time.sleep(2.0)  # python-can's logger imports slowly
        a = _bus(hub)
        for k in range(5):
            a.send(_msg(0x101 + k, b"\xaa"))
        time.sleep(0.5)
        a.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)  # the logger flushes its file on Ctrl-C
        proc.wait(timeout=20)
    lines = log.read_text().splitlines()
    assert sum("#AA" in line for line in lines) == 5
