"""``dcmg log``: decode, convert and plot CAN logs (candump .log, Vector .asc and .blf)."""

from __future__ import annotations

import argparse
import io
from collections import defaultdict
from pathlib import Path

import can

from dcmg.atomic import write_atomic
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("log", help="decode, convert and plot CAN logs")
    actions = parser.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    dec = actions.add_parser("decode", help="print every frame decoded by signal name")
    dec.add_argument("file", help="CAN log (.log candump, .asc, .blf, …: python-can's readers)")
    dec.add_argument("--limit", type=int, help="stop after this many frames")
    dec.set_defaults(func=run_decode)
    conv = actions.add_parser(
        "convert", help="convert a CAN log to another format by extension (.asc, .blf, .log, .csv)"
    )
    conv.add_argument("file", help="CAN log to read (.log, .asc, .blf, …)")
    conv.add_argument("out", help="file to write; its extension picks the format")
    conv.set_defaults(func=run_convert)
    plot = actions.add_parser("plot", help="plot signals over time to a PNG")
    plot.add_argument("file", help="CAN log to read (.log, .asc, .blf, …)")
    plot.add_argument(
        "--signal",
        action="append",
        required=True,
        help="MESSAGE.SIGNAL, e.g. DG1_Measurement.Voltage (repeatable)",
    )
    plot.add_argument("--out", default="signals.png", help="PNG to write (default signals.png)")
    plot.set_defaults(func=run_plot)


def _reader(path: str):
    if not Path(path).exists():
        raise DcmgError(f"log: {path} not found")
    return can.LogReader(path)


def run_decode(args: argparse.Namespace) -> int:
    wire = Wire()
    for count, msg in enumerate(_reader(args.file)):
        if args.limit is not None and count >= args.limit:
            break
        frame = wire.decode(msg)
        if frame is None:
            print(
                f"{msg.timestamp:.6f} {msg.channel or '-'} 0x{msg.arbitration_id:03X} (not in the DBC or out of range)"
            )
            continue
        values = " ".join(f"{k}={v:g}" for k, v in frame.signals.items())
        print(f"{msg.timestamp:.6f} {msg.channel or '-'} {frame.name} {values}")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    count = 0
    with can.Logger(args.out) as writer:
        for msg in _reader(args.file):
            writer.on_message_received(msg)
            count += 1
    print(f"wrote {count} frames to {args.out}")
    return 0


def run_plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wire = Wire()
    wanted = {}
    for spec in args.signal:
        if "." not in spec:
            raise DcmgError(f"log plot: expected MESSAGE.SIGNAL, found {spec!r}")
        name, sig = spec.split(".", 1)
        msg = wire.message(name)
        if sig not in {s.name for s in msg.signals}:
            raise DcmgError(
                f"log plot: message {name} has no signal {sig!r}; it has {[s.name for s in msg.signals]}"
            )
        wanted.setdefault(name, []).append(sig)
    series = defaultdict(lambda: ([], []))
    t0 = None
    for msg in _reader(args.file):
        frame = wire.decode(msg)
        if frame is None or frame.name not in wanted:
            continue
        t0 = msg.timestamp if t0 is None else t0
        for sig in wanted[frame.name]:
            ts, vs = series[f"{frame.name}.{sig}"]
            ts.append(msg.timestamp - t0)
            vs.append(frame.signals[sig])
    fig, ax = plt.subplots(figsize=(10, 4))
    for label, (ts, vs) in series.items():
        ax.plot(ts, vs, lw=0.8, label=label)
    ax.set_xlabel("log time [s]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    write_atomic(args.out, buf.getvalue())
    print(f"wrote {args.out} ({sum(len(v[0]) for v in series.values())} points)")
    return 0
