"""``dcmg node``: run one DG controller node as its own process until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

import can

from dcmg.atomic import write_atomic
from dcmg.cli.options import RT_PRIORITY_HELP
from dcmg.cli.secret import add_secret_option, add_trust_option
from dcmg.contract.secoc import INSECURE_HELP, frame_secret
from dcmg.contract.secrets import installation_secret
from dcmg.contract.signing import trust_key
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError
from dcmg.firmware_sim.hal import FileParameterStore, MonotonicClock, TickClock
from dcmg.firmware_sim.node import Node, NodeConfig
from dcmg.runtime.bus_open import open_all, open_bus
from dcmg.runtime.priority import realtime_priority
from dcmg.runtime.telemetry_spool import TelemetrySpool, TelemetrySpoolError, read_spool


def add_bus_options(parser: argparse.ArgumentParser) -> None:
    """Bus options shared by every process. Anything not given is resolved by python-can
    (``CAN_INTERFACE``/``CAN_CHANNEL`` environment, ``~/.canrc``)."""
    parser.add_argument(
        "--interface", help="python-can interface of the microgrid bus (e.g. socketcan, dcmg-loopback)"
    )
    parser.add_argument("--channel", help="channel of the microgrid bus (e.g. vcan1)")
    parser.add_argument("--bitrate", type=int, help="bitrate of the microgrid bus [bit/s]")
    parser.add_argument("--hil-interface", help="interface of the HIL I/O bus (default: the microgrid bus's)")
    parser.add_argument(
        "--hil-channel", help="channel of the HIL I/O bus (default: the same bus as --channel)"
    )


def open_buses(args: argparse.Namespace) -> tuple[can.BusABC, can.BusABC]:
    if args.hil_channel is None and args.hil_interface is None:
        net = open_bus(args.interface, args.channel, args.bitrate)
        return net, net
    net, hil = open_all(
        lambda how: open_bus(*how),
        [
            (args.interface, args.channel, args.bitrate),
            (args.hil_interface or args.interface, args.hil_channel or args.channel),
        ],
    )
    return hil, net


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("node", help="run one embedded-style DG controller node")
    parser.add_argument("--id", type=int, required=True, help="node id (the DG's id in the grid file)")
    parser.add_argument("--gains", required=True, help="gain file; the node's parameter store")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument(
        "--time-scale", type=float, default=1.0, help="real time: simulated s per wall s (as the plant's)"
    )
    parser.add_argument(
        "--rrd",
        help="write this node's rerun recording here at exit (its telemetry is spooled to disk "
        "beside it, as NAME.spool, while it runs)",
    )
    parser.add_argument(
        "--report",
        metavar="PATH",
        help="write the node's final state, faults, counters and gain version here at exit (JSON)",
    )
    parser.add_argument(
        "--health-file",
        metavar="PATH",
        help="keep here the state the node's last status frame said (READY, RUNNING, …: one word, "
        "replaced atomically when it changes; removed at start), for a container healthcheck that "
        "costs no process start beyond the shell's",
    )
    add_secret_option(parser)
    add_trust_option(parser)
    parser.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    parser.add_argument("--rt-priority", type=int, metavar="N", help=RT_PRIORITY_HELP)
    parser.add_argument(
        "--recording-id", default="dcmg-run", help="rerun recording id shared by the run's processes"
    )
    add_bus_options(parser)
    parser.set_defaults(func=run)


ENTITIES = {
    "integrator_Vs": "integrator",
    "u_L": "u_L",
    "u_G": "u_G",
    "u_unlimited": "u_unlimited",
    "state": "state",
    "rejected": "rejected",
    "saturated": "saturated",
}
"""Telemetry row key → the rerun entity under /node/dgN (the spool's columns, in order)."""


def spool_path(rrd: str | Path) -> Path:
    """Where a node spools its telemetry while it runs: beside its recording, ``nodeN.spool``."""
    return Path(rrd).with_suffix(".spool")


def kept_spools(spool: Path) -> list[Path]:
    """The spools earlier processes of this node left in this run (set aside as NAME.K when
    a restarted node found them), oldest first."""
    found = []
    for p in spool.parent.glob(spool.name + ".*"):
        suffix = p.name[len(spool.name) + 1 :]
        if suffix.isdigit():
            found.append((int(suffix), p))
    return [p for _, p in sorted(found)]


def record_node(path: str | Path, recording_id: str, node_id: int, period_s: float, spool: Path) -> None:
    """The node's internals as rerun columns, converted from its spool at exit a batch at a
    time (the exit holds one batch, not the run), after the spools its dead predecessors in
    this run left (:func:`kept_spools`: their ticks come first). The recording appears at
    ``path`` only when whole, and the spools are then removed. A damaged spool of this
    process raises :class:`~dcmg.runtime.telemetry_spool.TelemetrySpoolError` naming it, and
    is kept; a predecessor's (a process killed while it wrote) gives the batches read before
    the damage, is named on stderr, and is kept."""
    from dcmg.runtime.recording import whole_recording

    done: list[Path] = []
    with whole_recording(path, recording_id, period_s) as rec:
        for kept in kept_spools(spool):
            try:
                _record_spool(rec, node_id, kept)
                done.append(kept)
            except TelemetrySpoolError as exc:
                print(f"node {node_id}: an earlier process's spool is damaged: {exc}; kept", file=sys.stderr)
        _record_spool(rec, node_id, spool)
    for converted in (*done, spool):
        converted.unlink()


def _record_spool(rec, node_id: int, spool: Path) -> None:
    """Every batch of ``spool`` into the recording ``rec``."""
    import numpy as np

    base = f"/node/dg{node_id}"
    for batch in read_spool(spool, tuple(ENTITIES)):
        for key, entity in ENTITIES.items():
            rec.scalars(f"{base}/{entity}", batch.ticks, batch.values[key])
        for j, ages in sorted(batch.ages.items()):
            rec.scalars(f"{base}/neighbour_age/dg{j}", batch.ticks, np.where(np.isinf(ages), np.nan, ages))
        rec.stream.flush()  # into the file now: rerun's queue would otherwise grow to the run


def write_report(path: str, node: Node, cpu_s: float | None = None) -> None:
    """The node's final account as JSON, written atomically (a reader never sees half);
    ``cpu_s``: the process's CPU time while it served the buses [s]."""
    report = node.report() | ({} if cpu_s is None else {"cpu_s": cpu_s})
    write_atomic(path, (json.dumps(report, indent=2) + "\n").encode("utf-8"))


class HealthFile:
    """The state the node's latest status frame said, in a file (one word and a newline), for
    a healthcheck such as ``grep -qx READY PATH``: rewritten atomically when a status frame
    carried another state (or the file is gone), so a reader never sees half a word.
    Removed first thing when the node starts (:meth:`clear`), so a restarted node is not
    taken for healthy on its predecessor's word while it boots."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._sent, self._said = 0, None

    @staticmethod
    def clear(path: str | Path | None) -> None:
        if path:
            Path(path).unlink(missing_ok=True)

    def update(self, node: Node) -> None:
        """Call after each turn of the node: cheap when no status frame went out."""
        sent = node.counters.status_sent
        if sent == self._sent:
            return
        self._sent, state = sent, node.state
        if state != self._said or not self.path.exists():
            write_atomic(self.path, f"{state.name}\n".encode("ascii"))
            self._said = state


def _serve(node: Node, stopped, health: HealthFile | None = None) -> can.CanError | None:
    """Serve until ``stopped()``, then stop the node; returns the error when the bus went away
    instead (a hub stopped first, an adapter unplugged): nothing can be sent then, so the
    node is not stopped on the bus, only its report and recording are written."""
    try:
        while not stopped():
            node.serve()
            if health is not None:
                health.update(node)
        node.stop()
        if health is not None:
            health.update(node)
    except can.CanError as exc:
        return exc
    return None


def _node_on_buses(args: argparse.Namespace, make_node):
    """Open the buses, then the telemetry spool and ``make_node(hil, net, spool)``; when
    either fails, the buses are shut down before the error goes on. (hil, net, node, spool)."""
    hil, net = open_buses(args)
    try:
        telemetry = TelemetrySpool(spool_path(args.rrd), tuple(ENTITIES)) if args.rrd else None
        return hil, net, make_node(hil, net, telemetry), telemetry
    except BaseException:
        for bus in {id(hil): hil, id(net): net}.values():
            bus.shutdown()
        raise


def run(args: argparse.Namespace) -> int:
    HealthFile.clear(args.health_file)
    wire = Wire()
    if not 1 <= args.id <= wire.max_nodes():
        raise DcmgError(f"node id: expected 1 … {wire.max_nodes()} (the DBC's DG frames), found {args.id}")
    store = FileParameterStore(args.gains)
    # lockstep time is the plant's tick × the gain file's control period
    clock = TickClock() if args.mode == "lockstep" else MonotonicClock(args.time_scale)
    config = NodeConfig(
        node_id=args.id,
        mode=args.mode,
        secret=frame_secret(installation_secret(args.secret_file), args.insecure, f"node {args.id}"),
        trust=trust_key(args.trust),
    )
    # The buses last: every configuration error above is reported with no bus left open.
    hil, net, node, telemetry = _node_on_buses(
        args, lambda h, n, t: Node(config, wire, h, n, clock, store, t)
    )
    if telemetry is not None and telemetry.kept is not None:
        print(
            f"node {args.id}: kept an earlier process's telemetry spool as {telemetry.kept}", file=sys.stderr
        )
    stopping = False

    def on_signal(signum, _frame):  # noqa: ARG001 - signal handler signature
        nonlocal stopping
        stopping = True

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    cpu0 = None
    try:
        health = HealthFile(args.health_file) if args.health_file else None
        node.boot()
        print(f"node {args.id}: {node.state.name} {node.gain_refusal} {node.boot_note}".rstrip(), flush=True)
        cpu0 = time.process_time()
        with realtime_priority(getattr(args, "rt_priority", None)):
            lost_bus = _serve(node, lambda: stopping, health)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for bus in {id(hil): hil, id(net): net}.values():
            bus.shutdown()
        try:
            if args.report:
                write_report(args.report, node, time.process_time() - cpu0 if cpu0 is not None else None)
        finally:
            if telemetry is not None:
                telemetry.close()  # the ticks still in RAM, kept even if the run failed
    if args.rrd:
        record_node(args.rrd, args.recording_id, args.id, node.period_s, telemetry.path)
    c = node.counters
    print(
        f"node {args.id}: stopped after {c.ticks} ticks, {c.commands_sent} commands, "
        f"{c.meas_rejected + c.consensus_rejected} rejected frames, {c.deadline_misses} late ticks",
        file=sys.stderr,
        flush=True,
    )
    if lost_bus is not None and not stopping:  # asked to stop and the bus went too: a stop
        print(
            f"node {args.id}: stopped: the CAN bus was lost ({lost_bus}); report and recording written",
            file=sys.stderr,
        )
        return 1
    return 0
