"""``dcmg plant``: run the plant process (VSCs, lines, loads) for a scenario."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

import numpy as np

from dcmg.atomic import write_atomic
from dcmg.cli.grid import GRID_HELP, SCENARIO_HELP
from dcmg.cli.node import add_bus_options, open_buses
from dcmg.cli.options import MODE_HELP, MODES, RT_PRIORITY_HELP
from dcmg.cli.secret import add_secret_option
from dcmg.contract.secoc import INSECURE_HELP, frame_secret
from dcmg.contract.secrets import installation_secret
from dcmg.contract.wire import Wire
from dcmg.physics.grid import resolve_grid
from dcmg.physics.scenario import load_scenario
from dcmg.runtime.chunk_spool import read_chunks
from dcmg.runtime.gain_files import control_period_s, load_gain_dir
from dcmg.runtime.plant_process import PlantConfig, PlantProcess, PlantRecord
from dcmg.runtime.plant_trace import ARRAYS, SPOOL_NAME, write_npz
from dcmg.runtime.priority import realtime_priority
from dcmg.runtime.timer_slack import REALTIME_SLACK_NS, set_timer_slack


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("plant", help="run the plant process of the virtual microgrid")
    parser.add_argument("grid", nargs="?", help=GRID_HELP)
    parser.add_argument(
        "--gains",
        required=True,
        help="folder with the nodes' node<N>.json: the plant ticks with their control period",
    )
    parser.add_argument("--scenario", default="builtin:paper_10s", help=SCENARIO_HELP)
    parser.add_argument("--mode", choices=MODES, default="lockstep", help=MODE_HELP)
    parser.add_argument("--time-scale", type=float, default=1.0, help="real time: simulated s per wall s")
    parser.add_argument("--duration", type=float, help="run length [s] (default: the scenario's)")
    parser.add_argument(
        "--missing", choices=("hold", "zero"), default="hold", help="policy for a missing command"
    )
    parser.add_argument(
        "--out",
        default="out/run",
        help="folder for plant_trace.npz and plant.json (and, while it runs, the trace spooled as "
        f"{SPOOL_NAME})",
    )
    parser.add_argument("--rrd", help="write this process's rerun recording here")
    parser.add_argument(
        "--hold-before",
        type=int,
        nargs="*",
        default=[],
        metavar="TICK",
        help="lockstep: stop (SIGSTOP) before sending these ticks, for the launcher to execute a "
        "process fault at exactly that tick and continue the plant",
    )
    parser.add_argument("--rt-priority", type=int, metavar="N", help=RT_PRIORITY_HELP)
    add_secret_option(parser)
    parser.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    parser.add_argument(
        "--recording-id", default="dcmg-run", help="rerun recording id shared by the run's processes"
    )
    add_bus_options(parser)
    parser.set_defaults(func=run)


def record_plant(path, recording_id, grid, scenario, period_s, record: PlantRecord) -> None:
    """The plant's traces as rerun columns (see :mod:`dcmg.runtime.recording`), converted
    from its spool a batch at a time (the exit holds one batch, not the run). The recording
    appears at ``path`` only when whole; a damaged spool raises
    :class:`~dcmg.runtime.plant_trace.PlantSpoolError` naming it."""
    from dcmg.runtime.recording import whole_recording

    with whole_recording(path, recording_id, period_s) as rec:
        _record_trace(rec, grid, record)
        _record_limits_and_events(rec, grid, scenario, record)


def _record_trace(rec, grid, record: PlantRecord) -> None:
    trace = record.trace
    Pn = np.array(grid.rated_current_A())
    for batch in read_chunks(trace.path, trace.layout, keys=ARRAYS):
        ticks, a = batch.ticks, batch.values
        for i, dg in enumerate(grid.dg):
            name = f"dg{dg.id}"
            rec.scalars(f"/voltage/{name}", ticks, a["V_V"][:, i])
            rec.scalars(f"/current/{name}", ticks, a["I_t_A"][:, i])
            rec.scalars(f"/per_unit/{name}", ticks, a["I_t_A"][:, i] / Pn[i])
            rec.scalars(f"/command/{name}", ticks, a["command_V"][:, i])
            rec.scalars(f"/applied/{name}", ticks, a["applied_V"][:, i])
        for k in range(a["I_line_A"].shape[1]):
            rec.scalars(f"/line_current/line{k + 1}", ticks, a["I_line_A"][:, k])
        rec.stream.flush()  # into the file now: rerun's queue would otherwise grow to the run


def _record_limits_and_events(rec, grid, scenario, record: PlantRecord) -> None:
    ends = np.array([0, record.ticks - 1]) if record.ticks else np.array([0])
    rec.scalars("/limits/vsc_min", ends, np.full(ends.size, min(d.vsc_min_V for d in grid.dg)))
    rec.scalars("/limits/vsc_max", ends, np.full(ends.size, max(d.vsc_max_V for d in grid.dg)))
    ev = np.array(record.events, dtype=int).reshape(-1, 2)
    if ev.size:
        texts = []
        for _tick, idx in ev:
            e = scenario.event[int(idx)]
            parts = [f"{c}×{getattr(e, c):g}" for c in ("Z", "I", "P") if getattr(e, c) is not None]
            texts.append(f"t = {e.t_s:g} s: " + (" ".join(parts) or "event"))
        rec.texts("/events", ev[:, 0], texts)


TIGHT_SPIN_S = 5e-5
"""The real-time plant's spin before each tick with a 1 µs timer slack [s]."""


def realtime_spin_s() -> float:
    """How long the real-time plant spins before each tick [s]: 50 µs once its timer slack
    is 1 µs (its sleeps then end on time), else the 200 µs that cover the default 50 µs
    slack. A spin is CPU the nodes need on a small machine."""
    slack_ns = set_timer_slack()
    return TIGHT_SPIN_S if slack_ns is not None and slack_ns <= REALTIME_SLACK_NS else PlantConfig.spin_s


def run(args: argparse.Namespace) -> int:
    grid = resolve_grid(args.grid)
    period_s = control_period_s(grid, load_gain_dir(grid, args.gains))
    scenario = load_scenario(args.scenario)
    wire = Wire()
    config = PlantConfig(
        control_period_s=period_s,
        mode=args.mode,
        time_scale=args.time_scale,
        missing_policy=args.missing,
        hold_before_ticks=tuple(sorted(set(args.hold_before))),
        secret=frame_secret(installation_secret(args.secret_file), args.insecure, "plant"),
        **({"spin_s": realtime_spin_s()} if args.mode == "realtime" else {}),
    )
    Path(args.out).mkdir(parents=True, exist_ok=True)
    hil, net = open_buses(args)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    plant = None
    interrupted = False
    try:
        plant = PlantProcess(grid, scenario, wire, hil, net, config, Path(args.out) / SPOOL_NAME)
        _say_kept(plant)
        plant.wait_for_nodes()
        print(f"plant: {grid.n_dg} nodes reported; running {scenario.name} in {args.mode}", flush=True)
        with realtime_priority(getattr(args, "rt_priority", None)) as policy:
            plant.record.scheduling = policy
            record = plant.run(args.duration)
    except KeyboardInterrupt:  # SIGTERM/SIGINT mid-run: report the ticks that were whole
        if plant is None:
            raise
        interrupted, record = True, whole_ticks(plant.record)
    except BaseException:
        if plant is not None and not plant.record.ticks:  # nothing to keep for a later look
            plant.record.trace.close()
            plant.record.trace.path.unlink()
            plant.presence.close()
        raise
    finally:
        # the outputs below are written whole: a SIGTERM now would lose the run, and the
        # launcher's grace, then SIGKILL, bounds how long writing them may take
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for bus in {id(hil): hil, id(net): net}.values():
            bus.shutdown()
        if plant is not None:
            plant.record.trace.close()  # the ticks still in RAM, kept even if the run failed
    if interrupted and not record.ticks:
        record.trace.path.unlink()
        plant.presence.close()
        print("plant: stopped before its first tick; nothing to report", file=sys.stderr)
        return 128 + signal.SIGTERM
    info = write_outputs(args, grid, scenario, config.control_period_s, plant, interrupted)
    print(
        f"plant: {info['ticks']} ticks in {record.wall_s:.2f} s, {record.missed} missed and {record.late} late commands, "
        f"{record.duplicate} duplicate, {record.skipped_ticks} skipped ticks",
        file=sys.stderr,
    )
    return 128 + signal.SIGTERM if interrupted else 0


def _say_kept(plant: PlantProcess) -> None:
    for kept in (plant.record.trace.kept, plant.presence.kept):
        if kept is not None:
            print(f"plant: kept an earlier process's spool as {kept}", file=sys.stderr)


def write_outputs(args, grid, scenario, period_s: float, plant: PlantProcess, interrupted: bool) -> dict:
    """plant_trace.npz, plant.json and (with --rrd) the recording, each from the spool a
    batch at a time; the spool is removed once all are written (kept if one fails)."""
    record, out = plant.record, Path(args.out)
    write_npz(
        out / "plant_trace.npz", record.trace.path, record.trace.layout, record.ticks, period_s, record.events
    )
    info = {
        "ticks": record.ticks,
        "wall_s": record.wall_s,
        "loop_cpu_s": record.loop_cpu_s,
        "missed_commands": record.missed,
        "late_commands": record.late,
        "duplicate_commands": record.duplicate,
        "stale_commands": record.stale,
        "skipped_ticks": record.skipped_ticks,
        "scheduling": record.scheduling,
        "command_latency_s": record.latency_s,
        "interrupted": interrupted,
        **plant.presence.report(),
        "refused_frames": record.refused,
    }
    if args.mode == "realtime" and record.missed_by_dg:  # no presence in real time: the latch's count
        info["missed_by_node"] = {str(i): m for i, m in zip(plant.ids, record.missed_by_dg, strict=True)}
    write_atomic(out / "plant.json", (json.dumps(info, indent=2) + "\n").encode())
    plant.presence.close()
    if args.rrd:  # last: the slowest output, and the only one the run folder can do without
        record_plant(args.rrd, args.recording_id, grid, scenario, period_s, record)
    record.trace.path.unlink()
    return info


def whole_ticks(record: PlantRecord) -> PlantRecord:
    """The record cut to its whole ticks (a stop may land mid-tick: the trace holds only
    whole ticks, the events of the tick cut short are dropped)."""
    record.events = [(k, e) for k, e in record.events if k < record.ticks]
    return record
