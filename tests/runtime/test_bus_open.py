"""Opening a bus: one clear error, and none of python-can's own lines before it.

On a real SocketCAN stack a missing interface makes python-can log ``Could not access
SocketCAN device vcan9 …`` and, from the half-built bus's finaliser, ``SocketcanBus was not
properly shut down`` before it raises (seen in the VM, issue #20). The interfaces below do
the same in-process, registered the way python-can finds its backends."""

from __future__ import annotations

import gc
import logging
import threading
from typing import ClassVar

import can
import pytest

from dcmg.runtime.bus_open import BusOpenError, open_all, open_bus

LOG = logging.getLogger("can.dcmgtest")


class _MissingDevice(can.BusABC):
    """Fails like SocketcanBus on a missing interface: logs the error (the exception among
    the record's arguments, which keeps the half-built bus alive), raises, and never shuts
    down, so its finaliser warns when it is freed."""

    def __init__(self, channel=None, **_kwargs):
        try:
            raise OSError(19, "No such device")
        except OSError as error:
            LOG.error("Could not access test device %s (%s)", channel, error)
            raise

    def send(self, msg, timeout=None):
        pass


class _Chatty(can.bus.BusABC):
    """Opens, with a warning on the way (which must still reach the user)."""

    def __init__(self, channel=None, **kwargs):
        LOG.warning("test bus %s opened with a caveat", channel)
        super().__init__(channel=channel, **kwargs)

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):  # noqa: ARG002 - python-can's signature
        return None, False


@pytest.fixture(autouse=True)
def backends(monkeypatch):
    here = __name__
    monkeypatch.setitem(can.interfaces.BACKENDS, "dcmgtest-missing", (here, "_MissingDevice"))
    monkeypatch.setitem(can.interfaces.BACKENDS, "dcmgtest-chatty", (here, "_Chatty"))
    valid = can.util.VALID_INTERFACES | {"dcmgtest-missing", "dcmgtest-chatty"}
    monkeypatch.setattr(can.util, "VALID_INTERFACES", valid)


def test_a_bus_that_cannot_open_gives_one_error_naming_it_and_nothing_else(capfd, caplog):
    caplog.set_level(logging.DEBUG)
    with pytest.raises(BusOpenError) as err:
        open_bus("dcmgtest-missing", "vcan9")
    assert str(err.value) == (
        "cannot open CAN bus 'vcan9' with python-can interface 'dcmgtest-missing': [Errno 19] No such device"
    )
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""
    assert [r.getMessage() for r in caplog.records if r.name.startswith("can")] == []
    del err  # the error and its traceback: nothing of the failed bus may be left to warn later
    gc.collect()
    assert capfd.readouterr().err == ""
    assert [r.getMessage() for r in caplog.records if r.name.startswith("can")] == []


def test_what_python_can_logs_while_a_bus_opens_fine_is_passed_on(caplog):
    caplog.set_level(logging.DEBUG)
    bus = open_bus("dcmgtest-chatty", "x0")
    try:
        assert [r.getMessage() for r in caplog.records if r.name == "can.dcmgtest"] == [
            "test bus x0 opened with a caveat"
        ]
        assert logging.getLogger("can").propagate  # restored
    finally:
        bus.shutdown()


class _Counted(_Chatty):
    """Opens and counts its shutdowns."""

    shut: ClassVar[list[str]] = []

    def shutdown(self):
        _Counted.shut.append(self.channel_info)
        super().shutdown()


def test_when_a_later_bus_cannot_open_the_earlier_ones_are_shut_down(monkeypatch, capfd, caplog):
    """The launcher opens vcan0, then vcan9 is missing: vcan0 must not be left open (the VM
    printed python-can's "SocketcanBus was not properly shut down" after the error)."""
    monkeypatch.setitem(can.interfaces.BACKENDS, "dcmgtest-counted", (__name__, "_Counted"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {"dcmgtest-counted"})
    monkeypatch.setattr(_Counted, "shut", [])
    opens = {"vcan0": "dcmgtest-counted", "vcan9": "dcmgtest-missing"}
    with pytest.raises(BusOpenError, match="'vcan9'"):
        open_all(lambda ch: open_bus(opens[ch], ch), ["vcan0", "vcan9"])
    assert len(_Counted.shut) == 1
    gc.collect()
    assert "not properly shut down" not in capfd.readouterr().err
    assert not [r for r in caplog.records if "not properly shut down" in r.getMessage()]


def test_another_thread_s_python_can_records_are_not_held(monkeypatch, caplog):
    """A Notifier thread of a bus already open keeps logging while another bus opens (and
    fails): its record goes on, the opener's own is dropped with the failure."""
    caplog.set_level(logging.DEBUG)
    monkeypatch.setitem(can.interfaces.BACKENDS, "dcmgtest-other", (__name__, "_OtherThreadLogs"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {"dcmgtest-other"})
    with pytest.raises(BusOpenError):
        open_bus("dcmgtest-other", "vcan9")
    assert [r.getMessage() for r in caplog.records if r.name == "can.dcmgtest"] == ["from another thread"]


class _OtherThreadLogs(_MissingDevice):
    """While it opens, another thread logs; then it fails like a missing device."""

    def __init__(self, channel=None, **kwargs):
        other = threading.Thread(target=LOG.warning, args=("from another thread",))
        other.start()
        other.join()
        super().__init__(channel, **kwargs)
