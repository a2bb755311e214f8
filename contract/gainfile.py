"""The per-node gain file: what the designer writes and what a node loads at boot.

A gain file is canonical JSON (sorted keys, no spaces) of a :class:`GainSet` plus a
``sha256`` field over the canonical form of everything else and, when the designer signed
it, ``signer`` (key id) and ``ed25519`` (signature over the same canonical bytes,
:mod:`dcmg.contract.signing`). Loading checks, in order, its size and nesting depth, that
it parses (no NaN or infinity), that the schema version is this one (an older file is
refused, not guessed at: version 2 added the reference-shift limit and the node's
timeouts), that the checksum matches, the signature when a trusted key is given (then an
unsigned file is refused), the fields, their plausibility
(:mod:`dcmg.contract.plausibility`) and — when the caller says which — that it is for this
node id and this grid; each refusal is a :class:`~dcmg.errors.GainFileError` with a named
reason. Nothing here touches files:
callers read and write bytes (atomically, see :func:`dcmg.atomic.write_atomic`).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dcmg.contract import plausibility, signing
from dcmg.errors import GainFileError

SCHEMA = "dcmg-gains/2"
MAX_BYTES = 64 * 1024
"""Largest gain file read [B] (a designed one is a few kB; also the UDS download limit)."""
MAX_DEPTH = 6
"""Deepest nesting of a gain file's JSON (the schema needs 4)."""
ENVELOPE = ("sha256", "signer", "ed25519")
"""Fields around the payload: its checksum, the signing key's id and the signature."""

_FROZEN = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class InNeighbour(BaseModel):
    """One consensus link: this node listens to ``node_id`` with ``gain_V_per_pu``."""

    model_config = _FROZEN
    node_id: int = Field(ge=1)
    gain_V_per_pu: float


class SecondaryLink(BaseModel):
    """One link of the secondary (reference) layer on e_s = y_self − y_node [pu]:
    ξ̇ −= k_I e_s and δ = ξ − k_P e_s (a PI on the sharing error)."""

    model_config = _FROZEN
    node_id: int = Field(ge=1)
    gain_V_per_pu_s: float = Field(description="integral gain k_I [V/(pu·s)]")
    gain_V_per_pu: float = Field(default=0.0, description="proportional gain k_P [V/pu]")


class OperatingPointGains(BaseModel):
    model_config = _FROZEN
    V_ref_V: float = Field(gt=0, description="voltage reference V_r [V]")
    sharing_ratio: float = Field(ge=0, le=1, description="I_s")
    rated_current_A: float = Field(gt=0, description="P_n [A]")
    I_t_ref_A: float = Field(description="equilibrium converter current P_n I_s [A]")
    u_S_V: float = Field(description="steady-state VSC command [V]")


class ControllerGains(BaseModel):
    """ũ = k_V (V − V_r) + k_C (I_t − I_t,ref) + k_I v + u_G;  v̇ = (V − V_r) − K_aw φ."""

    model_config = _FROZEN
    k_V: float = Field(description="voltage gain [V/V]")
    k_C_ohm: float = Field(description="current gain [V/A]")
    k_I_per_s: float = Field(description="integral gain [V/(V·s)]")
    K_aw: float = Field(ge=0, description="anti-windup gain [1]")


class Limits(BaseModel):
    """The node's limits; the safe command (no closed-loop control) is also kept inside
    the VSC limits."""

    model_config = _FROZEN
    vsc_min_V: float = Field(description="lowest VSC command [V]")
    vsc_max_V: float = Field(description="highest VSC command [V]")
    voltage_min_V: float
    voltage_max_V: float
    secondary_limit_V: float = Field(
        gt=0, description="|δ| ≤ this: the sharing layer's largest shift of the voltage reference [V]"
    )


class Timing(BaseModel):
    """The periods the design is certified for [s]."""

    model_config = _FROZEN
    control_period_s: float = Field(gt=0)
    consensus_period_s: float = Field(gt=0)

    @property
    def consensus_ticks(self) -> int:
        """Control ticks per consensus period, n_c = round(T_c / T_s) ≥ 1."""
        return max(1, round(self.consensus_period_s / self.control_period_s))


class Timeouts(BaseModel):
    """When the node stops trusting an input [s]."""

    model_config = _FROZEN
    stale_link_s: float = Field(
        gt=0, description="a neighbour not heard for longer than this is stale (dropped, flagged) [s]"
    )
    measurement_s: float = Field(
        gt=0, description="real time: no measurement for longer than this is a fatal fault [s]"
    )


class CertificateSummary(BaseModel):
    """Where the design's certificate holds, as the node can check it at run time."""

    model_config = _FROZEN
    method: str
    gamma: float = Field(description="certified L2 gain of the network (w → z)")
    command_region_V: float = Field(description="certified while |ũ| ≤ this [V]")
    voltage_band_V: tuple[float, float]


class GainSet(BaseModel):
    """Everything one node needs to run its control law."""

    model_config = _FROZEN
    schema_version: str = Field(SCHEMA, alias="schema")
    node_id: int = Field(ge=1)
    name: str
    grid_name: str
    grid_hash: str = Field(min_length=64, max_length=64)
    version: int = Field(1, ge=1, le=65535, description="gain-set version, shown in the status frame")
    operating_point: OperatingPointGains
    controller: ControllerGains
    limits: Limits
    timing: Timing
    timeouts: Timeouts
    in_neighbours: tuple[InNeighbour, ...] = ()
    secondary_neighbours: tuple[SecondaryLink, ...] = ()
    certificate: CertificateSummary

    def payload(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True)


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def checksum(gains: GainSet) -> str:
    """SHA-256 (hex) over the canonical JSON of the gain set."""
    return hashlib.sha256(_canonical(gains.payload())).hexdigest()


def short_checksum(gains: GainSet) -> int:
    """The first 32 bits of the checksum, as sent in the node's status frame."""
    return int(checksum(gains)[:8], 16)


def encode(gains: GainSet, signing_key: Ed25519PrivateKey | None = None) -> bytes:
    """Canonical bytes of a gain file (payload plus its checksum; signed with
    ``signing_key`` when one is given)."""
    body = gains.payload()
    canonical = _canonical(body)
    body["sha256"] = hashlib.sha256(canonical).hexdigest()
    if signing_key is not None:
        body["signer"] = signing.key_id(signing.raw_public(signing_key.public_key()))
        body["ed25519"] = signing.sign(signing_key, canonical).hex()
    return _canonical(body) + b"\n"


def _hint(schema: object) -> str:
    """What to do about a schema of another version."""
    prefix, _, number = str(schema).rpartition("/")
    ours = int(SCHEMA.rpartition("/")[2])
    if prefix == SCHEMA.rpartition("/")[0] and number.isdigit() and int(number) < ours:
        return " (written by an older designer: design the grid again with `dcmg design`)"
    return ""


def _refuse_constant(name: str) -> Any:
    raise GainFileError("format", f"gain file: expected finite numbers, found {name}")


def _deeper_than(tree: Any, limit: int) -> bool:
    """Whether ``tree`` nests more than ``limit`` levels of objects and arrays (iterative:
    a hostile file cannot exhaust the stack)."""
    stack = [(tree, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict | list):
            if depth + 1 > limit:
                return True
            children = node.values() if isinstance(node, dict) else node
            stack.extend((child, depth + 1) for child in children)
    return False


_TOO_DEEP = object()


def _parse(data: bytes) -> dict[str, Any]:
    """The JSON object in ``data``, within the size and depth limits."""
    if len(data) > MAX_BYTES:
        raise GainFileError("format", f"gain file: expected at most {MAX_BYTES} B, found {len(data)} B")
    try:
        raw = json.loads(data.decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GainFileError("format", f"gain file is not valid JSON: {exc}") from exc
    except RecursionError:
        raw = _TOO_DEEP
    if raw is _TOO_DEEP or _deeper_than(raw, MAX_DEPTH):
        raise GainFileError("format", f"gain file: expected nesting depth ≤ {MAX_DEPTH}, found deeper")
    if not isinstance(raw, dict):
        raise GainFileError("format", f"gain file: expected a JSON object, found {type(raw).__name__}")
    return raw


def _verified_payload(raw: dict[str, Any], trust: bytes | None) -> dict[str, Any]:
    """``raw`` without its envelope, after the checksum and (with ``trust``) the signature."""
    schema = raw.get("schema")
    if schema != SCHEMA:
        raise GainFileError(
            "schema", f"gain file: expected schema {SCHEMA!r}, found {schema!r}{_hint(schema)}"
        )
    claimed, signer, signature = (raw.pop(k, None) for k in ENVELOPE)
    if not isinstance(claimed, str):
        raise GainFileError("checksum", "gain file: missing sha256 field")
    try:
        canonical = _canonical(raw)
    except UnicodeEncodeError as exc:  # a "\ud800"-style escape: JSON, but not Unicode text
        raise GainFileError("format", f"gain file: text that is not valid Unicode: {exc}") from exc
    actual = hashlib.sha256(canonical).hexdigest()
    if claimed != actual:
        raise GainFileError(
            "checksum", f"gain file: checksum mismatch (file says {claimed[:16]}…, content is {actual[:16]}…)"
        )
    if trust is not None:
        _check_signature(canonical, signer, signature, trust)
    return raw


def _check_signature(canonical: bytes, signer: object, signature: object, trust: bytes) -> None:
    expected = signing.key_id(trust)
    if signature is None:
        raise GainFileError("signature", f"gain file: unsigned, expected a signature by key {expected}")
    if signer != expected:
        raise GainFileError("signature", f"gain file: signed by key {signer!r}, expected key {expected}")
    try:
        sig = bytes.fromhex(signature) if isinstance(signature, str) else b""
    except ValueError:
        sig = b""
    if not signing.verify(trust, canonical, sig):
        raise GainFileError("signature", f"gain file: the signature by key {expected} does not verify")


def _validated(raw: dict[str, Any]) -> GainSet:
    try:
        gains = GainSet.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(x) for x in first["loc"])
        raise GainFileError(
            "format", f"gain file: {where}: {first['msg']} (found {first.get('input')!r})"
        ) from exc
    found = plausibility.problems(gains)
    if found:
        raise GainFileError("plausibility", "gain file: implausible " + "; ".join(found))
    return gains


def decode(
    data: bytes, *, node_id: int | None = None, grid_hash: str | None = None, trust: bytes | None = None
) -> GainSet:
    """Parse and verify gain-file bytes; ``trust`` is the raw Ed25519 public key whose
    signature is required (None: the checksum alone is checked).

    Raises
    ------
    GainFileError
        ``format`` (too large or deep, not JSON, not a table, fields invalid or not
        finite), ``schema`` (unknown version), ``checksum`` (content changed),
        ``signature`` (unsigned, another key, or forged), ``plausibility`` (a value outside
        the designer's envelope), ``node_id`` or ``grid_hash`` (meant for another node or
        grid).
    """
    gains = _validated(_verified_payload(_parse(data), trust))
    if node_id is not None and gains.node_id != node_id:
        raise GainFileError("node_id", f"gain file is for node {gains.node_id}, expected node {node_id}")
    if grid_hash is not None and gains.grid_hash != grid_hash:
        raise GainFileError(
            "grid_hash",
            f"gain file is for grid {gains.grid_hash[:16]}…, expected grid {grid_hash[:16]}…",
        )
    return gains
