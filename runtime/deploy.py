"""The tester side of gain deployment: udsoncan over can-isotp on the DBC's diagnostic IDs.

Sequence per node: programming session → security access (seed/key, the node's UDS key
derived from the installation secret) → RequestDownload → TransferData blocks (with
TesterPresent whenever the tester has been silent for :data:`TESTER_PRESENT_S`, so the
node's S3 timer never ends the session mid-transfer) → RequestTransferExit →
RoutineControl "verify and activate" (the node then relocks) → ReadDataByIdentifier of
version, checksum, node id and bank, compared with the blob.
"""

from __future__ import annotations

import copy
import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import isotp
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import NegativeResponseException, TimeoutException

from dcmg.contract.gainfile import decode, short_checksum
from dcmg.contract.uds import (
    DID_BANK,
    DID_CHECKSUM,
    DID_NODE,
    DID_VERSION,
    MAX_BLOCK,
    ROUTINE_ACTIVATE,
    ROUTINE_CONFIRM,
    TESTER_PRESENT_S,
    access_key,
    node_key,
)
from dcmg.contract.wire import Wire
from dcmg.errors import DcmgError


def nrc_name(code: int) -> str:
    """udsoncan's name of a negative response code, in words ("invalid key")."""
    name = udsoncan.Response.Code.get_name(code) or "unknown"
    return re.sub(r"(?<!^)(?=[A-Z])", " ", name).lower()


class DeployError(DcmgError, RuntimeError):
    """A node refused or did not answer a step of the deployment."""

    def __init__(self, node_id: int, step: str, nrc: int | None, detail: str) -> None:
        self.node_id, self.step, self.nrc = node_id, step, nrc
        code = f" (NRC 0x{nrc:02X} {nrc_name(nrc)})" if nrc is not None else ""
        super().__init__(f"node {node_id}: {step} refused{code}: {detail}")


@dataclass(frozen=True)
class ReadBack:
    node_id: int
    version: int
    checksum32: int
    on_probation: bool = False
    """The node keeps the set only once it confirms it (or reverts it after a fault)."""


def _client(bus: can.BusABC, node_id: int, secret: bytes, timeout_s: float) -> Client:
    wire = Wire()
    address = isotp.Address(
        isotp.AddressingMode.Normal_11bits,
        txid=wire.frame_id(wire.dg_message("DiagRequest", node_id)),
        rxid=wire.frame_id(wire.dg_message("DiagResponse", node_id)),
    )
    stack = isotp.CanStack(bus, address=address, params={"tx_padding": 0x00, "blocking_send": False})
    config = copy.deepcopy(udsoncan.configs.default_client_config)
    # udsoncan may call security_algo(level, seed, params) with keywords: the names stay
    key = node_key(secret, node_id)
    config["security_algo"] = lambda level, seed, params: access_key(key, seed)  # noqa: ARG005
    config["data_identifiers"] = {DID_VERSION: ">H", DID_CHECKSUM: ">I", DID_NODE: "B", DID_BANK: "B"}
    config["request_timeout"] = timeout_s
    config["p2_timeout"] = timeout_s
    config["p2_star_timeout"] = timeout_s
    # The node announces a real ECU's P2 (50 ms) in its session response; a node simulated
    # on a loaded host may answer later, so the tester keeps its own timeout_s instead.
    config["use_server_timing"] = False
    return Client(PythonIsoTpConnection(stack), config=config)


class _KeepAlive:
    """Sends TesterPresent when the tester has sent nothing for ``interval_s`` [s]."""

    def __init__(
        self, client: Client, wall: Callable[[], float], interval_s: float = TESTER_PRESENT_S
    ) -> None:
        self.client, self.wall, self.interval_s = client, wall, interval_s
        self.last_s = wall()
        self.sent = 0

    def sent_request(self) -> None:
        self.last_s = self.wall()

    def poke(self) -> None:
        if self.wall() - self.last_s >= self.interval_s:
            self.client.tester_present()
            self.sent += 1
            self.sent_request()


def _transfer(
    client: Client,
    keep: _KeepAlive,
    blob: bytes,
    progress: Callable[[int, int], None] | None,
    stop_after_bytes: int | None,
    node_id: int,
) -> None:
    chunk = MAX_BLOCK - 2
    seq = 1
    for start in range(0, len(blob), chunk):
        if stop_after_bytes is not None and start >= stop_after_bytes:
            raise DeployError(node_id, "transfer data", None, f"abandoned after {start} B on purpose")
        keep.poke()
        client.transfer_data(seq, blob[start : start + chunk])
        keep.sent_request()
        seq = (seq + 1) % 256
        if progress:
            progress(min(start + chunk, len(blob)), len(blob))


def _read_back(client: Client) -> ReadBack:
    resp = client.read_data_by_identifier([DID_VERSION, DID_CHECKSUM, DID_NODE, DID_BANK])
    values = {k: (v[0] if isinstance(v, tuple) else v) for k, v in resp.service_data.values.items()}
    return ReadBack(
        node_id=values[DID_NODE],
        version=values[DID_VERSION],
        checksum32=values[DID_CHECKSUM],
        on_probation=bool(values[DID_BANK]),
    )


def deploy_blob(
    bus: can.BusABC,
    node_id: int,
    blob: bytes,
    secret: bytes,
    *,
    hot_swap: bool = False,
    progress: Callable[[int, int], None] | None = None,
    stop_after_bytes: int | None = None,
    timeout_s: float = 2.0,
    wall: Callable[[], float] = time.monotonic,
) -> ReadBack:
    """Deploy one gain file to one node and read back what it activated.

    ``secret`` is the installation secret. ``stop_after_bytes`` abandons the transfer
    midway (for tests of interrupted transfers); ``wall`` is the clock of the TesterPresent
    interval [s].

    Raises
    ------
    DeployError
        Naming the step, the NRC and the node's reason class.
    """
    step = "connect"
    try:
        with _client(bus, node_id, secret, timeout_s) as client:
            keep = _KeepAlive(client, wall)
            step = "programming session"
            client.change_session(2)
            step = "security access"
            client.unlock_security_access(1)
            step = "request download"
            client.request_download(
                udsoncan.MemoryLocation(0, len(blob), address_format=32, memorysize_format=32)
            )
            keep.sent_request()
            step = "transfer data"
            _transfer(client, keep, blob, progress, stop_after_bytes, node_id)
            step = "request transfer exit"
            client.request_transfer_exit()
            step = "verify and activate"
            client.start_routine(ROUTINE_ACTIVATE, data=b"\x01" if hot_swap else b"\x00")
            step = "read back"
            return _read_back(client)
    except NegativeResponseException as exc:
        raise DeployError(node_id, step, exc.response.code, exc.response.code_name) from exc
    except TimeoutException as exc:
        raise DeployError(node_id, step, None, f"no answer within {timeout_s:g} s") from exc


def confirm_gains(bus: can.BusABC, node_id: int, secret: bytes, timeout_s: float = 2.0) -> ReadBack:
    """Confirm the gain set a node has on probation (it will not revert it)."""
    step = "connect"
    try:
        with _client(bus, node_id, secret, timeout_s) as client:
            step = "programming session"
            client.change_session(2)
            step = "security access"
            client.unlock_security_access(1)
            step = "confirm"
            client.start_routine(ROUTINE_CONFIRM)
            step = "read back"
            return _read_back(client)
    except NegativeResponseException as exc:
        raise DeployError(node_id, step, exc.response.code, exc.response.code_name) from exc
    except TimeoutException as exc:
        raise DeployError(node_id, step, None, f"no answer within {timeout_s:g} s") from exc


def verify_readback(node_id: int, blob: bytes, back: ReadBack) -> None:
    """Compare the read-back identity with the blob that was sent."""
    gains = decode(blob)
    expected = (node_id, gains.version, short_checksum(gains))
    got = (back.node_id, back.version, back.checksum32)
    if got != expected:
        raise DeployError(
            node_id, "read back", None, f"node reports (id, version, checksum) {got}, expected {expected}"
        )
