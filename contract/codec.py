"""Frame codecs compiled once from the DBC: the per-tick hot path without cantools' per-call
work.

Each message's layout is read from the DBC (cantools' parsed database) when the codec is
built, so a DBC change needs no code change. A message whose signals all sit on whole
bytes with a width of 8, 16, 32 or 64 bits packs and unpacks with one precompiled
``struct.Struct``; any other integer layout (bit fields, either byte order) goes through
one integer of the whole payload with a shift and a mask per signal. Floating-point or
multiplexed signals are not compiled (:func:`compile_message` returns None) and stay with
cantools. Scaling, rounding and range checks are cantools' own rules, and tests keep both
equal on every message and on random payloads.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from cantools.database.can import Message
from cantools.database.conversion import IdentityConversion, LinearIntegerConversion

from dcmg.errors import DcmgError

DECODE_SLACK = 1e-9
"""A decoded value may exceed its signal's range by this much (rounding) [signal unit]."""
ENCODE_SLACK_PER_SCALE = 1e-6
"""cantools' encode range slack, in units of the signal's scale."""
_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h"}
_STRUCT_CODES |= {(32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


class CodecError(DcmgError, ValueError):
    """A value cannot be encoded: missing or unknown signal, not a number, out of range."""


@dataclass(frozen=True)
class SignalLayout:
    """Where one signal sits and how its raw integer maps to the physical value."""

    name: str
    shift: int
    """Bit position of the signal's least significant bit in the payload integer."""
    length: int
    signed: bool
    scale: float
    offset: float
    integer: bool
    """cantools' integer conversion (integer scale and offset): exact divmod on encode."""
    minimum: float
    maximum: float
    choices: frozenset[int]
    """Raw values with a name: cantools encodes them without a range check."""

    def to_physical(self, raw: int) -> float:
        if self.signed and raw >> (self.length - 1):
            raw -= 1 << self.length
        return float(raw * self.scale + self.offset)

    def to_raw(self, value: Any, message: str) -> int:
        """The raw integer of a physical value, by cantools' rounding and range rule."""
        if not isinstance(value, int | float):
            raise CodecError(f'signal "{self.name}" of {message}: expected a number, found {value!r}')
        raw = self._scaled_to_raw(value)
        slack = abs(self.scale) * ENCODE_SLACK_PER_SCALE
        if raw not in self.choices and not (self.minimum - slack <= value <= self.maximum + slack):
            raise CodecError(
                f'signal "{self.name}" of {message}: expected {self.minimum} … {self.maximum}, found {value}'
            )
        lo, hi = (
            (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1)
            if self.signed
            else (0, (1 << self.length) - 1)
        )
        if not lo <= raw <= hi:
            raise CodecError(
                f'signal "{self.name}" of {message}: raw value {raw} does not fit {self.length} bits'
            )
        return raw

    def _scaled_to_raw(self, value: float) -> int:
        if isinstance(value, float) and not math.isfinite(value):
            raise CodecError(f'signal "{self.name}": expected a finite number, found {value}')
        raw = value - self.offset
        if self.integer:
            quotient, remainder = divmod(raw, self.scale)
            raw = quotient if remainder == 0 else raw / self.scale
        else:
            raw = raw / self.scale
        return round(raw)

    def in_range(self, value: float) -> bool:
        return self.minimum - DECODE_SLACK <= value <= self.maximum + DECODE_SLACK


class MessageCodec:
    """Encode and decode one message's payload by its compiled layout.

    The decode and encode functions are generated once per message from the layout, at
    their first use (the way :mod:`dataclasses` builds ``__init__``): straight-line code
    with the DBC's constants bound, no loop, no per-signal call.
    """

    def __init__(self, message: Message, signals: Sequence[SignalLayout], big_endian: bool) -> None:
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.signals = tuple(signals)
        self.names = tuple(s.name for s in self.signals)
        self._names = frozenset(self.names)
        self._packer = None if big_endian else _aligned_struct(self.signals, self.length)
        self._order = "big" if big_endian else "little"

    # Generated at first use (a process uses a few of the DBC's messages), then plain
    # attributes: a call costs no more than a method's.
    @cached_property
    def decode(self):
        """``decode(data)``: the physical values in :attr:`names` order, None if one is out
        of its range. ``data`` must be :attr:`length` bytes (the caller checks the DLC)."""
        return _build_decode(self.signals, self._packer, self._order, as_dict=False)

    @cached_property
    def decode_dict(self):
        """``decode_dict(data)``: the same as {name: value}."""
        return _build_decode(self.signals, self._packer, self._order, as_dict=True)

    @cached_property
    def _encode(self):
        return _build_encode(self.signals, self._packer, self._order, self.length, self.name)

    def prepare(self) -> None:
        """Generate the decode and encode functions now (at start-up: a real-time process's
        first frame of a message then does not wait for Python's compiler, ≈ 0.3 ms each)."""
        _ = self.decode, self.decode_dict, self._encode

    def encode(self, values: Mapping[str, Any]) -> bytes:
        """The payload of these physical values (exactly the message's signals)."""
        if len(values) != len(self.names) or not self._names.issuperset(values):
            raise CodecError(self._signal_problems(values))
        try:
            return self._encode(values)
        except (TypeError, ValueError, OverflowError):
            for s in self.signals:  # find the culprit for the message
                s.to_raw(values[s.name], self.name)
            raise

    def _signal_problems(self, values: Mapping[str, Any]) -> str:
        missing = [f'signal "{n}" is required' for n in sorted(self._names.difference(values))]
        unknown = [f'no signal "{n}"' for n in sorted(set(values) - self._names)]
        return f"{self.name}: {'; '.join(missing + unknown)} (expected the signals {sorted(self.names)})"


def _build_decode(signals: Sequence[SignalLayout], packer, order: str, as_dict: bool):
    env: dict[str, Any] = {"_unpack": packer.unpack if packer else None, "_from": int.from_bytes}
    lines = ["def decode(data):"]
    if packer is not None:
        lines.append(f"    {', '.join(f'r{i}' for i in range(len(signals)))}, = _unpack(data)")
    else:
        lines.append(f"    w = _from(data, {order!r})")
        for i, s in enumerate(signals):
            lines.append(f"    r{i} = (w >> {s.shift}) & {(1 << s.length) - 1}")
            if s.signed:
                lines.append(f"    if r{i} >> {s.length - 1}: r{i} -= {1 << s.length}")
    checks = []
    for i, s in enumerate(signals):
        env |= {f"sc{i}": s.scale, f"of{i}": s.offset}
        env |= {f"lo{i}": s.minimum - DECODE_SLACK, f"hi{i}": s.maximum + DECODE_SLACK}
        lines.append(f"    v{i} = float(r{i} * sc{i} + of{i})")
        checks.append(f"lo{i} <= v{i} <= hi{i}")
    if as_dict:
        result = "{" + ", ".join(f"{s.name!r}: v{i}" for i, s in enumerate(signals)) + "}"
    else:
        result = "(" + "".join(f"v{i}, " for i in range(len(signals))) + ")"
    lines += [f"    if {' and '.join(checks)}:", f"        return {result}", "    return None"]
    return _compile(lines, env, "decode")


def _build_encode(signals: Sequence[SignalLayout], packer, order: str, length: int, message: str):
    env: dict[str, Any] = {"_pack": packer.pack if packer else None, "_round": round, "_divmod": divmod}
    env["_refuse"] = _refuse
    lines = ["def encode(values):"]
    for i, s in enumerate(signals):
        slack = abs(s.scale) * ENCODE_SLACK_PER_SCALE
        env |= {f"sg{i}": s, f"sc{i}": s.scale, f"of{i}": s.offset, f"ch{i}": s.choices}
        env |= {f"lo{i}": s.minimum - slack, f"hi{i}": s.maximum + slack}
        lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.signed else (0, (1 << s.length) - 1)
        lines.append(f"    v{i} = values[{s.name!r}]")
        lines += _to_raw_lines(i, s)
        lines.append(f"    if not (lo{i} <= v{i} <= hi{i} or r{i} in ch{i}) or not {lo} <= r{i} <= {hi}:")
        lines.append(f"        _refuse(sg{i}, v{i}, {message!r})")
    raws = [f"r{i}" for i in range(len(signals))]
    if packer is not None:
        lines.append(f"    return _pack({', '.join(raws)})")
    else:
        parts = [f"((r{i} & {(1 << s.length) - 1}) << {s.shift})" for i, s in enumerate(signals)]
        lines.append(f"    return ({' | '.join(parts)}).to_bytes({length}, {order!r})")
    return _compile(lines, env, "encode")


def _to_raw_lines(i: int, s: SignalLayout) -> list[str]:
    """cantools' scaled-to-raw rule (round half to even; exact divmod for integer scales)."""
    if s.integer and s.scale == 1 and s.offset == 0:
        return [f"    r{i} = _round(v{i})"]
    if s.integer:
        return [
            f"    q{i}, m{i} = _divmod(v{i} - of{i}, sc{i})",
            f"    r{i} = _round(q{i} if m{i} == 0 else (v{i} - of{i}) / sc{i})",
        ]
    return [f"    r{i} = _round((v{i} - of{i}) / sc{i})"]


def _refuse(sig: SignalLayout, value: Any, message: str) -> None:
    sig.to_raw(value, message)  # raises the detailed error
    raise CodecError(f'signal "{sig.name}": cannot encode {value!r}')


def _compile(lines: list[str], env: dict[str, Any], name: str):
    namespace: dict[str, Any] = {}
    exec(compile("\n".join(lines), f"<dcmg codec {name}>", "exec"), env, namespace)
    return namespace[name]


def _aligned_struct(signals: Sequence[SignalLayout], length: int) -> struct.Struct | None:
    """A little-endian Struct that unpacks every signal in order, or None if one is not on
    whole bytes of a struct width (or the signals overlap or are out of order)."""
    fmt, pos = "<", 0
    for s in signals:
        code = _STRUCT_CODES.get((s.length, s.signed))
        if code is None or s.shift % 8 or s.shift < pos:
            return None
        fmt += "x" * ((s.shift - pos) // 8) + code
        pos = s.shift + s.length
    return struct.Struct(fmt + "x" * ((8 * length - pos) // 8))


def compile_message(message: Message) -> MessageCodec | None:
    """The compiled codec of ``message``, or None if it has float, multiplexed or mixed
    byte-order signals (cantools handles those)."""
    sigs = message.signals
    orders = {s.byte_order for s in sigs}
    if not sigs or len(orders) != 1 or message.is_multiplexed() or any(s.conversion.is_float for s in sigs):
        return None
    big = orders == {"big_endian"}
    layouts = [_layout(s, message.length, big) for s in sigs]
    if not big:
        layouts.sort(key=lambda s: s.shift)
    return MessageCodec(message, layouts, big)


def _layout(sig, length: int, big: bool) -> SignalLayout:
    if big:  # cantools' start is the MSB in sawtooth numbering; count from the payload's MSB
        msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
        shift = 8 * length - msb - sig.length
    else:
        shift = sig.start
    conv = sig.conversion
    return SignalLayout(
        name=sig.name,
        shift=shift,
        length=sig.length,
        signed=sig.is_signed,
        scale=conv.scale,
        offset=conv.offset,
        integer=isinstance(conv, IdentityConversion | LinearIntegerConversion),
        minimum=-math.inf if sig.minimum is None else sig.minimum,
        maximum=math.inf if sig.maximum is None else sig.maximum,
        choices=frozenset(conv.choices or ()),
    )


def compile_messages(messages: Sequence[Message]) -> dict[int, MessageCodec]:
    """Frame id → compiled codec, for every message that compiles."""
    out = {}
    for m in messages:
        codec = compile_message(m)
        if codec is not None:
            out[m.frame_id] = codec
    return out
