"""The CPU latency QoS request a real-time run holds (``/dev/cpu_dma_latency``)."""

from __future__ import annotations

import os
import struct

import pytest

from dcmg.errors import DcmgError
from dcmg.runtime.cpu_latency import CpuLatencyRefused, CpuLatencyRequest, check_request, request_for_run


def test_the_request_writes_the_latency_as_the_kernel_reads_it_and_ends_when_closed(tmp_path):
    device = tmp_path / "cpu_dma_latency"  # the interface's format: a native 32-bit integer
    device.write_bytes(b"")
    with CpuLatencyRequest(25, device) as req:
        assert req.held and device.read_bytes() == struct.pack("=i", 25)
        fd = req._fd
        os.fstat(fd)  # open while held: the kernel keeps a request as long as its file is open
    assert not req.held
    with pytest.raises(OSError):
        os.fstat(fd)
    req.close()  # twice is harmless


def test_a_bad_value_or_a_missing_interface_is_refused_by_name(tmp_path):
    with pytest.raises(DcmgError, match=r"--cpu-latency-us: expected 0 … 2000000000, found -5"):
        CpuLatencyRequest(-5, tmp_path / "x")
    missing = tmp_path / "none" / "cpu_dma_latency"
    with pytest.raises(CpuLatencyRefused, match=rf"cannot open {missing} \(No such file or directory\)"):
        CpuLatencyRequest(0, missing)


def test_a_run_holds_zero_in_real_time_by_default_and_nothing_in_lockstep(tmp_path):
    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    req, said = request_for_run("lockstep", None, device=device)
    assert req is None and said == "not requested" and device.read_bytes() == b""
    req, said = request_for_run("realtime", None, device=device)
    assert req is not None and said == "0 µs held (the real-time default)"
    assert device.read_bytes() == struct.pack("=i", 0)
    req.close()
    req, said = request_for_run("lockstep", 7, device=device)  # asked for: lockstep too
    assert req is not None and said == "7 µs held"
    req.close()
    assert request_for_run("realtime", 0, allowed=False, device=device) == (None, "not requested")


def test_without_the_interface_the_default_goes_on_and_says_why_but_a_request_asked_for_fails(tmp_path):
    missing = tmp_path / "cpu_dma_latency"
    req, said = request_for_run("realtime", None, device=missing)
    assert req is None and said.startswith(f"not held: CPU latency request of 0 µs: cannot open {missing}")
    with pytest.raises(CpuLatencyRefused):
        request_for_run("realtime", 0, device=missing)
    with pytest.raises(CpuLatencyRefused):  # what a run checks before anything starts
        check_request(0, device=missing)
    check_request(None, device=missing)  # nothing asked for: nothing to refuse


def test_up_refuses_a_request_it_cannot_hold_or_contradicting_flags_before_anything_starts(tmp_path, capsys):
    from dcmg.cli import main

    out = tmp_path / "run"
    argv = ["up", "--gains", str(tmp_path), "--out", str(out), "--cpu-latency-us", "5"]
    assert main([*argv, "--no-cpu-latency-request"]) == 2
    err = capsys.readouterr().err
    assert "--cpu-latency-us 5: expected no --no-cpu-latency-request with it, found both" in err
    assert main(["up", "--gains", str(tmp_path), "--out", str(out), "--cpu-latency-us", "-1"]) == 2
    assert "--cpu-latency-us: expected 0 … 2000000000, found -1" in capsys.readouterr().err
    assert not out.exists()


def held_by_default() -> str:
    """What a real-time run on this machine says of its default request."""
    try:
        CpuLatencyRequest(0).close()
    except CpuLatencyRefused:
        return "not held"
    return "0 µs held (the real-time default)"
