"""The node's diagnostic server: UDS (ISO 14229) over ISO-TP (ISO 15765-2) for gain transfer.

Transport: can-isotp's ``TransportLayerLogic``, stepped from the node's own loop (no extra
thread), on the DBC's ``DGn_DiagRequest`` / ``DGn_DiagResponse`` IDs.

Services (the standard download pattern, because a gain set is a blob to be verified as a
whole before it is used — write-by-identifier would expose half-written parameters):

    0x10 DiagnosticSessionControl   01 default, 02 programming
    0x27 SecurityAccess             01 request seed, 02 send key; key = HMAC-SHA256(secret, seed)[:8];
                                    3 wrong keys lock the node out for ``lockout_s``
    0x34 RequestDownload            programming session and unlocked; size ≤ 64 KiB
    0x36 TransferData               block sequence counter checked
    0x37 RequestTransferExit
    0x31 RoutineControl 01 FF00     verify and activate the downloaded blob; option byte
                                    00 = only when not running, 01 = bumpless hot swap
    0x22 ReadDataByIdentifier       D001 gain-set version, D002 first 32 bits of its SHA-256,
                                    D003 node id

Every refusal is a negative response with its NRC; the reason is kept in ``last_refusal``.
"""

from __future__ import annotations

import hmac
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can
import isotp
from udsoncan import Response

from dcmg.contract.bus import BusPort
from dcmg.contract.gainfile import GainSet, decode, short_checksum
from dcmg.contract.uds import (
    DID_CHECKSUM,
    DID_NODE,
    DID_VERSION,
    MAX_BLOB,
    MAX_BLOCK,
    ROUTINE_ACTIVATE,
    derive_key,
)
from dcmg.errors import GainFileError
from dcmg.firmware_sim.hal import Clock

NRC = Response.Code
"""ISO 14229-1 negative response codes, by udsoncan's names."""


@dataclass
class Activation:
    """What the server asks the node to do with a verified gain set."""

    gains: GainSet
    blob: bytes
    hot_swap: bool


class DiagServer:
    """UDS server of one node. ``activate(Activation) -> str`` returns "" when the node took
    the gains, or the reason it refused (e.g. "converter running")."""

    def __init__(
        self,
        node_id: int,
        request_id: int,
        response_id: int,
        bus: BusPort,
        clock: Clock,
        secret: Callable[[], bytes | None],
        activate: Callable[[Activation], str],
        active: Callable[[], GainSet | None],
        lockout_s: float = 10.0,
        max_attempts: int = 3,
    ) -> None:
        self.node_id = node_id
        self.bus = bus
        self.clock = clock
        self.secret = secret
        self.activate = activate
        self.active = active
        self.lockout_s = lockout_s
        self.max_attempts = max_attempts
        self._rx: deque[isotp.CanMessage] = deque()
        self._response_id = response_id
        self.tp = isotp.TransportLayerLogic(
            rxfn=self._rxfn,
            txfn=self._txfn,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=request_id, txid=response_id),
            params={"tx_padding": 0x00, "blocking_send": False},
        )
        self.session = 1
        self.unlocked = False
        self._seed = b""
        self._failed = 0
        self._locked_until = -1e18
        self._blob: bytearray | None = None
        self._expected = 0
        self._seq = 1
        self._complete = False
        self.last_refusal = ""
        self.wrong_keys = 0

    # --- transport -------------------------------------------------------------------------
    def feed(self, raw: can.Message) -> None:
        self._rx.append(
            isotp.CanMessage(arbitration_id=raw.arbitration_id, data=bytes(raw.data), dlc=raw.dlc)
        )

    def _rxfn(self, timeout: float) -> isotp.CanMessage | None:  # noqa: ARG002 - isotp rxfn(timeout)
        return self._rx.popleft() if self._rx else None

    def _txfn(self, msg: isotp.CanMessage) -> None:
        self.bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=False))

    @property
    def idle(self) -> bool:
        """No frame waiting and no transfer in progress: :meth:`process` has nothing to do."""
        return not self._rx and not self.tp.transmitting() and not self.tp.is_rx_active()

    def process(self) -> None:
        """Step the transport and answer every complete request."""
        self.tp.process()
        while self.tp.available():
            request = self.tp.recv()
            if request:
                self.tp.send(self.handle(bytes(request)))
                self.tp.process()

    # --- services ----------------------------------------------------------------------------
    def _negative(self, sid: int, nrc: int, reason: str) -> bytes:
        self.last_refusal = reason
        return bytes([0x7F, sid, nrc])

    def handle(self, req: bytes) -> bytes:
        """One UDS request → its response (positive or negative)."""
        sid = req[0]
        handler = {
            0x10: self._session,
            0x27: self._security,
            0x34: self._request_download,
            0x36: self._transfer_data,
            0x37: self._transfer_exit,
            0x31: self._routine,
            0x22: self._read_did,
        }.get(sid)
        if handler is None:
            return self._negative(sid, NRC.ServiceNotSupported, f"service 0x{sid:02X} not supported")
        if len(req) < 2 and sid != 0x37:
            return self._negative(sid, NRC.IncorrectMessageLengthOrInvalidFormat, "request too short")
        return handler(req)

    def _session(self, req: bytes) -> bytes:
        sub = req[1] & 0x7F
        if sub not in (1, 2):
            return self._negative(0x10, NRC.SubFunctionNotSupported, f"session 0x{sub:02X} not supported")
        self.session = sub
        if sub == 1:
            self.unlocked = False
            self._blob = None
        return bytes([0x50, sub, 0x00, 0x32, 0x01, 0xF4])

    def _security(self, req: bytes) -> bytes:
        sub = req[1] & 0x7F
        now = self.clock.now()
        if now < self._locked_until:
            return self._negative(
                0x27, NRC.RequiredTimeDelayNotExpired, f"locked out for {self._locked_until - now:.1f} s more"
            )
        if self.session != 2:
            return self._negative(
                0x27, NRC.ConditionsNotCorrect, "security access needs the programming session"
            )
        if sub == 1:
            self._seed = os.urandom(8)
            return bytes([0x67, 0x01]) + self._seed
        if sub == 2:
            secret = self.secret()
            if not self._seed or secret is None:
                return self._negative(
                    0x27, NRC.RequestSequenceError, "no seed requested (or no grid known yet)"
                )
            ok = hmac.compare_digest(req[2:], derive_key(secret, self._seed))
            self._seed = b""
            if ok:
                self.unlocked, self._failed = True, 0
                return bytes([0x67, 0x02])
            self._failed += 1
            self.wrong_keys += 1
            if self._failed >= self.max_attempts:
                self._failed = 0
                self._locked_until = now + self.lockout_s
                return self._negative(
                    0x27,
                    NRC.ExceedNumberOfAttempts,
                    f"{self.max_attempts} wrong keys: locked out for {self.lockout_s:g} s",
                )
            return self._negative(0x27, NRC.InvalidKey, "wrong key")
        return self._negative(0x27, NRC.SubFunctionNotSupported, f"security level 0x{sub:02X} not supported")

    def _request_download(self, req: bytes) -> bytes:
        if self.session != 2:
            return self._negative(0x34, NRC.ConditionsNotCorrect, "download needs the programming session")
        if not self.unlocked:
            return self._negative(0x34, NRC.SecurityAccessDenied, "download needs security access")
        if len(req) < 3:
            return self._negative(0x34, NRC.IncorrectMessageLengthOrInvalidFormat, "request too short")
        alfid = req[2]
        n_addr, n_size = alfid & 0x0F, alfid >> 4
        if len(req) != 3 + n_addr + n_size or n_size == 0:
            return self._negative(
                0x34, NRC.IncorrectMessageLengthOrInvalidFormat, "bad address/length format"
            )
        size = int.from_bytes(req[3 + n_addr : 3 + n_addr + n_size], "big")
        if not 0 < size <= MAX_BLOB:
            return self._negative(0x34, NRC.RequestOutOfRange, f"blob size {size} B outside 1 … {MAX_BLOB} B")
        self._blob, self._expected, self._seq, self._complete = bytearray(), size, 1, False
        return bytes([0x74, 0x20]) + MAX_BLOCK.to_bytes(2, "big")

    def _transfer_data(self, req: bytes) -> bytes:
        if self._blob is None:
            return self._negative(0x36, NRC.RequestSequenceError, "no download in progress")
        if req[1] != self._seq:
            return self._negative(
                0x36, NRC.WrongBlockSequenceCounter, f"block {req[1]} received, {self._seq} expected"
            )
        chunk = req[2:]
        if len(self._blob) + len(chunk) > self._expected:
            self._blob = None
            return self._negative(0x36, NRC.TransferDataSuspended, "more data than announced")
        self._blob += chunk
        self._seq = (self._seq + 1) % 256
        return bytes([0x76, req[1]])

    def _transfer_exit(self, req: bytes) -> bytes:  # noqa: ARG002 - every service handler takes the request
        if self._blob is None or len(self._blob) != self._expected:
            got = 0 if self._blob is None else len(self._blob)
            return self._negative(
                0x37, NRC.RequestSequenceError, f"transfer incomplete ({got} of {self._expected} B)"
            )
        self._complete = True
        return bytes([0x77])

    def _routine(self, req: bytes) -> bytes:
        if len(req) < 4 or req[1] != 0x01:
            return self._negative(0x31, NRC.SubFunctionNotSupported, "only startRoutine is supported")
        rid = int.from_bytes(req[2:4], "big")
        if rid != ROUTINE_ACTIVATE:
            return self._negative(0x31, NRC.RequestOutOfRange, f"routine 0x{rid:04X} unknown")
        if not self.unlocked or self.session != 2:
            return self._negative(
                0x31, NRC.SecurityAccessDenied, "activation needs the programming session and security access"
            )
        if not self._complete or self._blob is None:
            return self._negative(0x31, NRC.RequestSequenceError, "no complete blob downloaded")
        hot = len(req) > 4 and req[4] == 0x01
        blob = bytes(self._blob)
        try:
            gains = decode(blob, node_id=self.node_id)
        except GainFileError as exc:
            self._blob, self._complete = None, False
            nrc = (
                NRC.RequestOutOfRange
                if exc.reason in ("node_id", "grid_hash")
                else NRC.GeneralProgrammingFailure
            )
            return self._negative(0x31, nrc, str(exc))
        refusal = self.activate(Activation(gains, blob, hot))
        if refusal:
            return self._negative(0x31, NRC.ConditionsNotCorrect, refusal)
        self._blob, self._complete = None, False
        return bytes([0x71, 0x01]) + rid.to_bytes(2, "big") + b"\x00"

    def _read_did(self, req: bytes) -> bytes:
        out = bytearray([0x62])
        g = self.active()
        for k in range(1, len(req) - 1, 2):
            did = int.from_bytes(req[k : k + 2], "big")
            if did == DID_VERSION:
                value = (g.version if g else 0).to_bytes(2, "big")
            elif did == DID_CHECKSUM:
                value = (short_checksum(g) if g else 0).to_bytes(4, "big")
            elif did == DID_NODE:
                value = bytes([self.node_id])
            else:
                return self._negative(0x22, NRC.RequestOutOfRange, f"DID 0x{did:04X} unknown")
            out += req[k : k + 2] + value
        return bytes(out)
