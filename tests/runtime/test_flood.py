"""The loopback transport under a flood: no client fails, a lossless tap loses nothing."""

from __future__ import annotations

import threading

import can
import pytest

from dcmg.runtime.loopback import Hub
from tests.harness import wait_for

FLOOD = 20_000
GENUINE = 500


@pytest.fixture
def small_hub(tmp_path):
    """A hub whose ordinary clients hold only 64 frames: a flood overflows them at once."""
    h = Hub(str(tmp_path / "flood.sock"), queue_frames=64)
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(timeout=30)


def _bus(hub, **kw):
    return can.Bus(interface="dcmg-loopback", channel=hub.channel, **kw)


def _flood(bus, frame_id: int, n: int) -> threading.Thread:
    msg = can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False)
    t = threading.Thread(target=lambda: bus.send_many([msg] * n))
    t.start()
    return t


def test_a_client_polling_under_a_flood_of_its_own_ids_keeps_sending(small_hub):
    victim, flooder, tap = _bus(small_hub), _bus(small_hub), _bus(small_hub, lossless=True)
    got: list[can.Message] = []
    notifier = can.Notifier([tap], [got.append], timeout=0.05)
    try:
        victim.set_filters([{"can_id": 0x601, "can_mask": 0x7FF, "extended": False}])
        flood = _flood(flooder, 0x601, FLOOD)
        reply = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
        sent = 0
        while flood.is_alive() or sent < GENUINE:  # recv(0) between sends: the failing pattern
            victim.recv(0.0)
            victim.send(reply)
            sent += 1
        tap.sync()
        wait_for(lambda: tap.synced, "the tap to read its sync mark")
        assert sum(m.arbitration_id == 0x100 for m in got) == sent
        assert small_hub.dropped > 0  # the victim's 64-frame queue did overflow
    finally:
        notifier.stop()
        for b in (victim, flooder, tap):
            b.shutdown()


def test_a_lossless_tap_keeps_every_frame_of_a_flood_and_sync_marks_the_end(small_hub):
    tap, ordinary, flooder, genuine = (
        _bus(small_hub, lossless=True),
        _bus(small_hub),
        _bus(small_hub),
        _bus(small_hub),
    )
    got: list[can.Message] = []
    notifier = can.Notifier([tap], [got.append], timeout=0.05)
    try:
        flood = _flood(flooder, 0x7F0, FLOOD)
        for k in range(GENUINE):
            genuine.send(
                can.Message(arbitration_id=0x100, data=k.to_bytes(2, "little"), is_extended_id=False)
            )
        flood.join()
        tap.sync()
        wait_for(lambda: tap.synced, "the tap to read its sync mark")
        ids = [m.arbitration_id for m in got]
        assert ids.count(0x7F0) == FLOOD
        assert [int.from_bytes(m.data, "little") for m in got if m.arbitration_id == 0x100] == list(
            range(GENUINE)
        )
        assert small_hub.dropped > 0  # the ordinary client, not the tap, lost frames
    finally:
        notifier.stop()
        for b in (tap, ordinary, flooder, genuine):
            b.shutdown()
