"""Opening a bus: one clear error, and none of python-can's own lines before it.

On a real SocketCAN stack a missing interface makes python-can log ``Could not access
SocketCAN device vcan9 …`` and, from the half-built bus's finaliser, ``SocketcanBus was not
properly shut down`` before it raises (seen in the VM, issue #20). The interfaces below do
the same in-process, registered the way python-can finds its backends."""

from __future__ import annotations

import logging

import can
import pytest

from dcmg.runtime.bus_open import BusOpenError, open_bus

LOG = logging.getLogger("can.dcmgtest")


class _MissingDevice(can.BusABC):
    """Fails like SocketcanBus on a missing interface: logs, raises, never shuts down."""

    def __init__(self, channel=None, **_kwargs):
        LOG.error("Could not access test device %s (no such device)", channel)
        raise OSError(19, "No such device")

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
