"""``dcmg dbc path``: where the installed DBC is, for cantools, SavvyCAN or CANoe."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("dbc", help="the CAN database (DBC) every frame follows")
    actions = parser.add_subparsers(dest="dbc_command", metavar="ACTION", required=True)
    path = actions.add_parser(
        "path",
        help="print the absolute path of the installed microgrid.dbc (e.g. cantools decode $(dcmg dbc path))",
    )
    path.set_defaults(func=run_path)


def run_path(_args: argparse.Namespace) -> int:
    from dcmg.dbc import dbc_path

    print(dbc_path().resolve())
    return 0
