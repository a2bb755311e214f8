"""Which nodes are on the bus, from their Status heartbeats, and whether to believe them.

A DGn_Status frame uses all 8 bytes, so its MAC travels in the DGn_StatusAuth frame after it
(:mod:`dcmg.contract.secoc`). With the installation secret, a status is taken only once its
authenticator verifies; a node whose status frames never verify is listed as
*unauthenticated* (what it claims is not shown as fact) and every refused frame is counted
by reason. Without a secret nothing can be verified and every status is shown as claimed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can

from dcmg.contract.secoc import AUTH_SUFFIX, SecOC
from dcmg.contract.wire import Wire

STATUS = "_Status"


@dataclass(frozen=True)
class NodeSeen:
    """One node id whose Status frames were on the bus."""

    node_id: int
    frames: int
    """DGn_Status frames received (verified or not)."""
    signals: dict | None
    """The last status taken: verified with a secret, as claimed without; None if none verified."""
    authenticated: bool
    """The status was verified by its authenticator (never without a secret)."""


@dataclass(frozen=True)
class Discovery:
    nodes: tuple[NodeSeen, ...]
    refused: dict[str, dict[str, int]]
    """Reason (bad_mac, replayed, implausible, unpaired) → message name → frames refused."""
    secret_given: bool

    @property
    def refused_total(self) -> int:
        return sum(sum(v.values()) for v in self.refused.values())

    def unauthenticated(self) -> tuple[int, ...]:
        """Ids of the nodes whose status did not verify (with a secret)."""
        return tuple(n.node_id for n in self.nodes if self.secret_given and not n.authenticated)


def _node_id(name: str) -> int:
    return int(name[2 : name.index("_")])


def listen_for_status(
    bus: can.BusABC, listen_s: float, secret: bytes | None, wire: Wire | None = None
) -> Discovery:
    """Status heartbeats on ``bus`` for ``listen_s`` of wall time [s], verified with ``secret``."""
    wire = wire or Wire()
    secoc = SecOC(wire, secret)
    frames: dict[int, int] = {}
    taken: dict[int, dict] = {}
    end = time.monotonic() + listen_s
    while time.monotonic() < end:
        msg = bus.recv(0.05)
        frame = wire.decode(msg) if msg is not None else None
        if frame is None or not frame.name.startswith("DG"):
            continue
        if frame.name.endswith(STATUS):
            frames[_node_id(frame.name)] = frames.get(_node_id(frame.name), 0) + 1
        elif not frame.name.endswith(STATUS + AUTH_SUFFIX):
            continue
        verified = secoc.verify(msg, frame)
        if verified is not None:  # with a secret: the status its authenticator vouched for
            taken[_node_id(verified.name)] = verified.signals
    nodes = tuple(
        NodeSeen(i, frames[i], taken.get(i), secret is not None and i in taken) for i in sorted(frames)
    )
    return Discovery(nodes, {k: v for k, v in secoc.rejects.by_message().items() if v}, secret is not None)
