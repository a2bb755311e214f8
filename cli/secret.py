"""``dcmg secret new PATH``: the installation secret every process of one microgrid shares."""

from __future__ import annotations

import argparse

from dcmg.contract.secrets import ENV_SECRET_FILE, new_secret_file

SECRET_FILE_HELP = (
    f"the installation secret (a file made by `dcmg secret new`, mode 0600; default: ${ENV_SECRET_FILE})"
)


def add_secret_option(parser: argparse.ArgumentParser) -> None:
    """``--secret-file`` for every process that authenticates frames or UDS access."""
    parser.add_argument("--secret-file", metavar="PATH", help=SECRET_FILE_HELP)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("secret", help="make the installation secret (keys for frames and UDS)")
    action = parser.add_subparsers(dest="secret_command", metavar="ACTION", required=True)
    new = action.add_parser("new", help="write a new random secret to PATH (mode 0600, never overwrites)")
    new.add_argument("path", help="where to write the secret file")
    new.set_defaults(func=run_new)


def run_new(args: argparse.Namespace) -> int:
    path = new_secret_file(args.path)
    print(f"wrote a new installation secret to {path} (mode 0600); pass it with --secret-file")
    return 0
