"""The node's diagnostic server: UDS (ISO 14229) over ISO-TP (ISO 15765-2) for gain transfer.

Transport: can-isotp's ``TransportLayerLogic``, stepped from the node's own loop (no extra
thread), on the DBC's ``DGn_DiagRequest`` / ``DGn_DiagResponse`` IDs.

Services (the standard download pattern, because a gain set is a blob to be verified as a
whole before it is used — write-by-identifier would expose half-written parameters):

    0x10 DiagnosticSessionControl   01 default, 02 programming
    0x3E TesterPresent              00 (0x80: no response): keeps a session alive
    0x11 ECUReset                   01 hard reset (unlocked, not running): reload the gain
                                    set from the bank as at power-on (a set on probation reverts)
    0x27 SecurityAccess             01 seed (16 bytes), 02 key = HMAC-SHA256(node's UDS key, seed)[:16];
                                    3 wrong keys start a delay (:mod:`.security_access`)
    0x34 RequestDownload            programming session and unlocked; size ≤ 64 KiB
    0x36 TransferData               block sequence counter checked
    0x37 RequestTransferExit
    0x31 RoutineControl 01 FF00     verify (checksum, signature, plausibility, node) and
                                    activate; option 00 = only when not running, 01 =
                                    bumpless hot swap; then the session ends (relocked)
    0x31 RoutineControl 01 FF01     confirm the gain set on probation
    0x22 ReadDataByIdentifier       D001 version, D002 first 32 bits of its SHA-256,
                                    D003 node id, D004 bank (0 confirmed, 1 on probation)

Session timing (ISO 14229-2 S3): a non-default session with no request for ``s3_s`` wall
seconds falls back to the default session, relocks and drops a download in progress.

Every refusal is a negative response with its NRC; the reason is kept in ``last_refusal``
and counted in ``refused``.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can
import isotp
from udsoncan import Response

from dcmg.contract.bus import BusPort
from dcmg.contract.gainfile import GainSet, decode, short_checksum
from dcmg.contract.uds import (
    DID_BANK,
    DID_CHECKSUM,
    DID_NODE,
    DID_VERSION,
    MAX_BLOB,
    MAX_BLOCK,
    ROUTINE_ACTIVATE,
    ROUTINE_CONFIRM,
    S3_SERVER_S,
    SEED_BYTES,
)
from dcmg.errors import GainFileError
from dcmg.firmware_sim.security_access import SecurityAccess, Verdict

NRC = Response.Code
"""ISO 14229-1 negative response codes, by udsoncan's names."""
DEFAULT_SESSION, PROGRAMMING_SESSION = 1, 2
_GAIN_NRC = {
    "node_id": NRC.RequestOutOfRange,
    "grid_hash": NRC.RequestOutOfRange,
    "plausibility": NRC.RequestOutOfRange,
    "signature": NRC.SecurityAccessDenied,
}
"""NRC of a refused gain set by :class:`GainFileError` reason (others: programming failure)."""


@dataclass
class Activation:
    """What the server asks the node to do with a verified gain set."""

    gains: GainSet
    blob: bytes
    hot_swap: bool


@dataclass(frozen=True)
class NodeHooks:
    """What the server may ask of its node."""

    activate: Callable[[Activation], str]
    """Take a verified set: "" when taken, else the reason (e.g. "converter running")."""
    confirm: Callable[[], str]
    """Confirm the set on probation: "" when confirmed, else the reason."""
    active: Callable[[], GainSet | None]
    pending: Callable[[], bool]
    reset: Callable[[], str]
    """Reload the gain set as at power-on: "" when done, else the reason."""
    trust: bytes | None = None
    """The raw Ed25519 key a downloaded set must be signed by (None: checksum only)."""


class DiagServer:
    """UDS server of one node; ``wall`` is the monotonic wall clock of the S3 timer [s]."""

    def __init__(
        self,
        node_id: int,
        request_id: int,
        response_id: int,
        bus: BusPort,
        security: SecurityAccess,
        hooks: NodeHooks,
        wall: Callable[[], float] = time.monotonic,
        s3_s: float = S3_SERVER_S,
    ) -> None:
        self.node_id, self.bus, self.security, self.hooks = node_id, bus, security, hooks
        self.wall, self.s3_s = wall, s3_s
        self._rx: deque[isotp.CanMessage] = deque()
        self.tp = isotp.TransportLayerLogic(
            rxfn=self._rxfn,
            txfn=self._txfn,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=request_id, txid=response_id),
            params={"tx_padding": 0x00, "blocking_send": False},
        )
        self.session = DEFAULT_SESSION
        self.unlocked = False
        self._last_request_s = wall()
        self._blob: bytearray | None = None
        self._expected = 0
        self._seq = 1
        self._complete = False
        self.last_refusal = ""
        self.refused = 0
        self.s3_timeouts = 0
        self.tester_present = 0

    @property
    def wrong_keys(self) -> int:
        return self.security.wrong_keys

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
                response = self.handle(bytes(request))
                if response:
                    self.tp.send(response)
                self.tp.process()

    # --- session timing ----------------------------------------------------------------------
    def check_timers(self) -> None:
        """End a non-default session that has had no request for S3 (call it often)."""
        if self.session != DEFAULT_SESSION and self.wall() - self._last_request_s > self.s3_s:
            self.s3_timeouts += 1
            self.last_refusal = f"no request for {self.s3_s:g} s (S3): back to the default session, relocked"
            self._to_default()

    def _to_default(self) -> None:
        self.session, self.unlocked = DEFAULT_SESSION, False
        self._blob, self._complete = None, False
        self.security.forget_seed()

    # --- services ----------------------------------------------------------------------------
    def _negative(self, sid: int, nrc: int, reason: str) -> bytes:
        self.last_refusal = reason
        self.refused += 1
        return bytes([0x7F, sid, nrc])

    def handle(self, req: bytes) -> bytes:
        """One UDS request → its response (positive or negative; empty: no response)."""
        self.check_timers()
        self._last_request_s = self.wall()
        sid = req[0]
        handler = {
            0x10: self._session,
            0x3E: self._tester_present,
            0x11: self._ecu_reset,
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
        if sub not in (DEFAULT_SESSION, PROGRAMMING_SESSION):
            return self._negative(0x10, NRC.SubFunctionNotSupported, f"session 0x{sub:02X} not supported")
        self._to_default()
        self.session = sub
        return bytes([0x50, sub, 0x00, 0x32, 0x01, 0xF4])  # P2 50 ms, P2* 5 s

    def _tester_present(self, req: bytes) -> bytes:
        if req[1] & 0x7F != 0:
            return self._negative(0x3E, NRC.SubFunctionNotSupported, "TesterPresent takes sub-function 00")
        self.tester_present += 1
        return b"" if req[1] & 0x80 else bytes([0x7E, 0x00])

    def _ecu_reset(self, req: bytes) -> bytes:
        if req[1] & 0x7F != 0x01:
            return self._negative(0x11, NRC.SubFunctionNotSupported, "only hardReset (01) is supported")
        if not self.unlocked or self.session != PROGRAMMING_SESSION:
            return self._negative(
                0x11, NRC.SecurityAccessDenied, "reset needs the programming session and security access"
            )
        refusal = self.hooks.reset()
        if refusal:
            return self._negative(0x11, NRC.ConditionsNotCorrect, refusal)
        self._to_default()  # a rebooted server starts in the default session, locked
        return b"" if req[1] & 0x80 else bytes([0x51, 0x01])

    def _security(self, req: bytes) -> bytes:
        sub = req[1] & 0x7F
        remaining = self.security.delay_remaining_s()
        if remaining > 0:
            return self._negative(
                0x27, NRC.RequiredTimeDelayNotExpired, f"locked out for {remaining:.1f} s more"
            )
        if self.session != PROGRAMMING_SESSION:
            return self._negative(
                0x27, NRC.ConditionsNotCorrect, "security access needs the programming session"
            )
        if sub == 1:
            seed = bytes(SEED_BYTES) if self.unlocked else self.security.new_seed()  # ISO: zeros
            return bytes([0x67, 0x01]) + seed
        if sub == 2:
            return self._send_key(req[2:])
        return self._negative(0x27, NRC.SubFunctionNotSupported, f"security level 0x{sub:02X} not supported")

    def _send_key(self, key: bytes) -> bytes:
        verdict = self.security.check(key)
        if verdict is Verdict.GRANTED:
            self.unlocked = True
            return bytes([0x67, 0x02])
        nrc = {
            Verdict.NO_SEED: NRC.RequestSequenceError,
            Verdict.WRONG: NRC.InvalidKey,
            Verdict.EXCEEDED: NRC.ExceedNumberOfAttempts,
        }[verdict]
        return self._negative(0x27, nrc, verdict.value)

    def _request_download(self, req: bytes) -> bytes:
        if self.session != PROGRAMMING_SESSION:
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
        if rid not in (ROUTINE_ACTIVATE, ROUTINE_CONFIRM):
            return self._negative(0x31, NRC.RequestOutOfRange, f"routine 0x{rid:04X} unknown")
        if not self.unlocked or self.session != PROGRAMMING_SESSION:
            return self._negative(
                0x31, NRC.SecurityAccessDenied, "routines need the programming session and security access"
            )
        if rid == ROUTINE_CONFIRM:
            reason = self.hooks.confirm()
            refusal = self._negative(0x31, NRC.ConditionsNotCorrect, reason) if reason else b""
        else:
            refusal = self._activate(req[4:5] == b"\x01")
        if refusal:
            return refusal
        self._to_default()  # done: relock, so nothing more is written without a new key
        return bytes([0x71, 0x01]) + rid.to_bytes(2, "big") + b"\x00"

    def _activate(self, hot: bool) -> bytes:
        """Verify and hand over the downloaded blob: the negative response, or b"" if taken."""
        if not self._complete or self._blob is None:
            return self._negative(0x31, NRC.RequestSequenceError, "no complete blob downloaded")
        blob = bytes(self._blob)
        try:
            gains = decode(blob, node_id=self.node_id, trust=self.hooks.trust)
        except GainFileError as exc:
            self._blob, self._complete = None, False
            return self._negative(0x31, _GAIN_NRC.get(exc.reason, NRC.GeneralProgrammingFailure), str(exc))
        refusal = self.hooks.activate(Activation(gains, blob, hot))
        if refusal:
            return self._negative(0x31, NRC.ConditionsNotCorrect, refusal)
        return b""

    def _did(self, did: int) -> bytes | None:
        g = self.hooks.active()
        if did == DID_VERSION:
            return (g.version if g else 0).to_bytes(2, "big")
        if did == DID_CHECKSUM:
            return (short_checksum(g) if g else 0).to_bytes(4, "big")
        if did == DID_NODE:
            return bytes([self.node_id])
        if did == DID_BANK:
            return bytes([int(self.hooks.pending())])
        return None

    def _read_did(self, req: bytes) -> bytes:
        out = bytearray([0x62])
        for k in range(1, len(req) - 1, 2):
            did = int.from_bytes(req[k : k + 2], "big")
            value = self._did(did)
            if value is None:
                return self._negative(0x22, NRC.RequestOutOfRange, f"DID 0x{did:04X} unknown")
            out += req[k : k + 2] + value
        return bytes(out)
