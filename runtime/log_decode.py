"""A CAN log as text: each frame by message and signal name, value tables as their names
(``State=Ready``), physical values with their unit and the DBC's resolution, integers exact,
and the diagnostic frames as the ISO-TP transfer and UDS messages they carry.

Frames are checked by :class:`~dcmg.contract.wire.Wire` (length, range); one it refuses is
printed as refused and counted there, never shown as if valid. ISO-TP frames are parsed by
can-isotp's PDU parser and the reassembled payloads by udsoncan's request/response parsers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can
import isotp
import udsoncan
from isotp.protocol import PDU

from dcmg.contract.wire import Wire

#: DBC unit strings that name no physical unit and are left out of the text.
NOT_UNITS = frozenset({"", "enum", "flag", "hash", "version", "count", "tick", "raw"})
DIAG_REQUEST, DIAG_RESPONSE = "DiagRequest", "DiagResponse"


def format_value(signal, value: float) -> str:
    """One signal's value as text: its choice name, an exact integer, or a decimal at the
    signal's resolution, followed by its unit."""
    if signal.choices and int(value) in signal.choices and float(value).is_integer():
        return str(signal.choices[int(value)])
    scale = float(signal.scale)
    if scale.is_integer() and float(signal.offset).is_integer():
        text = str(round(value))
    else:
        text = f"{value:.{max(0, math.ceil(-math.log10(scale)))}f}"
    unit = signal.unit or ""
    return text if unit in NOT_UNITS else f"{text} {unit}"


@dataclass
class _Transfer:
    """An ISO-TP multi-frame transfer being reassembled."""

    length: int
    data: bytearray
    next_seq: int = 1


@dataclass
class IsoTpConversation:
    """Reassembles the ISO-TP transfers of every diagnostic ID and names the UDS messages."""

    transfers: dict[int, _Transfer] = field(default_factory=dict)
    errors: int = 0
    """Frames that broke a transfer (wrong sequence, no first frame, not ISO-TP)."""

    def describe(self, msg: can.Message, kind: str) -> str:
        try:
            pdu = PDU(isotp.CanMessage(arbitration_id=msg.arbitration_id, dlc=msg.dlc, data=bytes(msg.data)))
        except ValueError as exc:
            self.errors += 1
            return f"not an ISO-TP frame ({exc}): {bytes(msg.data).hex(' ')}"
        if pdu.type == PDU.Type.SINGLE_FRAME:
            return "ISO-TP single frame: " + describe_uds(bytes(pdu.data), kind)
        if pdu.type == PDU.Type.FIRST_FRAME:
            self.transfers[msg.arbitration_id] = _Transfer(pdu.length, bytearray(pdu.data))
            return f"ISO-TP first frame of {pdu.length} bytes"
        if pdu.type == PDU.Type.FLOW_CONTROL:
            status = {0: "continue to send", 1: "wait", 2: "overflow"}[pdu.flow_status]
            return (
                f"ISO-TP flow control: {status}, block size {pdu.blocksize}, STmin {pdu.stmin_sec * 1e3:g} ms"
            )
        return self._consecutive(msg.arbitration_id, pdu, kind)

    def _consecutive(self, arbitration_id: int, pdu: PDU, kind: str) -> str:
        transfer = self.transfers.get(arbitration_id)
        if transfer is None or pdu.seqnum != transfer.next_seq:
            self.errors += 1
            self.transfers.pop(arbitration_id, None)
            expected = "no transfer open" if transfer is None else f"expected {transfer.next_seq}"
            return f"ISO-TP consecutive frame {pdu.seqnum} out of sequence ({expected})"
        transfer.data += pdu.data
        transfer.next_seq = (transfer.next_seq + 1) % 16
        head = f"ISO-TP consecutive frame {pdu.seqnum}"
        if len(transfer.data) < transfer.length:
            return f"{head} ({len(transfer.data)} of {transfer.length} bytes)"
        del self.transfers[arbitration_id]
        return f"{head}, complete: " + describe_uds(bytes(transfer.data[: transfer.length]), kind)


def describe_uds(payload: bytes, kind: str) -> str:
    """A reassembled payload as a UDS request (tester → node) or response (node → tester)."""
    shown = payload[:16].hex(" ") + (" …" if len(payload) > 16 else "")
    if kind == DIAG_REQUEST:
        req = udsoncan.Request.from_payload(payload)
        if req.service is None:
            return f"UDS request of unknown service 0x{payload[0]:02X} [{shown}]"
        sub = "" if req.subfunction is None else f" subfunction 0x{req.subfunction:02X}"
        return f"UDS request {req.service.get_name()} (0x{req.service.request_id():02X}){sub}, {len(payload)} bytes [{shown}]"
    resp = udsoncan.Response.from_payload(payload)
    if not resp.valid:
        return f"UDS response not understood ({resp.invalid_reason}) [{shown}]"
    verdict = (
        "positive response" if resp.positive else f"negative response {resp.code_name} (0x{resp.code:02X})"
    )
    return f"UDS {verdict} to {resp.service.get_name()}, {len(payload)} bytes [{shown}]"


class LogDecoder:
    """Turns frames into lines of text; keeps the ISO-TP state across frames."""

    def __init__(self, wire: Wire | None = None) -> None:
        self.wire = wire or Wire()
        self.conversation = IsoTpConversation()
        self._by_id = {m.frame_id: m for m in self.wire.db.messages}

    def line(self, msg: can.Message) -> str:
        head = f"{msg.timestamp:.6f} {'-' if msg.channel is None else msg.channel}"
        known = self._by_id.get(msg.arbitration_id)
        if known is None or msg.is_extended_id:
            self.wire.rejects.unknown_id += 1
            return f"{head} 0x{msg.arbitration_id:03X} not in the DBC [{bytes(msg.data).hex(' ')}]"
        kind = known.name.split("_", 1)[-1]
        if kind in (DIAG_REQUEST, DIAG_RESPONSE):
            return f"{head} {known.name} {self.conversation.describe(msg, kind)}"
        frame = self.wire.decode(msg)
        if frame is None:
            return f"{head} {known.name} refused (wrong length or a value out of range) [{bytes(msg.data).hex(' ')}]"
        values = " ".join(f"{s.name}={format_value(s, frame.signals[s.name])}" for s in known.signals)
        return f"{head} {known.name} {values}"
