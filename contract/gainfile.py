"""The per-node gain file: what the designer writes and what a node loads at boot.

A gain file is canonical JSON (sorted keys, no spaces) of a :class:`GainSet` plus a
``sha256`` field over the canonical form of everything else. Loading checks, in order,
that it parses, that the schema version is this one (an older file is refused, not
guessed at: version 2 added the reference-shift limit and the node's timeouts), that the checksum matches, and — when
the caller says which — that it is for this node id and this grid; each refusal is a
:class:`~dcmg.errors.GainFileError` with a named reason. Nothing here touches files:
callers read and write bytes (atomically, see :func:`dcmg.atomic.write_atomic`).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dcmg.errors import GainFileError

SCHEMA = "dcmg-gains/2"

_FROZEN = ConfigDict(frozen=True, extra="forbid")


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


def encode(gains: GainSet) -> bytes:
    """Canonical bytes of a gain file (payload plus its checksum)."""
    body = gains.payload()
    body["sha256"] = checksum(gains)
    return _canonical(body) + b"\n"


def _hint(schema: object) -> str:
    """What to do about a schema of another version."""
    prefix, _, number = str(schema).rpartition("/")
    ours = int(SCHEMA.rpartition("/")[2])
    if prefix == SCHEMA.rpartition("/")[0] and number.isdigit() and int(number) < ours:
        return " (written by an older designer: design the grid again with `dcmg design`)"
    return ""


def decode(data: bytes, *, node_id: int | None = None, grid_hash: str | None = None) -> GainSet:
    """Parse and verify gain-file bytes.

    Raises
    ------
    GainFileError
        ``format`` (not JSON / not a table / fields invalid), ``schema`` (unknown version),
        ``checksum`` (content changed), ``node_id`` or ``grid_hash`` (meant for another
        node or grid).
    """
    try:
        raw = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GainFileError("format", f"gain file is not valid JSON: {exc}") from exc
    if not isinstance(raw, dict):
        raise GainFileError("format", f"gain file: expected a JSON object, found {type(raw).__name__}")
    schema = raw.get("schema")
    if schema != SCHEMA:
        raise GainFileError(
            "schema", f"gain file: expected schema {SCHEMA!r}, found {schema!r}{_hint(schema)}"
        )
    claimed = raw.pop("sha256", None)
    if not isinstance(claimed, str):
        raise GainFileError("checksum", "gain file: missing sha256 field")
    try:
        actual = hashlib.sha256(_canonical(raw)).hexdigest()
    except UnicodeEncodeError as exc:  # a "\ud800"-style escape: JSON, but not Unicode text
        raise GainFileError("format", f"gain file: text that is not valid Unicode: {exc}") from exc
    if claimed != actual:
        raise GainFileError(
            "checksum", f"gain file: checksum mismatch (file says {claimed[:16]}…, content is {actual[:16]}…)"
        )
    try:
        gains = GainSet.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        where = ".".join(str(x) for x in first["loc"])
        raise GainFileError(
            "format", f"gain file: {where}: {first['msg']} (found {first.get('input')!r})"
        ) from exc
    if node_id is not None and gains.node_id != node_id:
        raise GainFileError("node_id", f"gain file is for node {gains.node_id}, expected node {node_id}")
    if grid_hash is not None and gains.grid_hash != grid_hash:
        raise GainFileError(
            "grid_hash",
            f"gain file is for grid {gains.grid_hash[:16]}…, expected grid {grid_hash[:16]}…",
        )
    return gains
