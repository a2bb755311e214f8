"""``dcmg log``: decode, convert and plot CAN logs (candump .log, Vector .asc/.blf, .csv)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dcmg.errors import DcmgError

FORMATS = "candump .log, Vector .asc or .blf, .csv"


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("log", help="decode, convert and plot CAN logs")
    actions = parser.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    dec = actions.add_parser("decode", help="print every frame by signal name, with units; UDS decoded")
    dec.add_argument("file", help=f"CAN log ({FORMATS})")
    dec.add_argument("--limit", type=int, help="stop after this many frames")
    dec.set_defaults(func=run_decode)
    conv = actions.add_parser(
        "convert", help="convert a CAN log to another format by extension, one channel per bus"
    )
    conv.add_argument("file", help=f"CAN log to read ({FORMATS})")
    conv.add_argument("out", help="file to write; its extension (.log, .asc, .blf, .csv) picks the format")
    conv.set_defaults(func=run_convert)
    plot = actions.add_parser(
        "plot", help="plot signals over simulated time (PlantSync tick × period) to a PNG"
    )
    plot.add_argument("file", help=f"CAN log to read ({FORMATS})")
    plot.add_argument(
        "--signal",
        action="append",
        required=True,
        help="MESSAGE.SIGNAL, e.g. DG1_Measurement.Voltage (repeatable)",
    )
    plot.add_argument("--out", help="PNG to write (default: <log name>.plot.png next to the log)")
    plot.add_argument(
        "--period-s",
        type=float,
        help="control period [s] (default: from the log's PlantStatus simulated time and PlantSync ticks)",
    )
    plot.set_defaults(func=run_plot)


def run_decode(args: argparse.Namespace) -> int:
    from dcmg.runtime.log_decode import LogDecoder
    from dcmg.runtime.log_formats import read_log

    if args.limit is not None and args.limit < 0:
        raise DcmgError(f"log decode: --limit expects a count ≥ 0, found {args.limit}")
    decoder = LogDecoder()
    for count, msg in enumerate(read_log(args.file)):
        if args.limit is not None and count >= args.limit:
            break
        print(decoder.line(msg))
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from dcmg.runtime.log_formats import read_log, write_log

    if Path(args.out).resolve() == Path(args.file).resolve():
        raise DcmgError(f"log convert: the output {args.out} is the input file")
    count = write_log(read_log(args.file), args.out)
    print(f"wrote {count} frames to {args.out}")
    return 0


def run_plot(args: argparse.Namespace) -> int:
    from dcmg.atomic import write_atomic
    from dcmg.runtime.log_series import signal_series
    from dcmg.simulation.plots import signals_figure

    if args.period_s is not None and not args.period_s > 0:
        raise DcmgError(f"log plot: --period-s expects a period > 0 s, found {args.period_s}")
    out = Path(args.out) if args.out else Path(args.file).with_suffix(".plot.png")
    series = signal_series(Path(args.file), args.signal, args.period_s)
    curves = [(f"{s.message}.{s.signal}", s.unit, s.time_s, s.values) for s in series.signals]
    write_atomic(out, signals_figure(curves, title=Path(args.file).name))
    points = sum(len(s.time_s) for s in series.signals)
    print(f"wrote {out} ({points} points over {series.period_s * 1e3:g} ms ticks)")
    return 0
