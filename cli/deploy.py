"""``dcmg deploy`` and ``dcmg nodes``: calibrate running nodes over CAN (ISO-TP + UDS)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dcmg.cli.secret import add_secret_option, add_trust_option
from dcmg.contract.secrets import ENV_SECRET_FILE, installation_secret
from dcmg.contract.states import NodeState
from dcmg.errors import DcmgError
from dcmg.runtime.bus_open import open_bus

# The gain-file codec (pydantic) and the UDS tester (udsoncan, isotp) are imported by
# `dcmg deploy` only: `dcmg nodes` runs as the compose healthcheck every few seconds, and
# on a small or emulated host every import shows.

#: The longest ``dcmg nodes --listen`` [s].
MAX_LISTEN_S = 3600.0


def add_microgrid_bus_options(parser: argparse.ArgumentParser) -> None:
    """Deployment and the node listing use only the microgrid bus (no HIL link). Anything not
    given is resolved by python-can (``CAN_INTERFACE``/``CAN_CHANNEL``, ``~/.canrc``)."""
    parser.add_argument(
        "--interface", help="python-can interface of the microgrid bus (e.g. socketcan, dcmg-loopback)"
    )
    parser.add_argument("--channel", help="channel of the microgrid bus (e.g. vcan1)")
    parser.add_argument("--bitrate", type=int, help="bitrate of the microgrid bus [bit/s]")


def register(sub: argparse._SubParsersAction) -> None:
    dep = sub.add_parser("deploy", help="deploy gain files to running nodes over CAN (ISO-TP + UDS)")
    dep.add_argument("gains", help="a gain file or a folder of node<N>.json")
    dep.add_argument("--node", type=int, action="append", help="only this node id (repeatable)")
    dep.add_argument("--hot-swap", action="store_true", help="activate on running nodes, bumpless")
    add_secret_option(dep)
    add_trust_option(dep)
    add_microgrid_bus_options(dep)
    dep.set_defaults(func=run_deploy)
    nodes = sub.add_parser("nodes", help="list the nodes on the bus from their heartbeats")
    nodes.add_argument("--listen", type=float, default=1.0, help="how long to listen for heartbeats [s]")
    add_secret_option(nodes)
    add_microgrid_bus_options(nodes)
    nodes.set_defaults(func=run_nodes)


def _files(spec: str, only: list[int] | None, trust: bytes | None) -> list[tuple[int, bytes]]:
    from dcmg.contract.gainfile import decode
    from dcmg.errors import GainFileError

    path = Path(spec)
    paths = sorted(path.glob("node*.json")) if path.is_dir() else [path]
    if not paths:
        raise DcmgError(f"deploy: no node<N>.json in {path}")
    out = []
    for p in paths:
        try:
            blob = p.read_bytes()
        except FileNotFoundError as exc:
            raise DcmgError(f"deploy: {p} not found") from exc
        try:  # refuse a bad or unsigned file before touching the bus
            node_id = decode(blob, trust=trust).node_id
        except GainFileError as exc:
            raise GainFileError(exc.reason, f"deploy: {p}: {exc}") from None
        if only is None or node_id in only:
            out.append((node_id, blob))
    return out


def run_deploy(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dcmg.contract.signing import trust_key
    from dcmg.runtime.deploy import deploy_blob, verify_readback

    files = _files(args.gains, args.node, trust_key(args.trust))
    secret = installation_secret(args.secret_file)
    if secret is None:
        raise DcmgError(
            f"deploy: expected the installation secret (--secret-file or ${ENV_SECRET_FILE}), found neither"
        )
    bus = open_bus(args.interface, args.channel, args.bitrate)
    try:
        for node_id, blob in files:
            with tqdm(total=len(blob), unit="B", desc=f"node {node_id}", file=sys.stderr, leave=False) as bar:

                def progress(done, total, bar=bar):  # noqa: ARG001 - deploy_blob's progress(done, total)
                    bar.update(done - bar.n)

                back = deploy_blob(bus, node_id, blob, secret, hot_swap=args.hot_swap, progress=progress)
            verify_readback(node_id, blob, back)
            note = " (on probation: confirmed once it runs without a fault)" if back.on_probation else ""
            print(
                f"node {node_id}: gain set version {back.version} active, checksum {back.checksum32:08x} "
                f"read back and matching{note}"
            )
    finally:
        bus.shutdown()
    return 0


def run_nodes(args: argparse.Namespace) -> int:
    """The nodes heard, one line each; exit 1 if none was heard or, with the secret, if a
    node's status did not verify (it is listed as unauthenticated, its claims not shown)."""
    from dcmg.runtime.discovery import listen_for_status

    if not args.listen > 0 or args.listen > MAX_LISTEN_S:  # also refuses NaN
        raise DcmgError(f"--listen: expected more than 0 and at most {MAX_LISTEN_S:g} s, found {args.listen}")
    secret = installation_secret(args.secret_file)
    bus = open_bus(args.interface, args.channel, args.bitrate)
    try:
        seen = listen_for_status(bus, args.listen, secret)
    finally:
        bus.shutdown()
    if not seen.nodes:
        print(f"no node heartbeat within {args.listen:g} s")
        return 1
    print(f"{'id':>3}  {'state':<16} {'gain version':>12}  checksum  faults")
    for node in seen.nodes:
        print(_node_row(node, seen.secret_given))
    if not seen.secret_given:
        print(f"status not verified: no installation secret (--secret-file or ${ENV_SECRET_FILE})")
    for reason, by_name in seen.refused.items():
        names = ", ".join(f"{n} {c}" for n, c in sorted(by_name.items()))
        print(f"refused ({reason.replace('_', ' ')}): {sum(by_name.values())} frames: {names}")
    return 1 if seen.unauthenticated() else 0


def _node_row(node, secret_given: bool) -> str:
    s = node.signals
    if s is None:
        return f"{node.node_id:>3}  {'unauthenticated':<16} {'-':>12}  {'-':<8}  - ({node.frames} status frames, none verified)"
    faults = [k.removeprefix("Fault") for k, v in s.items() if k.startswith("Fault") and v]
    claimed = "" if secret_given else " (claimed)"
    return (
        f"{node.node_id:>3}  {NodeState(int(s['State'])).name:<16} {int(s['GainVersion']):>12}  "
        f"{int(s['GainChecksum']):08x}  {', '.join(faults) or '-'}{claimed}"
    )
