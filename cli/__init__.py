"""The ``dcmg`` command: one entry point, one module per subcommand.

Project errors (:class:`~dcmg.errors.DcmgError`) print as ``error: <message>`` with exit
status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

if __name__ != "dcmg.cli":
    raise ImportError(f"import dcmg.cli, not {__name__}: the cli/ folder is the dcmg.cli package")

import argparse
import os
import sys
from collections.abc import Sequence

from dcmg import __version__
from dcmg.cli import dbc, demo, deploy, design, grid, log, node, plant, secret, simulate, up
from dcmg.errors import DcmgError

#: The subcommand modules, in the order ``dcmg --help`` lists them. Each provides
#: ``register(subparsers)`` which adds its parser and sets ``func``.
SUBCOMMANDS = (grid, design, simulate, up, log, dbc, deploy, node, plant, secret, demo)

EXIT_ERROR = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dcmg",
        description="Design, certify and run distributed DC-microgrid controllers over CAN.",
    )
    parser.add_argument("--version", action="version", version=f"dcmg-hil {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dcmg`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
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
