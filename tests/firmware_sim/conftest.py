"""Fixtures: a hand-made gain set, an in-process CAN channel, a node and a tester."""

from __future__ import annotations

import itertools

import can
import pytest

from dcmg.contract.gainfile import (
    CertificateSummary,
    ControllerGains,
    GainSet,
    InNeighbour,
    Limits,
    OperatingPointGains,
    Timeouts,
    Timing,
    encode,
)
from dcmg.contract.secoc import SecOC
from dcmg.contract.wire import Wire
from dcmg.firmware_sim.hal import MemoryParameterStore, TickClock
from dcmg.firmware_sim.node import Node, NodeConfig
from tests.harness import Tester

GRID_HASH = "ab" * 32
SECRET = bytes(range(32))
"""The installation secret of these tests' nodes and testers (any 32 bytes do)."""
_channels = itertools.count()


def make_gains(
    node_id: int = 1,
    neighbours=((2, 0.5),),
    grid_hash: str = GRID_HASH,
    control_period_s: float = 0.001,
    consensus_period_s: float = 0.01,
) -> GainSet:
    return GainSet(
        node_id=node_id,
        name=f"DG{node_id}",
        grid_name="test",
        grid_hash=grid_hash,
        version=7,
        operating_point=OperatingPointGains(
            V_ref_V=48.0, sharing_ratio=0.8, rated_current_A=16.0, I_t_ref_A=12.8, u_S_V=48.64
        ),
        controller=ControllerGains(k_V=-0.5, k_C_ohm=-3.5, k_I_per_s=-80.0, K_aw=0.6),
        limits=Limits(
            vsc_min_V=0.0, vsc_max_V=60.0, voltage_min_V=45.6, voltage_max_V=50.4, secondary_limit_V=2.4
        ),
        timing=Timing(control_period_s=control_period_s, consensus_period_s=consensus_period_s),
        timeouts=Timeouts(stale_link_s=3 * consensus_period_s, measurement_s=5 * control_period_s),
        in_neighbours=tuple(InNeighbour(node_id=j, gain_V_per_pu=k) for j, k in neighbours),
        certificate=CertificateSummary(
            method="dissipative", gamma=15.0, command_region_V=45.0, voltage_band_V=(45.6, 50.4)
        ),
    )


class AuthTester(Tester):
    """A tester that authenticates what it sends as the message's sender would (it holds
    the installation secret, as the plant and every node do); the freshness value is the
    frame's ``Tick`` or ``Seq`` as given."""

    def __init__(self, wire: Wire, bus: can.BusABC, secret: bytes | None = SECRET) -> None:
        super().__init__(wire, bus)
        self.secoc = SecOC(wire, secret)

    def send(self, name: str, signals: dict) -> None:
        fresh = signals.get("Tick", signals.get("Seq"))
        for msg in self.secoc.protect(name, signals, None if fresh is None else int(fresh)):
            self.bus.send(msg)


class ManualClock:
    """A real-time clock a test sets by hand (``t`` simulated seconds)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def follow_tick(self, tick: int, period_s: float) -> None:
        """Real time: the plant's tick does not set this clock."""

    def wall_s(self, sim_s: float) -> float:
        return sim_s


@pytest.fixture
def secret_file(tmp_path):
    """:data:`SECRET` as an installation secret file (mode 0600), for node processes."""
    path = tmp_path / "secret"
    path.write_text(SECRET.hex() + "\n", encoding="ascii")
    path.chmod(0o600)
    return path


@pytest.fixture
def wire():
    return Wire()


@pytest.fixture
def channel():
    name = f"test{next(_channels)}"
    buses = []

    def open_bus():
        bus = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        buses.append(bus)
        return bus

    yield open_bus
    for bus in buses:
        bus.shutdown()


@pytest.fixture
def make_node(wire, channel):
    def build(
        gain_bytes: bytes | None,
        node_id: int = 1,
        mode: str = "lockstep",
        clock=None,
        filters: bool = True,
        consensus_wait_s: float = 0.5,
        secret: bytes | None = SECRET,
    ):
        bus = channel()
        node = Node(
            NodeConfig(
                node_id=node_id,
                mode=mode,
                acceptance_filters=filters,
                consensus_wait_s=consensus_wait_s,
                secret=secret,
            ),
            wire,
            bus,
            bus,
            clock or TickClock(),
            MemoryParameterStore(gain_bytes),
        )
        node.boot()
        return node

    return build


@pytest.fixture
def tester(wire, channel):
    return AuthTester(wire, channel())


@pytest.fixture
def gains_bytes():
    return encode(make_gains())
