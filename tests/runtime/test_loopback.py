"""The loopback transport behaves like a CAN bus for python-can users."""

from __future__ import annotations

import select
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from dcmg.runtime.loopback import Hub
from tests.harness import wait_for

#: Receive timeout [s]: a frame normally arrives in microseconds; the bound only stops a
#: hang on a loaded machine, so it is generous. No test waits for a frame that must not come.
RECV_S = 30.0


@pytest.fixture
def hub(tmp_path):
    h = Hub(str(tmp_path / "bus.sock"), queue_frames=64)
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(timeout=RECV_S)


def _bus(hub, **kw):
    return can.Bus(interface="dcmg-loopback", channel=hub.channel, **kw)


def _msg(i, data=b"\x01"):
    return can.Message(arbitration_id=i, data=data, is_extended_id=False)


def test_frames_reach_other_clients_with_receive_timestamps(hub):
    a, b = _bus(hub), _bus(hub)
    try:
        before = time.time()
        a.send(_msg(0x123, b"\x01\x02\x03"))
        got = b.recv(RECV_S)
        assert got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02\x03" and got.is_rx
        assert before <= got.timestamp <= time.time()
        assert got.channel == "bus"
        # No echo by default: b's reply is the first frame a gets. An echo of a's own frame
        # would have been queued for a before it, as the hub forwards in one total order.
        b.send(_msg(0x124))
        assert a.recv(RECV_S).arbitration_id == 0x124
    finally:
        a.shutdown()
        b.shutdown()


def test_echo_of_own_frames_is_marked_tx(hub):
    a = _bus(hub, receive_own_messages=True)
    try:
        a.send(_msg(0x10))
        echo = a.recv(RECV_S)
        assert echo.arbitration_id == 0x10 and echo.is_rx is False
    finally:
        a.shutdown()


def test_one_total_order_for_all_receivers(hub):
    s1, s2, r1, r2 = (_bus(hub) for _ in range(4))
    try:
        for k in range(40):
            (s1 if k % 2 else s2).send(_msg(0x100 + k))
        seq1 = [r1.recv(RECV_S).arbitration_id for _ in range(40)]
        seq2 = [r2.recv(RECV_S).arbitration_id for _ in range(40)]
        assert seq1 == seq2
    finally:
        for b in (s1, s2, r1, r2):
            b.shutdown()


def test_filters(hub):
    a, b = _bus(hub), _bus(hub, can_filters=[{"can_id": 0x200, "can_mask": 0x7FF}])
    try:
        a.send(_msg(0x123))
        a.send(_msg(0x200))
        assert b.recv(RECV_S).arbitration_id == 0x200
    finally:
        a.shutdown()
        b.shutdown()


def test_one_write_is_split_by_every_client_s_own_filters(hub):
    """Several frames in one write (as the plant sends a tick), three clients with different
    acceptance filters: each receives exactly the frames it accepts, in order, and a client
    without filters all of them (the filter of one client once leaked into the next's)."""
    exact = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (0x80, 0x102)]
    masked = [{"can_id": 0x100, "can_mask": 0x7F0}]  # 0x100 … 0x10F, either id type
    a = _bus(hub)
    receivers = {
        "exact": _bus(hub, can_filters=exact),
        "masked": _bus(hub, can_filters=masked),
        "all": _bus(hub),
    }
    ids = [0x80, 0x101, 0x102, 0x103, 0x104, 0x200]
    expected = {"exact": [0x80, 0x102], "masked": [0x101, 0x102, 0x103, 0x104], "all": ids}
    try:
        wait_for(lambda: len(hub.clients) == 4, "four clients")
        for _ in range(3):  # the second write finds the clients' queues used by the first
            a.send_many([_msg(i) for i in ids])
        for name, bus in receivers.items():
            got = []
            while len(got) < 3 * len(expected[name]):
                msg = bus.recv(RECV_S)
                assert msg is not None, (name, got)
                got.append(msg.arbitration_id)
            assert got == 3 * expected[name], name  # in order: a leaked frame shows here
    finally:
        a.shutdown()
        for bus in receivers.values():
            bus.shutdown()


def test_slow_receiver_queue_is_bounded_and_drops_are_counted(hub):
    a, slow = _bus(hub), _bus(hub)
    try:
        for k in range(5000):
            a.send(_msg(0x100, k.to_bytes(2, "little")))
        # Once the hub has read all 5000 frames, each is either queued for the slow
        # receiver or counted as dropped: the account is final.
        wait_for(lambda: hub.frames == 5000, "the hub to read the 5000 frames")
        dropped = hub.dropped
        assert dropped > 0  # 5000 frames against a 64-frame queue
        received = 0
        while received + dropped < 5000:
            got = slow.recv(RECV_S)
            assert got is not None, f"{received} received + {dropped} dropped of 5000: frames lost"
            received += 1
        # Nothing beyond the 5000: a marker sent now, to the drained queue, comes next.
        a.send(_msg(0x7FF))
        assert slow.recv(RECV_S).arbitration_id == 0x7FF
        assert hub.dropped == dropped
    finally:
        a.shutdown()
        slow.shutdown()


def test_fileno_signals_readable_data(hub):
    import select

    a, b = _bus(hub), _bus(hub)
    try:
        assert b.fileno() >= 0
        a.send(_msg(0x1))
        ready, _, _ = select.select([b.fileno()], [], [], RECV_S)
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
    t.join(timeout=RECV_S)
    assert not t.is_alive()  # the hub has closed every client's socket
    with pytest.raises(can.CanOperationError):
        b.recv(RECV_S)
    b.shutdown()


def test_no_hub_is_a_clear_initialisation_error(tmp_path):
    with pytest.raises(can.CanInitializationError, match="no loopback hub at"):
        can.Bus(interface="dcmg-loopback", channel=str(tmp_path / "none.sock"), connect_timeout=0.2)


def test_python_can_logger_records_from_the_hub(hub, tmp_path):
    log = tmp_path / "out.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "dcmg-loopback", "-c", hub.channel, "-f", str(log)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        # python-can's logger stops on KeyboardInterrupt: give it Ctrl-C's default action even
        # when this test runs with SIGINT ignored (a background job of a non-interactive
        # shell inherits SIG_IGN, and so would the logger: it then never stops)
        preexec_fn=_default_sigint,
    )
    try:
        wait_for(lambda: _running(proc) and hub.clients, "python-can's logger to connect to the hub")
        a = _bus(hub)
        for k in range(5):
            a.send(_msg(0x101 + k, b"\xaa"))
        # The logger buffers its file; frames after the five push them out to disk, so
        # seeing them there means the logger has taken them off the bus.
        wait_for(lambda: _pad(a) and _running(proc) and _count_aa(log) == 5, "the logger to write 5 frames")
        a.shutdown()
    finally:
        proc.send_signal(signal.SIGINT)  # the logger flushes its file on Ctrl-C
        _, err = proc.communicate(timeout=60)
    lines = [line for line in log.read_text().splitlines() if "#AA" in line]
    assert [line.split()[2] for line in lines] == [f"{0x101 + k:03X}#AA" for k in range(5)], err


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _running(proc: subprocess.Popen) -> bool:
    if proc.poll() is not None:
        raise AssertionError(f"the logger exited with {proc.returncode}: {proc.stderr.read().decode()}")
    return True


def _pad(bus: can.BusABC) -> bool:
    """Send 20 filler frames (0x7FF, 0xBB), enough to push the logger's file buffer out."""
    for _ in range(20):
        bus.send(_msg(0x7FF, b"\xbb"))
    return True


def _count_aa(log) -> int:
    return log.read_text().count("#AA") if log.exists() else 0


def test_the_capture_s_candump_lines_are_python_can_s(tmp_path):
    """can.log is written from the hub's capture without a can.Message per frame; every kind
    of frame (standard, extended, remote, error; 0 … 8 data bytes) gives the line python-can's
    candump writer gives for the same frame as read back from the capture."""
    import io
    import random

    from can.io.canutils import CanutilsLogWriter

    from dcmg.runtime.loopback import (
        FLAG_ERROR,
        FLAG_EXTENDED,
        FLAG_REMOTE,
        RECORD,
        STAMP,
        candump_lines,
        read_capture,
    )

    rng = random.Random(7)
    path = tmp_path / "hil.cap"
    records = []
    for k in range(400):
        flags = rng.choice([0, 0, 0, FLAG_EXTENDED, FLAG_REMOTE, FLAG_EXTENDED | FLAG_REMOTE, FLAG_ERROR])
        arb = rng.randrange(1 << 29) if flags & FLAG_EXTENDED else rng.randrange(1 << 11)
        dlc = rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(dlc)).ljust(8, b"\0")
        records.append(
            STAMP.pack(1.7e9 + k * 1e-3 + rng.random() * 1e-4) + RECORD.pack(arb, flags, dlc, data)
        )
    path.write_bytes(b"".join(records) + records[0][:9])  # and a record cut short at the end
    text = io.StringIO()
    writer = CanutilsLogWriter(text)
    for msg in read_capture(path, "hil"):
        writer.on_message_received(msg)
    lines = [line for _, line in candump_lines(path, "hil")]
    assert len(lines) == 400 and "".join(lines) == text.getvalue()


def test_a_receiver_on_two_buses_reads_what_each_holds_in_order_and_through_its_filters(tmp_path):
    """contract.bus.Receiver (one select, then LoopbackBus.read_ready on each ready bus): the
    frames of both buses, each bus's in its order, filtered as the hub filters them; an
    empty wait returns nothing; a hub gone is python-can's error."""
    from dcmg.contract.bus import Receiver, accept_only

    hubs = [Hub(str(tmp_path / f"{name}.sock")) for name in ("hil", "can")]
    threads = [threading.Thread(target=h.serve, daemon=True) for h in hubs]
    for t in threads:
        t.start()
    senders = [_bus(h) for h in hubs]
    mine = [_bus(h) for h in hubs]
    try:
        accept_only(mine[0], [0x10, 0x11])
        receive = Receiver(mine)
        assert receive(0.0) == []
        senders[0].send_many([_msg(0x10, b"\x01"), _msg(0x12), _msg(0x11, b"\x02")])
        senders[1].send(_msg(0x20, b"\x03"))
        got: list[can.Message] = []
        wait_for(lambda: got.extend(receive(RECV_S)) or len(got) >= 3, "the three accepted frames", RECV_S)
        by_id = [(m.arbitration_id, bytes(m.data), m.channel) for m in got]
        assert sorted(by_id) == [(0x10, b"\x01", "hil"), (0x11, b"\x02", "hil"), (0x20, b"\x03", "can")]
        hil = [m.arbitration_id for m in got if m.channel == "hil"]
        assert hil == [0x10, 0x11]
        hubs[0].stop()
        threads[0].join(timeout=RECV_S)
        with pytest.raises(can.CanOperationError):
            for _ in range(3):  # the hub's close is seen as readable, then as the error
                receive(RECV_S)
    finally:
        for b in senders + mine:
            b.shutdown()
        hubs[1].stop()
        threads[1].join(timeout=RECV_S)


def test_a_receiver_woken_by_its_first_bus_only_reads_the_others_too(tmp_path):
    """``records(timeout, wake_on_first=True)`` waits for the first bus; what the second one
    holds by then comes with it, each bus's frames in order, and a wait that ends without the
    first bus still hands over the second's (nothing waits for a next wake-up)."""
    from dcmg.contract.bus import Receiver

    hubs = [Hub(str(tmp_path / f"{name}.sock")) for name in ("hil", "can")]
    threads = [threading.Thread(target=h.serve, daemon=True) for h in hubs]
    for t in threads:
        t.start()
    senders, mine = [_bus(h) for h in hubs], [_bus(h) for h in hubs]
    try:
        receive = Receiver(mine)
        senders[1].send(_msg(0x20, b"\x03"))
        readable = lambda: bool(select.select([mine[1].fileno()], [], [], 0)[0])  # noqa: E731
        wait_for(readable, "the second bus's frame in its socket", RECV_S)
        senders[0].send(_msg(0x10, b"\x01"))
        got: list = []
        wait_for(
            lambda: got.extend(receive.records(RECV_S, wake_on_first=True)) or len(got) >= 2, "both", RECV_S
        )
        assert [(r[0], r[3]) for r in got] == [(0x10, b"\x01"), (0x20, b"\x03")]
        senders[1].send(_msg(0x21, b"\x04"))
        wait_for(readable, "the second bus's next frame", RECV_S)
        assert [r[0] for r in receive.records(0.01, wake_on_first=True)] == [0x21]
    finally:
        for b in senders + mine:
            b.shutdown()
        for h, t in zip(hubs, threads, strict=True):
            h.stop()
            t.join(timeout=RECV_S)


def test_a_receiver_hands_over_frames_the_bus_read_ahead_without_waiting_for_the_socket(hub):
    """While a loopback bus waits for a filter acknowledgement it reads what comes with it;
    those frames are no longer on the socket, so a select alone would not see them."""
    from dcmg.contract.bus import Receiver, accept_only

    a, b, c = _bus(hub), _bus(hub), _bus(hub)
    try:
        accept_only(c, [0x99])  # the second bus of the receiver: nothing comes on it
        a.send(_msg(0x31, b"\x07"))
        wait_for(lambda: b._fill(RECV_S) or b.holds_frames(), "the frame read ahead", RECV_S)
        got = Receiver([b, c])(RECV_S)  # nothing more comes: a select would wait RECV_S
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x31, b"\x07")]
        assert not b.holds_frames()
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_records_are_the_frames_the_messages_carry_and_send_record_sends_as_send(hub):
    """read_ready_records / recv_batch_records hand over what read_ready / recv_batch do, as
    records and without the messages, filtered alike (also frames read before the filters
    were taken); send_record puts the same frame on the bus as send."""
    from dcmg.contract.bus import FLAG_EXTENDED, FLAG_REMOTE, Receiver, accept_only, record_of

    a, as_messages, as_records = _bus(hub), _bus(hub), _bus(hub)
    try:
        frames = [
            _msg(0x10, b"\x01\x02"),
            can.Message(arbitration_id=0x10, is_extended_id=True, data=b"\x03"),
            can.Message(arbitration_id=0x11, is_remote_frame=True, dlc=4, is_extended_id=False),
            _msg(0x12, b"\x04" * 8),
        ]
        a.send_many(frames)  # before the filters: python-can's filters choose
        accept_only(as_messages, [0x10, 0x11])
        accept_only(as_records, [0x10, 0x11])
        a.send_record(0x11, b"\x05\x06\x07")
        a.send(_msg(0x11, b"\x05\x06\x07"))
        a.send_record(0x12, b"")  # refused by both filters
        want = 4  # 0x10 standard, 0x11 remote, 0x11 twice (the filters take standard ids only)
        got_m: list = []
        got_r: list = []
        wait_for(
            lambda: got_m.extend(as_messages.recv_batch(RECV_S)) or len(got_m) >= want, "messages", RECV_S
        )
        wait_for(
            lambda: got_r.extend(as_records.recv_batch_records(RECV_S)) or len(got_r) >= want,
            "records",
            RECV_S,
        )
        assert [record_of(m) for m in got_m] == [
            r if not r[1] & FLAG_REMOTE else (*r[:3], b"") for r in got_r
        ]
        assert got_r[-2] == got_r[-1] == (0x11, 0, 3, b"\x05\x06\x07")
        assert len(got_r) == want and [r[0] for r in got_r] == [0x10, 0x11, 0x11, 0x11]
        assert not any(r[1] & FLAG_EXTENDED for r in got_r) and got_r[1][1] == FLAG_REMOTE
        a.send_record(0x10, b"\x08")
        receive = Receiver([as_records])
        more: list = []
        wait_for(lambda: more.extend(receive.records(RECV_S)) or more, "the last record", RECV_S)
        assert more == [(0x10, 0, 1, b"\x08")]
        with pytest.raises(can.CanOperationError):
            a.send_record(0x10, bytes(9))
    finally:
        for bus in (a, as_messages, as_records):
            bus.shutdown()


def test_send_records_puts_a_batch_on_the_bus_in_order_and_whole_for_every_client(hub):
    """One write of (id, payload) pairs (the plant's tick): a filtered node-like client, a
    plain python-can reader and a records reader each get every frame they accept, in order,
    as send_many of the same messages would have put them on the bus; a payload over 8 bytes
    sends nothing."""
    from dcmg.contract.bus import Receiver, accept_only, record_of

    sender, node, plain, records = _bus(hub), _bus(hub), _bus(hub), _bus(hub)
    batch = [(0x80, b"\x01\x02\x03"), (0x101, bytes(range(8))), (0x102, b""), (0x101, b"\xff")]
    try:
        accept_only(node, [0x80, 0x101])
        wait_for(lambda: len(hub.clients) == 4, "four clients")
        sender.send_records(batch)
        sender.send_many([_msg(fid, data) for fid, data in batch])
        with pytest.raises(can.CanOperationError):
            sender.send_records([(0x80, b"\x01"), (0x81, bytes(9))])
        sender.send_records([(0x7FF, b"\x00")])  # the end mark
        want = [(fid, 0, len(data), data) for fid, data in batch] * 2 + [(0x7FF, 0, 1, b"\x00")]
        got_plain: list = []
        while len(got_plain) < len(want):
            msg = plain.recv(RECV_S)
            assert msg is not None and msg.is_rx, got_plain
            got_plain.append(record_of(msg))
        assert got_plain == want
        receive, got_records = Receiver([records]), []
        wait_for(
            lambda: got_records.extend(receive.records(RECV_S)) or len(got_records) >= len(want), "records"
        )
        assert got_records == want
        got_node: list = []
        wait_for(lambda: got_node.extend(node.recv_batch_records(RECV_S)) or len(got_node) >= 6, "node's")
        assert got_node == [r for r in want if r[0] in (0x80, 0x101)]
    finally:
        for bus in (sender, node, plain, records):
            bus.shutdown()


def test_the_capture_holds_every_frame_of_batches_and_single_writes_in_bus_order(tmp_path):
    """The hub's capture (the run's CAN log) has every frame it forwarded, in the order it
    forwarded them, the frames of one write stamped with one receive time — whether a write
    held one frame or several, and whatever the clients' filters let through."""
    from dcmg.contract.bus import accept_only
    from dcmg.runtime.loopback import read_capture

    hub = Hub(str(tmp_path / "hil.sock"), capture=tmp_path / "hil.cap")
    serving = threading.Thread(target=hub.serve, daemon=True)
    serving.start()
    sender, reader = _bus(hub), _bus(hub)
    batch = [(0x80, b"\x01"), (0x101, b"\x02\x03"), (0x102, bytes(8))]
    try:
        accept_only(reader, [0x7FF])  # only the end mark: the capture does not depend on filters
        for k in range(50):
            sender.send_records(batch) if k % 2 else sender.send_record(0x181 + k % 4, bytes([k]))
        sender.send_record(0x7FF, b"")
        assert reader.recv(RECV_S).arbitration_id == 0x7FF
    finally:
        sender.shutdown()
        reader.shutdown()
        hub.stop()
        serving.join(timeout=RECV_S)
    got = list(read_capture(tmp_path / "hil.cap", "hil"))
    want = [r for k in range(50) for r in (batch if k % 2 else [(0x181 + k % 4, bytes([k]))])]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [*want, (0x7FF, b"")]
    stamps = [m.timestamp for m in got]
    batches = range(1, 100, 4)  # where each write of three frames starts
    assert stamps == sorted(stamps) and all(stamps[k] == stamps[k + 1] == stamps[k + 2] for k in batches)
