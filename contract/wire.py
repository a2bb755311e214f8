"""Encode and decode CAN frames by message and signal name, from the DBC only.

The DBC (``dbc/microgrid.dbc``) is loaded once with ``strict=True``; the parsed database is
kept in a cache file keyed by the SHA-256 of the DBC's bytes and the cantools and Python
versions (:func:`dbc_cache_dir`), so a process that starts later — every node of a run —
reads it in tens of milliseconds instead of parsing the text again. Decoding does not
check ranges, so :meth:`Wire.decode` validates every decoded value against the signal's
minimum and maximum and refuses the whole frame if one is out of range; refusals and
unknown frame IDs are counted in :class:`RejectCounters`, never silently used.

Authentication (the ``Mac`` signal) is :mod:`dcmg.contract.secoc`'s business: this codec
encodes a frame without a MAC as MAC 0, which every keyed receiver rejects, and takes the
freshness signals (``Tick``, ``Seq``, ``Freshness``) as the low bits of the value given.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import sys
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message

from dcmg.atomic import write_atomic
from dcmg.contract.bus import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, Record
from dcmg.contract.codec import CodecError, compile_messages
from dcmg.dbc import dbc_path
from dcmg.errors import DcmgError

FRESHNESS_SIGNALS = ("Tick", "Seq", "Freshness")
"""Signals that carry the low bits of a frame's freshness value (a counter that wraps)."""
MAC_SIGNAL = "Mac"


class WireError(DcmgError, ValueError):
    """A frame could not be encoded (unknown message or signal, or a value out of range)."""


@dataclass(frozen=True)
class Frame:
    """A decoded frame: message name, physical signal values, and the bus timestamp [s]."""

    name: str
    signals: dict[str, float]
    timestamp: float
    freshness: int | None = None
    """The full freshness value the frame was authenticated with (:mod:`dcmg.contract.secoc`);
    None for frames that carry none or have not been verified."""


@dataclass
class RejectCounters:
    """Counts of frames that were not used, by reason and message name."""

    unknown_id: int = 0
    """Frames whose ID the DBC does not define (or with an extended ID)."""
    wrong_length: Counter = field(default_factory=Counter)
    """Frames whose DLC differs from the DBC's length, and remote or error frames."""
    out_of_range: Counter = field(default_factory=Counter)
    malformed: Counter = field(default_factory=Counter)

    def by_reason(self) -> dict[str, dict[str, int] | int]:
        """Reason → message name → count (unknown ids: a count), JSON-ready."""
        return {
            "unknown_id": self.unknown_id,
            "wrong_length": dict(self.wrong_length),
            "out_of_range": dict(self.out_of_range),
            "malformed": dict(self.malformed),
        }

    @property
    def total(self) -> int:
        counted = (self.wrong_length, self.out_of_range, self.malformed)
        return self.unknown_id + sum(sum(c.values()) for c in counted)


class Wire:
    """The project's CAN codec. One per process; share it between bus users."""

    def __init__(self, path: str | Path | None = None) -> None:
        self.db: Database = _load(str(path or dbc_path()))
        self.rejects = RejectCounters()
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self.codecs = compile_messages(self.db.messages)
        """Frame id → the codec compiled from the DBC (:mod:`dcmg.contract.codec`)."""
        self._codec_by_name = {c.name: c for c in self.codecs.values()}
        self._rx = {m.frame_id: (m, m.name, m.length) for m in self.db.messages}
        """Frame id → (message, name, length): cantools' properties read once, not per frame."""
        self._payloaders: dict[str, Callable[[dict[str, Any]], tuple[int, bytes]]] = {}
        """Message name → its :meth:`payloader`, made at its first frame."""
        self._completions: dict[str, tuple[bool, tuple[tuple[str, int], ...]]] = {}
        """Message name → (has a MAC, (freshness signal, its modulus)…), at first encode."""

    # --- names ---------------------------------------------------------------------------
    @staticmethod
    def dg_message(kind: str, node_id: int) -> str:
        """Name of a per-DG message, e.g. ``dg_message("Measurement", 3) == "DG3_Measurement"``."""
        return f"DG{node_id}_{kind}"

    def message(self, name: str) -> Message:
        try:
            return self.db.get_message_by_name(name)
        except KeyError as exc:
            raise WireError(f"the DBC defines no message {name!r}") from exc

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    def max_nodes(self) -> int:
        """Highest DG number the DBC has frames for."""
        n = 0
        while f"DG{n + 1}_Measurement" in {m.name for m in self.db.messages}:
            n += 1
        return n

    # --- encode / decode -----------------------------------------------------------------
    def encode(self, name: str, signals: dict[str, Any], timestamp: float = 0.0) -> can.Message:
        """A python-can message for ``name`` with the given physical signal values.

        Raises
        ------
        WireError
            Unknown message or signal, missing signal, or a value outside the signal's range.
        """
        frame_id, data = self.payload(name, signals)
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=timestamp)

    def payload(self, name: str, signals: dict[str, Any]) -> tuple[int, bytes]:
        """(frame id, payload) of :meth:`encode`'s frame, without building the message.

        Raises
        ------
        WireError
            As :meth:`encode`.
        """
        encode = self._payloaders.get(name)
        if encode is None:
            encode = self._payloaders[name] = self.payloader(name)
        return encode(signals)

    def prepare(self, frame_ids: Iterable[int]) -> None:
        """Generate the compiled codecs of ``frame_ids`` now (ids without one are skipped):
        what a process calls at start-up for the frames it will send and read."""
        for fid in frame_ids:
            codec = self.codecs.get(fid)
            if codec is not None:
                codec.prepare()

    def payloader(self, name: str) -> Callable[[dict[str, Any]], tuple[int, bytes]]:
        """:meth:`payload` for message ``name``, its lookups made once (a sender's per-tick
        path): ``encode(signals) -> (frame id, payload)``, raising :class:`WireError`."""
        codec = self._codec_by_name.get(name)
        msg = codec or self.message(name)
        frame_id, complete = msg.frame_id, self._complete

        def encode(signals: dict[str, Any]) -> tuple[int, bytes]:
            try:
                full = complete(name, signals)
                data = codec.encode(full) if codec else msg.encode(full, scaling=True, strict=True)
            except (CodecError, cantools.database.EncodeError, KeyError, ValueError) as exc:
                raise WireError(f"cannot encode {name}: {exc}") from exc
            return frame_id, data

        return encode

    def _complete(self, name: str, signals: dict[str, Any]) -> dict[str, Any]:
        """``signals`` with the MAC defaulted to 0 and freshness values cut to their low bits."""
        how = self._completions.get(name)
        if how is None:
            msg = self.message(name)
            names = [s.name for s in msg.signals]
            cuts = tuple((s.name, 1 << s.length) for s in msg.signals if s.name in FRESHNESS_SIGNALS)
            how = self._completions[name] = (MAC_SIGNAL in names, cuts)
        out = dict(signals)
        if how[0]:
            out.setdefault(MAC_SIGNAL, 0)
        for signal, modulus in how[1]:
            if _is_count(out.get(signal)):
                out[signal] = int(out[signal]) % modulus
        return out

    def decode(self, raw: can.Message) -> Frame | None:
        """Decode and range-check a frame; ``None`` (and a count) for unknown IDs and rejects.

        A frame is used only if its length is exactly the DBC's: a longer one is not "the
        same frame with padding" but a frame this contract does not define.
        """
        known = self._rx.get(raw.arbitration_id)
        if known is None or raw.is_extended_id:
            self.rejects.unknown_id += 1
            return None
        msg, name, length = known
        if len(raw.data) != length or raw.dlc != length or raw.is_remote_frame or raw.is_error_frame:
            self.rejects.wrong_length[name] += 1
            return None
        return self._frame(msg, raw.arbitration_id, bytes(raw.data), raw.timestamp)

    def decode_record(self, record: Record, timestamp: float = 0.0) -> Frame | None:
        """:meth:`decode` of a received record (:data:`dcmg.contract.bus.Record`): the same
        checks on its flags, DLC and length (:meth:`_admitted`), the same counts."""
        msg = self._admitted(record)
        return None if msg is None else self._frame(msg, record[0], record[3], timestamp)

    def _frame(self, msg: Message, fid: int, data: bytes, timestamp: float) -> Frame | None:
        """The range-checked frame of an admitted payload, None (counted) if out of range."""
        codec = self.codecs.get(fid)
        if codec is not None:
            fast = codec.decode_dict(data)
            if fast is None:
                self.rejects.out_of_range[msg.name] += 1
                return None
            return Frame(msg.name, fast, timestamp)
        try:
            values = msg.decode(bytes(data), decode_choices=False, scaling=True, allow_truncated=False)
        except (cantools.database.DecodeError, ValueError):
            self.rejects.malformed[msg.name] += 1
            return None
        for sig in msg.signals:
            v = values[sig.name]
            if (sig.minimum is not None and v < sig.minimum - 1e-9) or (
                sig.maximum is not None and v > sig.maximum + 1e-9
            ):
                self.rejects.out_of_range[msg.name] += 1
                return None
        return Frame(name=msg.name, signals={k: float(v) for k, v in values.items()}, timestamp=timestamp)

    def values(self, record: Record) -> tuple[float, ...] | None:
        """The physical values of a record of a compiled message (:attr:`codecs`), in its
        codec's ``names`` order, with :meth:`decode`'s checks and counts: a frame without a
        ``Frame`` or a dict. None for a refused frame (counted)."""
        msg = self._admitted(record)
        if msg is None:
            return None
        decoded = self.codecs[record[0]].decode(record[3])
        if decoded is None:
            self.rejects.out_of_range[msg.name] += 1
        return decoded

    def decoder(self, frame_id: int) -> Callable[[Record], tuple[float, ...] | None]:
        """:meth:`values` for the records of one compiled message, its lookups made once: a
        receiver's per-tick path. A record of another id, kind or length goes through
        :meth:`values` (refused and counted there)."""
        _msg, name, length = self._rx[frame_id]
        decode = self.codecs[frame_id].decode
        odd = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR

        def values(record: Record) -> tuple[float, ...] | None:
            fid, flags, dlc, data = record
            if fid != frame_id or flags & odd or dlc != length or len(data) != length:
                return self.values(record)
            decoded = decode(data)
            if decoded is None:
                self.rejects.out_of_range[name] += 1
            return decoded

        return values

    def _admitted(self, record: Record) -> Message | None:
        """The DBC message of a record whose id, kind and length the contract defines, else
        None (counted as an unknown id or a wrong length)."""
        fid, flags, dlc, data = record
        known = self._rx.get(fid)
        if known is None or flags & FLAG_EXTENDED:
            self.rejects.unknown_id += 1
            return None
        msg, name, length = known
        if len(data) != length or dlc != length or flags & (FLAG_REMOTE | FLAG_ERROR):
            self.rejects.wrong_length[name] += 1
            return None
        return msg


_NUMBERS = (int, float)
"""``isinstance``'s tuple (``int | float`` in a call builds a union each time)."""


def _is_count(value: Any) -> bool:
    """True for a non-negative whole number (a freshness value), as int or float."""
    return isinstance(value, _NUMBERS) and value >= 0 and float(value).is_integer()


def dbc_cache_dir() -> Path:
    """Where the parsed DBC is cached: ``$DCMG_CACHE_DIR``, else ``$XDG_CACHE_HOME/dcmg-hil``,
    else ``~/.cache/dcmg-hil``. A folder that cannot be written only costs the parse."""
    given = os.environ.get("DCMG_CACHE_DIR")
    if given:
        return Path(given)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dcmg-hil"


@lru_cache(maxsize=4)
def _load(path: str) -> Database:
    """The parsed DBC at ``path``, from the cache when the cache holds this very text."""
    text = Path(path).read_bytes()
    tag = f"{cantools.__version__}/{sys.version_info[:3]}/".encode()
    key = hashlib.sha256(tag + text).hexdigest()
    cached = dbc_cache_dir() / f"dbc-{key[:32]}.pickle"
    db = _cached(cached, key)
    if db is None:
        db = cantools.database.load_file(path, strict=True)
        # the key inside as well: a file that is renamed or cut short is not taken; in a
        # read-only home the DBC is parsed every time
        with contextlib.suppress(OSError):
            write_atomic(cached, pickle.dumps((key, db), protocol=pickle.HIGHEST_PROTOCOL))
    return db


def _cached(file: Path, key: str) -> Database | None:
    """The database cached in ``file`` if it holds ``key``'s, else None. The cache is the
    user's own folder, trusted as numba's cache of compiled code is."""
    try:
        with file.open("rb") as handle:
            stored_key, db = pickle.load(handle)
    except (OSError, EOFError, ValueError, TypeError, AttributeError, ImportError, pickle.UnpicklingError):
        return None
    return db if stored_key == key and isinstance(db, Database) else None
