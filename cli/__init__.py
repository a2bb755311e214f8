"""The ``dcmg`` command: one entry point, one module per subcommand.

Project errors (:class:`~dcmg.errors.DcmgError`) print as ``error: <message>`` with exit
status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

if __name__ != "dcmg.cli":
    raise ImportError(f"import dcmg.cli, not {__name__}: the cli/ folder is the dcmg.cli package")

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from dcmg import __version__
from dcmg.errors import DcmgError

#: Every subcommand, in the order ``dcmg --help`` lists them: name → (module of dcmg.cli
#: whose ``register(subparsers)`` adds its parser and sets ``func``, one-line help). Only the
#: module of the command being run is imported, so ``dcmg --help`` or a ``dcmg node``
#: process never pays for the designer's, the simulator's or the plant's imports. A test
#: keeps these help lines equal to the ones the modules register.
COMMANDS = {
    "grid": ("grid", "check and show microgrid descriptions"),
    "design": ("design", "design and certify controller gains and the communication topology"),
    "simulate": ("simulate", "reference simulation of a scenario with the designed gains"),
    "compare": ("simulate", "run every controller on a scenario and compare"),
    "up": ("up", "run a virtual microgrid over CAN (plant + one process per DG)"),
    "report": ("report", "metrics, plot and recording of a run folder written by separate processes"),
    "log": ("log", "decode, convert and plot CAN logs"),
    "dbc": ("dbc", "the CAN database (DBC) every frame follows"),
    "deploy": ("deploy", "deploy gain files to running nodes over CAN (ISO-TP + UDS)"),
    "nodes": ("deploy", "list the nodes on the bus from their heartbeats"),
    "node": ("node", "run one embedded-style DG controller node"),
    "plant": ("plant", "run the plant process of the virtual microgrid"),
    "secret": ("secret", "make the installation secret (keys for frames and UDS)"),
    "demo": ("demo", "design the built-in grid and run it over CAN with the paper's scenario"),
}

EXIT_ERROR = 2


def _command_in(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` names (its first word that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``dcmg`` parser. With ``argv``, only the module of the command it names is
    imported and registered (the others are listed by name and help); without, all are."""
    parser = argparse.ArgumentParser(
        prog="dcmg",
        description="Design, certify and run distributed DC-microgrid controllers over CAN.",
    )
    parser.add_argument("--version", action="version", version=f"dcmg-hil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = None if argv is None else COMMANDS.get(_command_in(argv) or "", (None,))[0]
    registered: set[str] = set()
    for name, (module, help_line) in COMMANDS.items():
        if name in registered:
            continue
        if argv is None or module == chosen:
            importlib.import_module(f"dcmg.cli.{module}").register(sub)
            registered |= {n for n, (m, _) in COMMANDS.items() if m == module}
        else:
            sub.add_parser(name, help=help_line)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dcmg`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DcmgError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:
        # The reader of stdout left (`dcmg log decode … | head`): not an error of ours.
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - Python flushes stdout at exit
        return 0
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
