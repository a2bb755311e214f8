"""``dcmg secret new PATH``: the installation secret every process of one microgrid shares;
``dcmg secret signing-key PATH``: the designer's key that signs gain sets."""

from __future__ import annotations

import argparse

from dcmg.contract.secrets import ENV_SECRET_FILE, new_secret_file
from dcmg.contract.signing import ENV_TRUST, new_signing_key

SECRET_FILE_HELP = (
    f"the installation secret (a file made by `dcmg secret new`, mode 0600; default: ${ENV_SECRET_FILE})"
)


def add_secret_option(parser: argparse.ArgumentParser) -> None:
    """``--secret-file`` for every process that authenticates frames or UDS access."""
    parser.add_argument("--secret-file", metavar="PATH", help=SECRET_FILE_HELP)


def add_trust_option(parser: argparse.ArgumentParser) -> None:
    """``--trust`` for every process that verifies gain-set signatures."""
    parser.add_argument(
        "--trust",
        metavar="PATH",
        help="the designer's public key (PEM, from `dcmg secret signing-key`): refuse gain sets it did "
        f"not sign (default: ${ENV_TRUST}; neither: the checksum alone is checked)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("secret", help="make the installation secret (keys for frames and UDS)")
    action = parser.add_subparsers(dest="secret_command", metavar="ACTION", required=True)
    new = action.add_parser("new", help="write a new random secret to PATH (mode 0600, never overwrites)")
    new.add_argument("path", help="where to write the secret file")
    new.set_defaults(func=run_new)
    key = action.add_parser(
        "signing-key",
        help="write a new Ed25519 gain-signing key to PATH (mode 0600) and its public key to PATH.pub",
    )
    key.add_argument("path", help="where to write the private key (never overwrites)")
    key.set_defaults(func=run_signing_key)


def run_new(args: argparse.Namespace) -> int:
    path = new_secret_file(args.path)
    print(f"wrote a new installation secret to {path} (mode 0600); pass it with --secret-file")
    return 0


def run_signing_key(args: argparse.Namespace) -> int:
    private, public = new_signing_key(args.path)
    print(
        f"wrote a new signing key to {private} (mode 0600; `dcmg design --signing-key {private}`) and its "
        f"public key to {public} (`--trust {public}` for nodes and `dcmg deploy`)"
    )
    return 0
