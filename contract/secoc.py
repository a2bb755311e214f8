"""SecOC-style authentication of the microgrid's frames (AUTOSAR SecOC, profile-1 style).

Every frame whose DBC message has a ``Mac`` signal is authenticated: the MAC is AES-CMAC
(RFC 4493, ``cryptography``) over the arbitration id, the full freshness value and the
payload with the MAC field zeroed, truncated to the ``Mac`` signal's width. The key is the
sender's (:func:`dcmg.contract.secrets.derive_key` with purpose ``"secoc"``; 0 = the plant).

Only the low bits of the freshness value travel (``Tick``, ``Seq``, ``Freshness``); the
receiver rebuilds the full value as the one nearest to a reference it knows — the plant's
tick, its own consensus round, its wall clock in ms — so a link that was silent rejoins.
A frame is used only if its MAC verifies and its freshness value is newer than the last
one accepted from that frame id: replays, duplicates and spoofs are refused and counted.

A message whose 8 bytes are all payload (DGn_Status, PlantStatus) is followed by an
authenticator frame (``<name>Auth``: freshness and MAC over the frame before it), as
SecOC's secured-PDU collection sends an authentic and a cryptographic PDU.

Without a secret the same class runs *unauthenticated*: MAC 0 on send, no MAC check on
receive, freshness still checked; processes allow that only when asked to (``--insecure``).
"""

from __future__ import annotations

import struct
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import can
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from dcmg.contract.secrets import ENV_SECRET_FILE, derive_key
from dcmg.contract.wire import FRESHNESS_SIGNALS, MAC_SIGNAL, Frame, Wire
from dcmg.errors import SecretError

AUTH_SUFFIX = "Auth"
_HEADER = struct.Struct(">IQ")
"""What the MAC covers before the payload: the arbitration id and the full freshness value."""
Checker = Callable[[bytes, int | None, int | None], int | None]
"""``check(data, reference, window)``: a frame's full freshness value, or None (refused)."""
PENDING_KEPT = 4
"""Frames of a secured-PDU collection kept per id while their authenticator is awaited."""


def wall_ms() -> int:
    """Wall-clock milliseconds: the freshness base of frames not paced by the plant's tick."""
    return time.time_ns() // 1_000_000


def rebuild_freshness(low: int, bits: int, reference: int) -> int:
    """The full freshness value whose low ``bits`` are ``low``, nearest to ``reference``
    (within −2^(bits−1) … 2^(bits−1) − 1 of it), never negative."""
    size = 1 << bits
    half = size >> 1
    full = reference + ((low - reference + half) % size) - half
    return full + size if full < 0 else full


@dataclass(frozen=True)
class Layout:
    """Where one protected message carries its MAC and freshness bits (little-endian)."""

    frame_id: int
    name: str
    length: int
    sender: int
    """Owner of the key: 0 the plant, n node DGn."""
    mac_start: int
    mac_bits: int
    fv_start: int
    fv_bits: int
    covers: int | None = None
    """For an authenticator frame: the id of the frame it authenticates."""


@dataclass
class AuthCounters:
    """Frames refused by authentication, by reason and message name."""

    bad_mac: Counter = field(default_factory=Counter)
    """The MAC did not verify: a spoof, a corrupted frame, or a replay from another time."""
    replayed: Counter = field(default_factory=Counter)
    """Authentic, but not newer than the last frame accepted: a replay or a duplicate."""
    implausible: Counter = field(default_factory=Counter)
    """Authentic and newer, but further ahead of the receiver's reference than its window."""
    unpaired: Counter = field(default_factory=Counter)
    """A frame of a secured-PDU collection that no authenticator vouched for (dropped when
    a newer one was authenticated), or an authenticator with no frame waiting for it."""

    refused: int = 0
    """Every refusal so far, whatever the reason: one integer a receiver compares before
    and after a frame to know whether it was refused, without summing the counters."""

    def refuse(self, reason: str, name: str, frames: int = 1) -> None:
        """Count ``frames`` frames of message ``name`` refused for ``reason``."""
        getattr(self, reason)[name] += frames
        self.refused += frames

    @property
    def total(self) -> int:
        return sum(self.as_dict().values())

    def as_dict(self) -> dict[str, int]:
        """Totals by reason."""
        return {k: sum(v.values()) for k, v in self.by_message().items()}

    def by_message(self) -> dict[str, dict[str, int]]:
        """Reason → message name → count (JSON-ready)."""
        return {
            "bad_mac": dict(self.bad_mac),
            "replayed": dict(self.replayed),
            "implausible": dict(self.implausible),
            "unpaired": dict(self.unpaired),
        }


def _sender_id(senders: list[str]) -> int | None:
    name = senders[0] if senders else ""
    if name == "Plant":
        return 0
    if name.startswith("DG") and name[2:].isdigit():
        return int(name[2:])
    return None


def layouts(wire: Wire) -> dict[int, Layout]:
    """Every protected message of the DBC by frame id."""
    out: dict[int, Layout] = {}
    for msg in wire.db.messages:
        sigs = {s.name: s for s in msg.signals}
        sender = _sender_id(msg.senders)
        fv = next((sigs[n] for n in FRESHNESS_SIGNALS if n in sigs), None)
        if MAC_SIGNAL not in sigs or sender is None or fv is None:
            continue
        covers = wire.frame_id(msg.name[: -len(AUTH_SUFFIX)]) if msg.name.endswith(AUTH_SUFFIX) else None
        mac = sigs[MAC_SIGNAL]
        out[msg.frame_id] = Layout(msg.frame_id, msg.name, msg.length, sender, mac.start, mac.length,
                                   fv.start, fv.length, covers)  # fmt: skip
    return out


class SecOC:
    """Authenticates what one process sends and verifies what it receives."""

    def __init__(self, wire: Wire, secret: bytes | None, clock_ms: Callable[[], int] = wall_ms) -> None:
        self.wire, self.secret, self.clock_ms = wire, secret, clock_ms
        self.layouts = layouts(wire)
        self.auth_of = {lay.covers: fid for fid, lay in self.layouts.items() if lay.covers is not None}
        self.rejects = AuthCounters()
        self._cmacs: dict[int, CMAC] = {}
        """Per key owner: a CMAC keyed once, copied for each MAC (a copy costs a third of a
        new CMAC object, measured with timeit: 0.5 µs against 1.6 µs)."""
        self._last_rx: dict[int, int] = {}
        self._last_tx: dict[int, int] = {}
        self._pending: dict[int, deque[tuple[bytes, Frame]]] = {}
        self._seals: dict[str, Callable[[dict, int | None], list[tuple[int, bytes]]]] = {}
        """Message name → its :meth:`sealer`, made at its first frame."""
        self._checks: dict[int, tuple[Layout, Checker]] = {}
        """Frame id → its layout and :meth:`checker`, made at its first frame."""

    @property
    def authenticated(self) -> bool:
        return self.secret is not None

    # --- MAC -----------------------------------------------------------------------------------
    def mac(self, lay: Layout, freshness: int, payload: bytes) -> int:
        """The truncated MAC of ``payload`` (MAC field zeroed) as ``lay``'s sender computes it."""
        cmac = self._keyed(lay.sender).copy()
        cmac.update(_HEADER.pack(lay.frame_id, freshness) + payload)
        return int.from_bytes(cmac.finalize(), "big") >> (128 - lay.mac_bits)

    def _keyed(self, sender: int) -> CMAC:
        """A CMAC keyed with ``sender``'s key, to be copied for each MAC."""
        keyed = self._cmacs.get(sender)
        if keyed is None:
            assert self.secret is not None
            keyed = self._cmacs[sender] = CMAC(algorithms.AES(derive_key(self.secret, "secoc", sender)))
        return keyed

    # --- send ----------------------------------------------------------------------------------
    def protect(self, name: str, signals: dict, freshness: int | None = None) -> list[can.Message]:
        """The frames that carry ``name``: the frame itself with its MAC, then, for a
        secured-PDU collection, its authenticator. ``freshness`` is the full value whose low
        bits the frame carries (the tick, the round); collections use the wall clock."""
        return [
            can.Message(arbitration_id=fid, data=data, is_extended_id=False)
            for fid, data in self.payloads(name, signals, freshness)
        ]

    def payloads(self, name: str, signals: dict, freshness: int | None = None) -> list[tuple[int, bytes]]:
        """:meth:`protect`'s frames as (frame id, payload), without building the messages (a
        node's tick sends them so on the loopback transport)."""
        seal = self._seals.get(name)
        if seal is None:
            seal = self._seals[name] = self.sealer(name)
        return seal(signals, freshness)

    def prepare(self, names: Iterable[str]) -> None:
        """Make the sealers (encoder, layout, key) of messages ``names`` now: what a process
        calls at start-up for the frames it sends, so its first tick does not make them."""
        for name in names:
            if name not in self._seals:
                self._seals[name] = self.sealer(name)

    def sealer(self, name: str) -> Callable[[dict, int | None], list[tuple[int, bytes]]]:
        """:meth:`payloads` for message ``name``, its encoder, layout and key found once:
        ``seal(signals, freshness)``."""
        encode = self.wire.payloader(name)
        fid = self.wire.frame_id(name)
        lay = self.layouts.get(fid)
        sign = self.signer(lay) if lay is not None else None
        auth_id = self.auth_of.get(fid) if self.secret is not None else None

        def seal(signals: dict, freshness: int | None) -> list[tuple[int, bytes]]:
            fid, data = encode(signals)
            if sign is not None:
                if freshness is None:
                    raise ValueError(f"{name}: expected a freshness value, found none")
                data = sign(data, freshness)
            if auth_id is None:
                return [(fid, data)]
            return [(fid, data), self._authenticator(auth_id, fid, data)]

        return seal

    def _authenticator(self, auth_id: int, fid: int, data: bytes) -> tuple[int, bytes]:
        """The authenticator frame of a secured-PDU collection's frame (``fid``, ``data``),
        its freshness the wall clock in ms (strictly increasing)."""
        auth = self.layouts[auth_id]
        fv = max(self._last_tx.get(auth_id, -1) + 1, self.clock_ms())
        self._last_tx[auth_id] = fv
        cover = replace(auth, frame_id=fid, length=len(data))
        tag = self.mac(cover, fv, data)
        return self.wire.payload(auth.name, {"Freshness": fv, "Mac": tag})

    def signer(self, lay: Layout) -> Callable[[bytes, int], bytes]:
        """``sign(data, freshness)``: ``data`` with the MAC field of ``lay`` set (0 when
        unauthenticated), the masks and the key found once."""
        fid, length, mac_start = lay.frame_id, lay.length, lay.mac_start
        clear, shift = ~(((1 << lay.mac_bits) - 1) << mac_start), 128 - lay.mac_bits
        keyed = self._keyed(lay.sender) if self.secret is not None else None
        pack = _HEADER.pack

        def sign(data: bytes, freshness: int) -> bytes:
            bits = int.from_bytes(data, "little") & clear
            clean = bits.to_bytes(length, "little")
            if keyed is None:
                return clean
            cmac = keyed.copy()
            cmac.update(pack(fid, freshness) + clean)
            tag = int.from_bytes(cmac.finalize(), "big") >> shift
            return (bits | tag << mac_start).to_bytes(length, "little")

        return sign

    # --- receive -------------------------------------------------------------------------------
    def verify(
        self, raw: can.Message, frame: Frame, reference: int | None = None, window: int | None = None
    ) -> Frame | None:
        """``frame`` (decoded from ``raw``) with its full freshness if it may be used, else
        None (counted). ``reference``: the receiver's estimate of the sender's freshness
        value (default: the last accepted); authenticators use the wall clock. ``window``:
        how far ahead of ``reference`` a full-width freshness value may be (a tick jump)."""
        return self.verify_data(raw.arbitration_id, bytes(raw.data), frame, reference, window)

    def verify_data(
        self, fid: int, data: bytes, frame: Frame, reference: int | None = None, window: int | None = None
    ) -> Frame | None:
        """:meth:`verify` of a frame given by its id and payload."""
        if fid in self.auth_of:
            return self._hold(fid, data, frame)
        lay = self.layouts.get(fid)
        if lay is None:
            return frame
        if lay.covers is not None:
            return self._release(lay, data) if self.secret is not None else None
        fv = self.freshness(lay, data, reference, window)
        if fv is None:
            return None
        return Frame(frame.name, frame.signals, frame.timestamp, fv)  # dataclasses.replace, without its cost

    def carries_own_mac(self, fid: int) -> Layout | None:
        """The layout of a frame id that carries its own MAC and freshness (what
        :meth:`freshness` checks), None for any other id."""
        lay = self.layouts.get(fid)
        return lay if lay is not None and lay.covers is None and fid not in self.auth_of else None

    def freshness(
        self, lay: Layout, data: bytes, reference: int | None = None, window: int | None = None
    ) -> int | None:
        """The full freshness value of a frame that carries its own MAC (``lay``:
        :meth:`carries_own_mac`) if its MAC holds, it is within ``window`` of ``reference``
        and newer than the last one accepted, else None (counted): :meth:`verify`'s checks
        without a ``Frame``."""
        kept = self._checks.get(lay.frame_id)
        if kept is None or kept[0] is not lay:
            kept = self._checks[lay.frame_id] = (lay, self.checker(lay))
        return kept[1](data, reference, window)

    def checker(self, lay: Layout) -> Checker:
        """:meth:`freshness` for the frames of one layout, with what every frame would look
        up found once (the masks, the MAC's key, the header's id): ``check(data, reference,
        window)``. The MAC is compared in its field, not by signing the payload again."""
        fid, name, length, fv_start, fv_bits = lay.frame_id, lay.name, lay.length, lay.fv_start, lay.fv_bits
        fv_mask, size, half = (1 << fv_bits) - 1, 1 << fv_bits, 1 << (fv_bits - 1)
        mac_start, mac_mask, mac_shift = lay.mac_start, (1 << lay.mac_bits) - 1, 128 - lay.mac_bits
        clear = ~(mac_mask << mac_start)
        keyed = self._keyed(lay.sender) if self.secret is not None else None
        last_rx, refuse, pack = self._last_rx, self.rejects.refuse, _HEADER.pack

        def check(data: bytes, reference: int | None, window: int | None) -> int | None:
            payload = int.from_bytes(data, "little")
            fv = (payload >> fv_start) & fv_mask
            if fv_bits < 32:  # rebuild_freshness, inline
                ref = reference if reference is not None else last_rx.get(fid, fv)
                fv = ref + ((fv - ref + half) % size) - half
                if fv < 0:
                    fv += size
            if keyed is not None:
                cmac = keyed.copy()
                cmac.update(pack(fid, fv) + (payload & clear).to_bytes(length, "little"))
                tag = int.from_bytes(cmac.finalize(), "big") >> mac_shift
                if len(data) != length or (payload >> mac_start) & mac_mask != tag:
                    refuse("bad_mac", name)
                    return None
            if window is not None and reference is not None and fv > reference + window:
                refuse("implausible", name)
                return None
            last = last_rx.get(fid)
            if last is not None and fv <= last:
                refuse("replayed", name)
                return None
            last_rx[fid] = fv
            return fv

        return check

    def _fresh(self, fid: int, fv: int, name: str) -> bool:
        """Accept ``fv`` for ``fid`` if newer than the last accepted one (and remember it)."""
        last = self._last_rx.get(fid)
        if last is not None and fv <= last:
            self.rejects.refuse("replayed", name)
            return False
        self._last_rx[fid] = fv
        return True

    def _hold(self, fid: int, data: bytes, frame: Frame) -> Frame | None:
        """A frame of a secured-PDU collection: kept until its authenticator arrives."""
        if self.secret is None:
            return frame
        waiting = self._pending.setdefault(fid, deque(maxlen=PENDING_KEPT))
        if len(waiting) == PENDING_KEPT:
            self.rejects.refuse("unpaired", frame.name)  # the oldest waited in vain
        waiting.append((bytes(data), frame))
        return None

    def _release(self, lay: Layout, data: bytes) -> Frame | None:
        """An authenticator: the waiting frame it authenticates, if any does."""
        assert lay.covers is not None
        signals = self.wire.message(lay.name).decode(bytes(data), decode_choices=False)
        fv = rebuild_freshness(int(signals["Freshness"]), lay.fv_bits, self.clock_ms())
        waiting = self._pending.get(lay.covers)
        if not waiting:
            self.rejects.refuse("unpaired", lay.name)
            return None
        for k in range(len(waiting) - 1, -1, -1):
            held, frame = waiting[k]
            cover = replace(lay, frame_id=lay.covers, length=len(held))
            if self.mac(cover, fv, held) == int(signals[MAC_SIGNAL]):
                self.rejects.refuse("unpaired", frame.name, len(waiting) - 1)  # what nobody vouched for
                waiting.clear()
                return replace(frame, freshness=fv) if self._fresh(lay.frame_id, fv, lay.name) else None
        self.rejects.refuse("bad_mac", lay.name)
        return None


INSECURE_HELP = "run without frame authentication when no secret is given (a test bench only)"


def frame_secret(secret: bytes | None, insecure: bool, who: str) -> bytes | None:
    """The secret a process authenticates its frames with; without one it refuses to run
    unless ``insecure`` says so (a process that silently ran unauthenticated would accept
    any frame on the bus)."""
    if secret is None and not insecure:
        raise SecretError(
            f"{who}: expected an installation secret (--secret-file or ${ENV_SECRET_FILE}), found none; "
            "pass --insecure to run without frame authentication"
        )
    return secret
