"""The microgrid on a real Linux CAN stack (vcan), checked on the host from what one session
in the VM (or on a vcan host) left behind: the candump capture of both buses, the socketcan
and loopback run folders, the kernel's receive lists, the error case."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from dcmg.contract.wire import Wire
from dcmg.runtime.can_log import WaitingHeartbeats
from tests.realcan.capture import END, START, launcher_log_counts, read_candump, read_rcvlist, read_steps

pytestmark = pytest.mark.realcan

DBC = Path(__file__).parents[2] / "dbc" / "microgrid.dbc"
HIL, NET = "vcan0", "vcan1"
DG_IDS = (1, 2, 3, 4)


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


@pytest.fixture(scope="module")
def capture(realcan):
    return read_candump(realcan.out / "candump.log")


@pytest.fixture(scope="module")
def steps(realcan):
    steps = read_steps(realcan.out / "steps.tsv")
    for name, step in steps.items():
        realcan.note(f"step {name}: status {step.status}, {step.seconds} s wall")
    return steps


def _frame_id(db, name: str) -> int:
    return db.get_message_by_name(name).frame_id


def test_guest_reports_kernel_and_links(realcan):
    log = realcan.log
    kernel = next((line for line in log.splitlines() if "realcan guest: kernel " in line), None)
    if realcan.mode == "vm":
        assert kernel is not None, f"no kernel line in the guest log:\n{log}"
        realcan.note(kernel.removeprefix("realcan guest: "))
        for dev in (HIL, NET):
            assert f"{dev}: <NOARP,UP,LOWER_UP>" in log, f"{dev} is not up in the guest:\n{log}"
        assert log.count("link/can") >= 2
        details = log.split("ip -details link show vcan0:\n", 1)[1].split("realcan guest:", 1)[0]
        realcan.note("ip -details link show vcan0: " + " | ".join(s.strip() for s in details.splitlines()))
    else:
        assert "step socketcan" in log


def test_socketcan_run_completes_in_lockstep(realcan, steps):
    status = steps["socketcan"].status
    err = (realcan.out / "socketcan.err").read_text()
    assert status == 0, f"dcmg up over socketcan exited {status}:\n{err}"
    plant = realcan.plant("socketcan")
    assert plant["ticks"] == 300  # 0.3 s at the 1 ms control period
    assert plant["missed_commands"] == 0
    assert plant["late_commands"] == 0
    realcan.note(
        f"socketcan run: {plant['ticks']} ticks in {plant['wall_s']:.1f} s of lockstep "
        f"({plant['ticks'] * len(DG_IDS) / plant['wall_s']:.0f} node-steps/s)"
    )


def test_summary_names_each_bus_by_its_role(realcan, steps):
    # The launcher knows which channel is the HIL I/O link (--hil-channel vcan0): the
    # printed summary must not present it as a shared microgrid bus.
    assert steps["socketcan"].status == 0
    lines = [line for line in (realcan.out / "socketcan.out").read_text().splitlines() if HIL in line]
    assert lines, "the summary names no figure for vcan0"
    assert not [line for line in lines if "microgrid bus" in line], lines


def test_where_the_socketcan_run_spent_its_time(realcan, steps, capture, db):
    # From the kernel's timestamps: the first frame of a node (its first heartbeat, once
    # its process has started), the plant's first and last PlantSync, the end of `dcmg up`.
    step = steps["socketcan"]
    sync = [f.timestamp_s for f in capture.frames if f.frame_id == _frame_id(db, "PlantSync")]
    first = min(f.timestamp_s for f in capture.frames)
    assert step.start_s < first <= sync[0] <= sync[-1] < step.end_s
    realcan.note(
        f"socketcan run, {step.end_s - step.start_s:.0f} s: {first - step.start_s:.0f} s until a node's first "
        f"frame, {sync[0] - first:.0f} s more until the plant ticks, {sync[-1] - sync[0]:.0f} s of ticks, "
        f"{step.end_s - sync[-1]:.0f} s after the last tick (stopping, post-processing)"
    )


@pytest.mark.usefixtures("realcan")
def test_capture_is_bracketed_and_complete(capture):
    # Start markers before every frame of the run and end markers after, on both buses.
    assert {(m.channel, m.data) for m in capture.markers} == {
        (b, d) for b in (HIL, NET) for d in (START, END)
    }
    first_end = min(m.timestamp_s for m in capture.markers if m.data == END)
    last_start = max(m.timestamp_s for m in capture.markers if m.data == START)
    assert all(last_start <= f.timestamp_s <= first_end for f in capture.frames)
    drops = [line for line in capture.other_lines if "DROPCOUNT" in line]
    assert not drops, f"candump could not keep up: {drops}"
    assert capture.other_lines == ()


def test_every_captured_frame_decodes(realcan, capture, db):
    decoded = 0
    for frame in capture.frames:
        message = db.get_message_by_frame_id(frame.frame_id)
        assert len(frame.data) == message.length, f"{message.name}: DLC {len(frame.data)}"
        db.decode_message(frame.frame_id, frame.data)
        decoded += 1
    per_bus = capture.per_bus()
    assert decoded == len(capture.frames) > 0
    assert set(per_bus) == {HIL, NET}
    realcan.note(
        f"candump -L any: {len(capture.frames)} frames ({HIL} {per_bus[HIL]}, {NET} {per_bus[NET]}), "
        f"{decoded} decoded by cantools against dbc/microgrid.dbc"
    )


def test_each_frame_is_on_its_own_bus(capture, db):
    hil_ids = {_frame_id(db, "PlantSync")}
    for i in DG_IDS:
        hil_ids |= {_frame_id(db, f"DG{i}_Measurement"), _frame_id(db, f"DG{i}_Command")}
    on_wrong_bus = Counter(
        (f.channel, db.get_message_by_frame_id(f.frame_id).name)
        for f in capture.frames
        if (f.frame_id in hil_ids) != (f.channel == HIL)
    )
    assert not on_wrong_bus


def test_candump_saw_what_the_launcher_logged(realcan, capture):
    # Two independent listeners on the same kernel buses: the launcher's python-can logger
    # and candump. Each sees every frame the others send.
    launcher = launcher_log_counts(realcan.out / "socketcan" / "can.log")
    assert launcher == capture.per_bus_and_id()


def _in_run(frames, sync_id: int) -> list:
    """The (bus, frame id) of the frames from the plant's first PlantSync to its last (its
    halt), in order, without the nodes' heartbeats of the wait (the product's rule,
    :class:`~dcmg.runtime.can_log.WaitingHeartbeats`: one that landed just after the first
    PlantSync is still the wait's). ``frames``: (bus, frame id, data) in log order."""
    heartbeats = WaitingHeartbeats(Wire())
    waiting = [heartbeats.waiting(bus, fid, data) for bus, fid, data in frames]
    idx = [k for k, f in enumerate(frames) if f[1] == sync_id]
    if not idx:
        return []
    run = list(zip(frames, waiting, strict=True))[idx[0] : idx[-1] + 1]
    return [f[:2] for f, w in run if not w]


def test_tick_paced_traffic_equals_the_loopback_run(realcan, capture, db):
    # From the plant's first PlantSync to its halt every frame is paced by ticks (the
    # nodes' heartbeat timer stops at the first PlantSync), so the two runs send the same
    # frames; before it, the heartbeats of nodes waiting for the plant are wall-clock paced,
    # and one sent just before a node read the first PlantSync may land after it: it is
    # the wait's, by its content (State Ready before the node's first Running).
    sync_id = _frame_id(db, "PlantSync")
    real = [(f.channel, f.frame_id, f.data) for f in sorted(capture.frames, key=lambda f: f.timestamp_s)]
    logged = sorted(can.LogReader(str(realcan.out / "loopback" / "can.log")), key=lambda m: m.timestamp)
    loop = [(m.channel, m.arbitration_id, bytes(m.data)) for m in logged]
    by_name_real = Counter(db.get_message_by_frame_id(i).name for _, i in _in_run(real, sync_id))
    by_name_loop = Counter(db.get_message_by_frame_id(i).name for _, i in _in_run(loop, sync_id))
    assert by_name_real == by_name_loop
    ticks = realcan.plant("socketcan")["ticks"]
    for i in DG_IDS:  # one measurement and exactly one command per node and tick
        assert by_name_real[f"DG{i}_Measurement"] == by_name_real[f"DG{i}_Command"] == ticks
    waiting_real = len(real) - sum(by_name_real.values())
    waiting_loop = len(loop) - sum(by_name_loop.values())
    realcan.note(
        f"in the run (first PlantSync to the halt): {sum(by_name_real.values())} frames over socketcan and "
        f"over the loopback hub, status frames {sum(c for n, c in by_name_real.items() if 'Status' in n)}; "
        f"outside it (wall-clock heartbeats while waiting): {waiting_real} / {waiting_loop}"
    )


def test_plant_sync_is_one_per_tick_and_the_halt(realcan, capture, db):
    # PlantSync Running 1 starts each tick; one more, Running 0 with Tick = ticks, is the
    # plant's halt: it closes the last tick and tells the nodes the plant stopped.
    ticks = realcan.plant("socketcan")["ticks"]
    sync = [f for f in capture.frames if f.frame_id == _frame_id(db, "PlantSync")]
    decoded = [db.decode_message(f.frame_id, f.data, decode_choices=False) for f in sync]
    running = [d for d in decoded if d["Running"] == 1]
    assert [int(d["Tick"]) for d in running] == list(range(ticks))
    assert [(int(d["Tick"]), d["Running"]) for d in decoded[len(running) :]] == [(ticks, 0)]


def test_bus_load_figures_agree_with_the_loopback_run(realcan, steps):
    # The same scenario gives the same figures per bus role, whatever the bus is called.
    assert steps["socketcan"].status == steps["loopback"].status == 0
    real = json.loads((realcan.out / "socketcan" / "summary.json").read_text())["bus"]
    loop = json.loads((realcan.out / "loopback" / "summary.json").read_text())["bus"]
    assert {b["label"]: b["role"] for b in real.values()} == {HIL: "HIL I/O link", NET: "microgrid bus"}
    by_role = {b["role"]: b for b in loop.values()}
    for bus in real.values():
        other = by_role[bus["role"]]
        assert (bus["frames"], bus["load"]) == (other["frames"], other["load"]), bus["role"]
        realcan.note(
            f"{bus['label']} ({bus['role']}): {bus['frames']} frames in the run, {bus['load']:.1%} of "
            f"{bus['bitrate_bps']} bit/s, as over the loopback hub ({other['label']})"
        )


def test_plant_traces_are_equal_bit_for_bit(realcan, steps):
    assert steps["loopback"].status == 0, (realcan.out / "loopback.err").read_text()
    real = np.load(realcan.out / "socketcan" / "plant_trace.npz")
    loop = np.load(realcan.out / "loopback" / "plant_trace.npz")
    assert sorted(real.files) == sorted(loop.files)
    for key in real.files:
        assert real[key].dtype == loop[key].dtype, key
        assert real[key].shape == loop[key].shape, key
        assert real[key].tobytes() == loop[key].tobytes(), f"{key} differs between socketcan and loopback"
    host = np.load(realcan.out / "host" / "plant_trace.npz")
    diff = max(float(np.max(np.abs(real[k] - host[k]))) for k in ("V_V", "I_t_A", "command_V"))
    realcan.note(
        f"plant trace socketcan == loopback bit for bit; largest difference to the host's run {diff:.3g}"
    )


def _expected_filters(realcan, db) -> Counter:
    """(device, can_id) of every acceptance filter the plant and the nodes program."""
    want: Counter = Counter()
    for i in DG_IDS:
        gains = json.loads((realcan.out / "design" / f"node{i}.json").read_text())
        listen = {n["node_id"] for n in gains["in_neighbours"]} | {
            n["node_id"] for n in gains["secondary_neighbours"]
        }
        want[(HIL, _frame_id(db, f"DG{i}_Measurement"))] += 1
        want[(HIL, _frame_id(db, "PlantSync"))] += 1
        want[(NET, _frame_id(db, "PlantStatus"))] += 1
        want[(NET, _frame_id(db, "PlantStatusAuth"))] += 1
        want[(NET, _frame_id(db, f"DG{i}_DiagRequest"))] += 1
        for j in listen - {i}:
            want[(NET, _frame_id(db, f"DG{j}_Consensus"))] += 1
        want[(HIL, _frame_id(db, f"DG{i}_Command"))] += 1  # the plant's
        want[(NET, _frame_id(db, f"DG{i}_Status"))] += 1  # the plant's
        want[(NET, _frame_id(db, f"DG{i}_StatusAuth"))] += 1  # the plant's
    return want


def test_kernel_holds_the_filters_the_nodes_program(realcan, db):
    folder = realcan.out / "filters"
    assert folder.is_dir(), "no snapshot of the kernel's receive lists was taken during the run"
    assert not (folder / "late").exists(), "the snapshot was taken after the run had ended"
    tables = {p.name: read_rcvlist(p) for p in sorted(folder.glob("rcvlist_*"))}
    single_id = [f for name in ("rcvlist_fil", "rcvlist_sff") for f in tables.get(name, [])]
    got = Counter((f.device, f.can_id) for f in single_id if f.mask & 0x7FF == 0x7FF)
    assert got == _expected_filters(realcan, db)
    # Every program-side listener without filters (candump, the launcher's logger) is in
    # the "all" list; no process of the run accepts everything.
    realcan.note(
        "kernel receive lists: " + ", ".join(f"{name} {len(rows)} entries" for name, rows in tables.items())
    )


def test_a_missing_socketcan_channel_is_an_error(realcan, steps):
    status = steps["missing-channel"].status
    err = (realcan.out / "missing.err").read_text()
    assert status == 2, f"exit status {status}, stderr:\n{err}"
    # one line, the project's: nothing of python-can's before it (its log of the failure,
    # or "SocketcanBus was not properly shut down" from a bus left open) — seen in the VM
    assert err.splitlines() == [
        "error: cannot open CAN bus 'vcan9' with python-can interface 'socketcan': [Errno 19] No such device"
    ], err
