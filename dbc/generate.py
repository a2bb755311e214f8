"""Build ``microgrid.dbc`` from message templates (run: ``python -m dcmg.dbc.generate``).

One template per message kind; per-DG kinds are instantiated for DG1 … DG{MAX_NODES} at
``base_id + node id``. Arbitration IDs are ordered by priority (a lower ID wins
arbitration), from the lockstep sync down to diagnostics:

    0x080        PlantSync        the tick every node waits for (HIL bus)
    0x101…0x110  DGn_Measurement  plant → node, every control period (HIL bus)
    0x181…0x190  DGn_Command      node → plant, every control period (HIL bus)
    0x201…0x210  DGn_Consensus    node → peers, every consensus period (microgrid bus)
    0x301…0x310  DGn_Status       node heartbeat (microgrid bus)
    0x381…0x390  DGn_StatusAuth   freshness and MAC of the node's last status frame
    0x400        PlantStatus      simulated time and grid identity
    0x401        PlantStatusAuth  freshness and MAC of the last PlantStatus

Every safety-relevant frame carries a truncated AES-CMAC (signal ``Mac``) over its ID, its
payload and a freshness value whose low bits travel in ``Tick``, ``Seq`` or ``Freshness``
(:mod:`dcmg.contract.secoc`). Status and PlantStatus use all 8 bytes, so their MAC follows
in a separate authenticator frame (``…Auth``), as SecOC's secured-PDU collection does.
    0x601…0x610  DGn_DiagRequest  tester → node, ISO-TP (gain transfer, UDS)
    0x681…0x690  DGn_DiagResponse node → tester, ISO-TP
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database import Message, Signal
from cantools.database.can import Database, Node
from cantools.database.conversion import BaseConversion

from dcmg.contract.faults import FAULT_INFO
from dcmg.contract.states import NodeState

MAX_NODES = 16

#: Value table of the State signal, from the NodeState contract (WAITING_FOR_GAINS → WaitingForGains).
STATES = {int(s): s.name.title().replace("_", "") for s in NodeState}
MODES = {0: "Lockstep", 1: "RealTime"}
#: Fault bits of DGn_Status, in bit order, with their cause and remedy (one definition,
#: in the firmware: dcmg.contract.faults).
FAULTS = tuple((sig, f"{cause}; remedy: {remedy}") for sig, cause, remedy in FAULT_INFO.values())


@dataclass(frozen=True)
class Sig:
    name: str
    start: int
    length: int
    signed: bool = False
    scale: float = 1.0
    minimum: float | None = None
    maximum: float | None = None
    unit: str = ""
    comment: str = ""
    choices: dict[int, str] | None = None


#: GenMsgSendType (Vector's attribute): Cyclic messages carry GenMsgCycleTime, Event ones
#: (the ISO-TP diagnostics) are sent on request. cantools has no public API to define a
#: custom attribute, so it is written as DBC text and cantools' parser takes it in.
SEND_TYPES = ("Cyclic", "Event")
EVENT_MESSAGES = ("DiagRequest", "DiagResponse")


def _signal(s: Sig, receivers: list[str]) -> Signal:
    lo = s.minimum if s.minimum is not None else (-(2 ** (s.length - 1)) if s.signed else 0) * s.scale
    hi = (
        s.maximum
        if s.maximum is not None
        else ((2 ** (s.length - 1) - 1) if s.signed else 2**s.length - 1) * s.scale
    )
    return Signal(
        s.name,
        start=s.start,
        length=s.length,
        byte_order="little_endian",
        is_signed=s.signed,
        conversion=BaseConversion.factory(scale=s.scale, offset=0, choices=s.choices, is_float=False),
        minimum=lo,
        maximum=hi,
        unit=s.unit or None,
        comment=s.comment,
        receivers=receivers,
    )


@dataclass(frozen=True)
class Template:
    """One message kind: per DG n it is ``{me}_{kind}`` at ``base_id + n`` (``{me}`` = DGn).

    ``sender`` and ``receivers`` name ECUs; ``"me"`` stands for the DG itself and
    ``"peers"`` for every other DG.
    """

    kind: str
    base_id: int
    length: int
    sender: str
    receivers: tuple[str, ...]
    cycle_time_ms: int
    comment: str
    signals: tuple[Sig, ...]


_FLAG = {"minimum": 0, "maximum": 1, "unit": "flag"}
_TICK16 = {"minimum": 0, "maximum": 65535, "unit": "tick"}
_MAC24 = Sig(
    "Mac",
    40,
    24,
    minimum=0,
    maximum=2**24 - 1,
    unit="raw",
    comment="AES-CMAC over id, payload and the full freshness value, truncated to 24 bits",
)
_AUTH = (
    Sig("Freshness", 0, 16, minimum=0, maximum=65535, unit="ms",
        comment="low 16 bits of the sender's freshness value (milliseconds of wall time, strictly increasing)"),
    Sig("Mac", 16, 24, minimum=0, maximum=2**24 - 1, unit="raw",
        comment="AES-CMAC over the authenticated frame's id and payload and the full freshness value, truncated to 24 bits"),
)  # fmt: skip
_ISOTP = (
    Sig("IsoTpFrame", 0, 64, minimum=0, maximum=2**64 - 1, unit="raw", comment="raw ISO-TP frame bytes"),
)

#: The per-DG messages, in arbitration order.
DG_TEMPLATES = (
    Template(
        "Measurement", 0x100, 8, "Plant", ("me",), 1,
        "Plant → {me}: PCC voltage and converter current sampled at the tick (HIL I/O bus).",
        (
            Sig("Voltage", 0, 16, scale=0.001, minimum=0, maximum=65.0, unit="V",
                comment="PCC voltage V_i; 1 mV resolution, valid 0 to 65 V"),
            Sig("Current", 16, 16, signed=True, scale=0.002, minimum=-60.0, maximum=60.0, unit="A",
                comment="converter current I_t,i; 2 mA resolution, valid ±60 A"),
            Sig("Tick", 32, 8, minimum=0, maximum=255, unit="tick",
                comment="low 8 bits of the control tick the sample belongs to (the freshness value)"),
            _MAC24,
        ),
    ),
    Template(
        "Command", 0x180, 8, "me", ("Plant",), 1,
        "{me} → Plant: VSC voltage command for the tick of the measurement it answers (HIL I/O bus).",
        (
            Sig("Command", 0, 16, scale=0.001, minimum=0, maximum=65.0, unit="V",
                comment="VSC command after the node's limits; 1 mV resolution, valid 0 to 65 V"),
            Sig("Tick", 16, 16, **_TICK16,
                comment="low 16 bits of the tick of the measurement this command answers (the freshness value)"),
            Sig("Saturated", 32, 1, **_FLAG, comment="1: the unlimited command was outside the VSC limits"),
            Sig("Safe", 33, 1, **_FLAG, comment="1: safe command (node in fault)"),
            _MAC24,
        ),
    ),
    Template(
        "Consensus", 0x200, 5, "me", ("peers",), 10,
        "{me} → peers: per-unit converter current for consensus (microgrid bus, every consensus period).",
        (
            Sig("PerUnitCurrent", 0, 16, signed=True, scale=1 / 16384, minimum=-1.5, maximum=1.5, unit="pu",
                comment="I_t,i / P_n,i; 6.1e-5 pu resolution, valid ±1.5 pu"),
            Sig("Seq", 16, 4, minimum=0, maximum=15, unit="round",
                comment="low 4 bits of the consensus round (the freshness value)"),
            Sig("Mac", 20, 20, minimum=0, maximum=2**20 - 1, unit="raw",
                comment="AES-CMAC over id, payload and the full round number, truncated to 20 bits"),
        ),
    ),
    Template(
        "Status", 0x300, 8, "me", ("Plant", "Tester"), 200,
        "{me} heartbeat: state, fault flags, saturation and the active gain set (microgrid bus).",
        (
            Sig("State", 0, 4, minimum=0, maximum=max(STATES), unit="enum", comment="node state machine",
                choices=STATES),
            Sig("SatActive", 4, 1, **_FLAG, comment="1: the VSC command is saturated"),
            *(Sig(f"Fault{name}", 5 + k, 1, **_FLAG, comment=f"fault flag: {text}")
              for k, (name, text) in enumerate(FAULTS)),
            Sig("GainVersion", 16, 16, minimum=0, maximum=65535, unit="version",
                comment="version of the active gain set (0: none)"),
            Sig("GainChecksum", 32, 32, minimum=0, maximum=2**32 - 1, unit="hash",
                comment="first 32 bits of the active gain set's SHA-256"),
        ),
    ),
    Template(
        "StatusAuth", 0x380, 5, "me", ("Plant", "Tester"), 200,
        "{me} → all: authenticator of {me}'s status frame sent just before (freshness and MAC).",
        _AUTH,
    ),
    Template(
        "DiagRequest", 0x600, 8, "Tester", ("me",), 0,
        "Tester → {me}: ISO-TP (ISO 15765-2) frames carrying UDS requests; event-driven, decoded by can-isotp, not by signal.",
        _ISOTP,
    ),
    Template(
        "DiagResponse", 0x680, 8, "me", ("Tester",), 0,
        "{me} → Tester: ISO-TP frames carrying UDS responses; event-driven.",
        _ISOTP,
    ),
)  # fmt: skip

#: The plant's broadcast messages: (frame id, name, length, cycle time [ms], comment, signals).
PLANT_MESSAGES = (
    (
        0x080, "PlantSync", 8, 1,
        "Plant → all nodes: start of a control tick; its full Tick is the freshness value; highest priority (HIL I/O bus).",
        (
            Sig("Tick", 0, 32, minimum=0, maximum=2**32 - 1, unit="tick", comment="control tick number"),
            Sig("Mode", 32, 2, minimum=0, maximum=1, unit="enum", comment="timing mode", choices=MODES),
            Sig("Running", 34, 1, **_FLAG, comment="1: the scenario is running"),
            _MAC24,
        ),
    ),
    (
        0x400, "PlantStatus", 8, 100,
        "Plant → all: simulated time and the identity of the grid it emulates (microgrid bus).",
        (
            Sig("SimTime", 0, 32, scale=0.001, minimum=0, maximum=4294967.295, unit="s",
                comment="simulated time; 1 ms resolution"),
            Sig("GridHash", 32, 32, minimum=0, maximum=2**32 - 1, unit="hash",
                comment="first 32 bits of the grid hash (nodes refuse gains for another grid)"),
        ),
    ),
    (
        0x401, "PlantStatusAuth", 5, 100,
        "Plant → all: authenticator of the PlantStatus frame sent just before (freshness and MAC).",
        _AUTH,
    ),
)  # fmt: skip


def _dg_message(t: Template, n: int, dgs: list[str]) -> Message:
    me = f"DG{n}"

    def ecus(names: tuple[str, ...]) -> list[str]:
        out: list[str] = []
        for name in names:
            out += [d for d in dgs if d != me] if name == "peers" else [me if name == "me" else name]
        return out

    return Message(
        frame_id=t.base_id + n,
        name=f"{me}_{t.kind}",
        length=t.length,
        senders=ecus((t.sender,)),
        cycle_time=t.cycle_time_ms,
        comment=t.comment.format(me=me),
        signals=[_signal(s, ecus(t.receivers)) for s in t.signals],
    )


def build() -> Database:
    """The whole database: the plant's messages and every DG's, sorted by arbitration ID."""
    dgs = [f"DG{n}" for n in range(1, MAX_NODES + 1)]
    messages = [
        Message(
            frame_id=frame_id,
            name=name,
            length=length,
            senders=["Plant"],
            cycle_time=cycle,
            comment=comment,
            signals=[_signal(s, dgs) for s in signals],
        )
        for frame_id, name, length, cycle, comment, signals in PLANT_MESSAGES
    ]
    messages += [_dg_message(t, n, dgs) for n in range(1, MAX_NODES + 1) for t in DG_TEMPLATES]
    messages.sort(key=lambda m: m.frame_id)
    nodes = [
        Node("Plant", comment="plant process: emulates VSCs, lines and loads"),
        Node("Tester", comment="diagnostic tester (dcmg deploy)"),
    ]
    nodes += [Node(d, comment=f"controller node of {d}") for d in dgs]
    plain = Database(messages=messages, nodes=nodes, version="dcmg-hil 1")
    return cantools.database.load_string(_with_send_types(plain), database_format="dbc", strict=True)


def _with_send_types(db: Database) -> str:
    """``db`` as DBC text with the GenMsgSendType definition, default and per-message values."""
    text = db.as_dbc_string().replace("\r\n", "\n")
    choices = ",".join(f'"{c}"' for c in SEND_TYPES)
    values = "".join(
        f'BA_ "GenMsgSendType" BO_ {m.frame_id} {SEND_TYPES.index(_send_type(m))};\n' for m in db.messages
    )
    text = _insert_before(text, "BA_DEF_ ", f'BA_DEF_ BO_ "GenMsgSendType" ENUM {choices};\n')
    text = _insert_before(text, "BA_DEF_DEF_ ", f'BA_DEF_DEF_ "GenMsgSendType" "{SEND_TYPES[0]}";\n')
    return _insert_before(text, "BA_ ", values)


def _send_type(message: Message) -> str:
    return "Event" if message.name.endswith(EVENT_MESSAGES) else "Cyclic"


def _insert_before(text: str, line_start: str, lines: str) -> str:
    """``lines`` inserted before the first line of ``text`` that starts with ``line_start``."""
    at = text.find("\n" + line_start) + 1
    if at == 0:
        raise ValueError(f"DBC text has no line starting with {line_start!r}")
    return text[:at] + lines + text[at:]


def dbc_text() -> str:
    """The DBC file's content (LF line ends)."""
    return build().as_dbc_string().replace("\r\n", "\n")


def main(argv: list[str] | None = None) -> int:
    target = Path(argv[0]) if argv else Path(__file__).with_name("microgrid.dbc")
    target.write_text(dbc_text(), encoding="utf-8")
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
