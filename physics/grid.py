"""The microgrid description: a TOML file validated into frozen, typed objects.

A description names every distributed generator (DG) with its converter filter, its local
ZIP load and its VSC command limits; every RL line with its orientation (``from`` → ``to``
defines the incidence matrix, +1 at ``from``, −1 at ``to``); the allowed voltage band; and
the design options. Units are part of every field name (``_ohm``, ``_H``, ``_F``, ``_V``,
``_A``, ``_W``, ``_s``).

Grid-level defaults (``[voltage] reference_V``, ``[vsc] min_V``/``max_V``) fill any DG that
does not set its own ``reference_V``/``vsc_min_V``/``vsc_max_V``.

Every number must be finite and inside the physical range :data:`GRID_RANGES` states for it
(wide enough for every DC microgrid of the literature, 24 V to 1.5 kV); the TOML text is
read within :data:`MAX_TOML_BYTES` and :data:`MAX_TOML_DEPTH`. Loading never stops at the
first problem: :func:`load_grid` raises one :class:`~dcmg.errors.GridConfigError` listing
every field problem *and* every cross-field problem among the fields that are valid, each
naming the item, what was expected and what was found.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import PydanticUndefined

from dcmg.errors import GridConfigError

#: The largest DG id: node ids index per-node CAN frames (see ``dbc/``).
MAX_DG_ID = 64
#: The most lines a grid can have: one per pair of DGs.
MAX_LINES = MAX_DG_ID * (MAX_DG_ID - 1) // 2
#: The largest description or scenario file read [bytes]; a 64-DG meshed grid is ≈ 20 kB.
MAX_TOML_BYTES = 1 << 20
#: The deepest nesting of arrays and tables read; descriptions use 3 levels.
MAX_TOML_DEPTH = 20
#: The longest name or label [characters].
MAX_NAME_CHARS = 200


# Physical ranges ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Range:
    """The values a quantity may take: ``low`` … ``high`` in ``unit``.

    ``low_open`` excludes ``low`` (a voltage must be > 0 V); ``integer`` asks for a whole
    number (ids, counts). Every value must also be finite."""

    low: float
    high: float
    unit: str = ""
    low_open: bool = False
    integer: bool = False

    def __str__(self) -> str:
        left = "(" if self.low_open else "["
        unit = f" {self.unit}" if self.unit else ""
        return f"{left}{self._num(self.low)}, {self._num(self.high)}]{unit}"

    def _num(self, x: float) -> str:
        return str(int(x)) if self.integer else f"{x:g}"

    def contains(self, value: object) -> bool:
        """Whether ``value`` is a number of the right kind inside the range."""
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        if self.integer and not isinstance(value, numbers.Integral):
            return False
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        return above and value <= self.high

    def expected(self) -> str:
        """``an integer in [1, 64]`` / ``a value in (0, 1500] V``: for error messages."""
        return f"{'an integer' if self.integer else 'a value'} in {self}"

    def field(self, default: Any = PydanticUndefined, description: str = "", **extra: Any) -> Any:
        """A pydantic field that accepts exactly this range (strict types, finite numbers)."""
        if self.integer:
            bounds: dict[str, Any] = {"le": int(self.high), ("gt" if self.low_open else "ge"): int(self.low)}
        else:
            bounds = {"le": self.high, ("gt" if self.low_open else "ge"): self.low, "allow_inf_nan": False}
        text = f"{description}; allowed {self}" if description else f"allowed {self}"
        return Field(default, strict=True, description=text, **bounds, **extra)


_GRID_V = Range(0.0, 1500.0, "V", low_open=True)  # IEC low-voltage DC ends at 1.5 kV
_VSC_V = Range(0.0, 3000.0, "V")  # commands need headroom above the grid voltage
_WEIGHT = Range(1e-6, 1e6)
_COST = Range(0.0, 1e6)
_PERIOD = Range(1e-5, 1.0, "s")  # 100 kHz … 1 Hz

#: Every number of a description file and the values it may take, by location (list indices
#: left out: ``dg.load.P_W`` is the constant-power load of any DG). Wide enough for every DC
#: microgrid of the literature: 24 V to 1.5 kV, µH cables to 10 H chokes, W to 100 MW.
GRID_RANGES: Mapping[str, Range] = MappingProxyType(
    {
        "voltage.reference_V": _GRID_V,
        "voltage.min_V": _GRID_V,
        "voltage.max_V": _GRID_V,
        "vsc.min_V": _VSC_V,
        "vsc.max_V": _VSC_V,
        "vsc.supply_V": Range(0.0, 3000.0, "V", low_open=True),
        "dg.id": Range(1, MAX_DG_ID, integer=True),
        "dg.R_t_ohm": Range(1e-6, 1e3, "Ω"),
        "dg.L_t_H": Range(1e-9, 10.0, "H"),
        "dg.C_t_F": Range(1e-9, 10.0, "F"),
        "dg.rating_W": Range(1.0, 1e8, "W"),
        "dg.reference_V": _GRID_V,
        "dg.vsc_min_V": _VSC_V,
        "dg.vsc_max_V": _VSC_V,
        "dg.position": Range(-1e6, 1e6),
        "dg.load.R_ohm": Range(1e-6, 1e9, "Ω"),
        "dg.load.Y_S": Range(0.0, 1e6, "S"),
        "dg.load.I_A": Range(0.0, 1e5, "A"),
        "dg.load.P_W": Range(0.0, 1e8, "W"),
        "line.from": Range(1, MAX_DG_ID, integer=True),
        "line.to": Range(1, MAX_DG_ID, integer=True),
        "line.R_ohm": Range(1e-6, 1e3, "Ω"),
        "line.L_H": Range(1e-9, 10.0, "H"),
        "design.p_dg": _WEIGHT,
        "design.p_line": _WEIGHT,
        "design.gamma_bar": Range(1e-6, 1e9),
        "design.cost_gamma": _COST,
        "design.cost_distance": _COST,
        "design.physical_link_factor": _WEIGHT,
        "design.control_period_s": _PERIOD,
        "design.consensus_period_s": _PERIOD,
        "design.link_cost_weight": _COST,
        "design.load_envelope.impedance_min": Range(0.0, 1.0, "× nominal"),
        "design.load_envelope.power_min": Range(0.0, 1.0, "× nominal"),
        "design.load_envelope.power_max": Range(1.0, 100.0, "× nominal"),
    }
)


def _q(key: str, default: Any = PydanticUndefined, description: str = "", **extra: Any) -> Any:
    """The field for the quantity at ``key`` of :data:`GRID_RANGES`."""
    return GRID_RANGES[key].field(default, description, **extra)


def range_key(loc: Iterable[Any]) -> str:
    """The :data:`GRID_RANGES`-style key of an error location: list indices left out."""
    return ".".join(str(k) for k in loc if not isinstance(k, int))


_Coordinate = Annotated[float, GRID_RANGES["dg.position"].field()]
_Name = Annotated[str, Field(max_length=MAX_NAME_CHARS)]


# The description ------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    """A number of any numeric type (numpy's too) as a plain ``int``/``float``; lists item-wise."""
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, list | tuple):
        return type(value)(_plain(v) for v in value)
    return value


class Record(BaseModel):
    """Base of every table of a description or scenario: frozen, no unknown keys, and the
    numbers of a caller's dict (numpy scalars included) taken as plain numbers, so the strict
    checks refuse only what TOML itself could not mean (strings, booleans for numbers)."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)

    @model_validator(mode="before")
    @classmethod
    def _plain_numbers(cls, data: Any) -> Any:
        return {k: _plain(v) for k, v in data.items()} if isinstance(data, Mapping) else data


class ZipLoad(Record):
    """The load at one DG's point of common coupling (PCC).

    The constant-impedance part is given either as a resistance ``R_ohm`` or as a
    conductance ``Y_S`` (not both); omit both for no impedance load.
    """

    R_ohm: float | None = _q("dg.load.R_ohm", None, "constant-impedance load resistance [Ω]")
    Y_S: float | None = _q("dg.load.Y_S", None, "constant-impedance load conductance [S]")
    I_A: float = _q("dg.load.I_A", 0.0, "constant-current load [A]")
    P_W: float = _q("dg.load.P_W", 0.0, "constant-power load (CPL) [W]")

    @model_validator(mode="after")
    def _one_impedance_form(self) -> ZipLoad:
        if self.R_ohm is not None and self.Y_S is not None:
            raise ValueError(
                f"give the impedance load as R_ohm or Y_S, not both (found R_ohm={self.R_ohm}, "
                f"Y_S={self.Y_S})"
            )
        return self

    @property
    def conductance_S(self) -> float:
        """Conductance of the constant-impedance part [S] (0 when absent)."""
        if self.R_ohm is not None:
            return 1.0 / self.R_ohm
        return self.Y_S or 0.0


class DG(Record):
    """One distributed generator: VSC with RLC filter, its local load and limits."""

    id: int = _q("dg.id", description="node id, also the CAN node number")
    name: _Name = Field("", description="display name; defaults to 'DG<id>'")
    R_t_ohm: float = _q("dg.R_t_ohm", description="converter filter resistance R_t [Ω]")
    L_t_H: float = _q("dg.L_t_H", description="converter filter inductance L_t [H]")
    C_t_F: float = _q("dg.C_t_F", description="PCC filter capacitance C_t [F]")
    rating_W: float = _q(
        "dg.rating_W", description="power rating [W]; rated current is rating / nominal voltage"
    )
    reference_V: float = _q("dg.reference_V", description="desired PCC reference voltage [V]")
    vsc_min_V: float = _q("dg.vsc_min_V", description="lowest VSC voltage command [V]")
    vsc_max_V: float = _q("dg.vsc_max_V", description="highest VSC voltage command [V]")
    load: ZipLoad = Field(default_factory=ZipLoad)
    position: tuple[_Coordinate, _Coordinate] | None = Field(
        None, description="location used for the communication cost (unitless plane coordinates)"
    )

    @model_validator(mode="before")
    @classmethod
    def _default_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and not data.get("name") and "id" in data:
            data = {**data, "name": f"DG{data['id']}"}
        return data


class Line(Record):
    """An RL line between two DGs; ``from``/``to`` fix the orientation of its current."""

    from_dg: int = _q("line.from", alias="from", description="DG id at the +1 end of the incidence matrix")
    to_dg: int = _q("line.to", alias="to", description="DG id at the −1 end of the incidence matrix")
    R_ohm: float = _q("line.R_ohm", description="line resistance R_l [Ω]")
    L_H: float = _q("line.L_H", description="line inductance L_l [H]")
    name: _Name = Field("", description="display name; defaults to 'DG<from>-DG<to>'")

    @model_validator(mode="before")
    @classmethod
    def _default_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and not data.get("name"):
            a = data.get("from", data.get("from_dg", "?"))
            b = data.get("to", data.get("to_dg", "?"))
            data = {**data, "name": f"DG{a}-DG{b}"}
        return data


class VoltageBand(Record):
    """The allowed PCC voltage band, which also bounds the CPL sector."""

    reference_V: float = _q("voltage.reference_V", description="nominal (desired) reference voltage [V]")
    min_V: float = _q("voltage.min_V", description="lowest allowed PCC voltage [V]")
    max_V: float = _q("voltage.max_V", description="highest allowed PCC voltage [V]")


class VscDefaults(Record):
    """Default VSC command limits for DGs that do not set their own."""

    min_V: float = _q("vsc.min_V", 0.0, "lowest VSC voltage command [V]")
    max_V: float = _q("vsc.max_V", 60.0, "highest VSC voltage command [V]")
    supply_V: float = _q("vsc.supply_V", 120.0, "converter DC supply voltage [V] (informative)")


class LoadEnvelope(Record):
    """The loads the design must be stable for, as multiples of each DG's nominal load.

    The impedance loads may drop from nominal to ``impedance_min`` × nominal and the
    constant-power loads range over [``power_min``, ``power_max``] × nominal; the gains are
    placed for the worst corner and the sharing layer is certified over all of it."""

    impedance_min: float = _q("design.load_envelope.impedance_min", 0.0, "smallest impedance load")
    power_min: float = _q("design.load_envelope.power_min", 0.0, "smallest constant-power load")
    power_max: float = _q("design.load_envelope.power_max", 2.0, "largest constant-power load")


class DesignOptions(Record):
    """Options of the offline designer and the node timing."""

    p_dg: float = _q("design.p_dg", 0.1, "storage weight p_i of every DG in the global LMI")
    p_line: float = _q("design.p_line", 0.01, "storage weight p̄_l of every line in the global LMI")
    gamma_bar: float = _q("design.gamma_bar", 1000.0, "upper bound γ̄ on γ² of the global L2 gain")
    graph: Literal["hard", "soft"] = Field(
        "soft", description="hard: links only between physical neighbours; soft: any link, costed"
    )
    cost_gamma: float = _q("design.cost_gamma", 1.0, "weight c_1 of γ² in the global objective")
    cost_distance: float = _q("design.cost_distance", 1.0, "communication cost per unit of distance")
    physical_link_factor: float = _q(
        "design.physical_link_factor", 0.5, "cost factor of a link between physically adjacent DGs"
    )
    control_period_s: float = _q("design.control_period_s", 1e-3, "local control period T_s [s]")
    consensus_period_s: float = _q("design.consensus_period_s", 1e-2, "consensus broadcast period T_c [s]")
    sharing_layer: bool = Field(
        True, strict=True, description="design the distributed secondary (sharing) layer and its topology"
    )
    link_cost_weight: float = _q(
        "design.link_cost_weight",
        0.01,
        "weight w_c of the communication cost against the sharing H2² in the sharing layer's topology",
    )
    load_envelope: LoadEnvelope = Field(
        default_factory=LoadEnvelope, description="loads the design is placed and certified for"
    )


class Grid(Record):
    """A validated microgrid description. Construct it with :func:`load_grid` or
    :func:`parse_grid`; every instance is internally consistent."""

    name: _Name = Field(min_length=1, description="short name of the grid")
    description: str = Field("", max_length=10 * MAX_NAME_CHARS)
    voltage: VoltageBand
    vsc: VscDefaults = Field(default_factory=VscDefaults)
    design: DesignOptions = Field(default_factory=DesignOptions)
    dg: tuple[DG, ...] = Field(max_length=MAX_DG_ID, description="the DGs, in matrix order")
    line: tuple[Line, ...] = Field(default=(), max_length=MAX_LINES, description="the lines, in matrix order")

    @model_validator(mode="before")
    @classmethod
    def _fill_dg_defaults(cls, data: Any) -> Any:
        return _with_dg_defaults(data)[0] if isinstance(data, Mapping) else data

    @model_validator(mode="after")
    def _consistent(self) -> Grid:
        problems = consistency_problems(FieldView(self.model_dump(by_alias=True)))
        if problems:
            raise ValueError("\n".join(problems))
        return self

    # Derived quantities -------------------------------------------------------------------
    @property
    def n_dg(self) -> int:
        """Number of DGs, N."""
        return len(self.dg)

    @property
    def n_line(self) -> int:
        """Number of lines, L."""
        return len(self.line)

    @property
    def dg_ids(self) -> tuple[int, ...]:
        return tuple(d.id for d in self.dg)

    def index_of(self, dg_id: int) -> int:
        """Matrix index (0-based) of the DG with this id."""
        for k, d in enumerate(self.dg):
            if d.id == dg_id:
                return k
        raise KeyError(f"no DG with id {dg_id} in grid {self.name!r} (ids: {list(self.dg_ids)})")

    def rated_current_A(self) -> tuple[float, ...]:
        """P_n of each DG: its rated current, rating / nominal reference voltage [A]."""
        return tuple(d.rating_W / self.voltage.reference_V for d in self.dg)


#: DG fields filled from grid-level defaults, and where the default is.
_DG_DEFAULTS = {
    "reference_V": ("voltage", "reference_V"),
    "vsc_min_V": ("vsc", "min_V"),
    "vsc_max_V": ("vsc", "max_V"),
}


def _with_dg_defaults(
    data: Mapping[str, Any],
) -> tuple[dict[str, Any], dict[tuple[Any, ...], tuple[str, str]]]:
    """``data`` with the grid-level defaults filled into every DG that lacks them, and the
    location of each filled value's default (so a bad default is reported once, not per DG)."""
    data = dict(data)
    builtin = {"vsc_min_V": VscDefaults().min_V, "vsc_max_V": VscDefaults().max_V}
    filled: dict[tuple[Any, ...], tuple[str, str]] = {}
    dgs = data.get("dg")
    if not isinstance(dgs, list | tuple):
        return data, filled
    entries = []
    for k, entry in enumerate(dgs):
        if isinstance(entry, Mapping):
            entry = dict(entry)
            for key, (section, field) in _DG_DEFAULTS.items():
                table = data.get(section)
                value = table.get(field, builtin.get(key)) if isinstance(table, Mapping) else builtin.get(key)
                if key not in entry and value is not None:
                    entry[key] = value
                    filled[("dg", k, key)] = (section, field)
        entries.append(entry)
    data["dg"] = entries
    return data, filled


# Cross-field checks -------------------------------------------------------------------------


_ABSENT = object()


def _finite(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


class FieldView:
    """Read access to the values of a raw description that passed field validation.

    Cross-field checks read through it, so they still run, and report, when other fields of
    the same file are invalid: a value whose location (or a parent's) failed reads as None.
    """

    def __init__(self, data: Any, bad_locs: Iterable[tuple[Any, ...]] = ()) -> None:
        self._data = data
        self._bad = frozenset(tuple(loc) for loc in bad_locs)

    def _get(self, path: tuple[Any, ...]) -> Any:
        if any(path[:k] in self._bad for k in range(len(path) + 1)):
            return None
        node = self._data
        for key in path:
            if isinstance(key, int) and isinstance(node, list | tuple) and 0 <= key < len(node):
                node = node[key]
            elif isinstance(key, str) and isinstance(node, Mapping):
                node = node.get(key, _ABSENT)
            else:
                return None
            if node is _ABSENT:
                return _ABSENT
        return node

    def value(self, *path: Any) -> Any:
        """The raw value at ``path`` (keys and list indices), or None."""
        v = self._get(path)
        return None if v is _ABSENT else v

    def number(self, *path: Any) -> float | None:
        """The finite number at ``path``, or None."""
        return _finite(_plain(self.value(*path)))

    def number_or(self, default: float, *path: Any) -> float | None:
        """The finite number at ``path``; ``default`` when an optional key is absent."""
        v = self._get(path)
        return default if v is _ABSENT else _finite(_plain(v))

    def integer(self, *path: Any) -> int | None:
        """The integer at ``path``, or None."""
        v = _plain(self.value(*path))
        return v if isinstance(v, int) and not isinstance(v, bool) else None

    def count(self, *path: Any) -> int:
        """The number of entries of the list at ``path`` (0 when it is not a list)."""
        v = self.value(*path)
        return len(v) if isinstance(v, list | tuple) else 0


def item_label(view: FieldView, key: str, idx: int) -> str:
    """``[[dg]] #2 (id 2)`` / ``[[line]] #3 (2→4)``: how messages name a table of a list."""
    label = f"[[{key}]] #{idx + 1}"
    entry = view.value(key, idx)
    if not isinstance(entry, Mapping):
        return label
    if key == "dg" and "id" in entry:
        return f"{label} (id {entry['id']})"
    if key == "line":
        return f"{label} ({entry.get('from', '?')}→{entry.get('to', '?')})"
    return label


def consistency_problems(view: FieldView) -> list[str]:
    """Every cross-field problem among the valid fields of a defaults-filled description."""
    problems = _band_problems(view)
    if isinstance(view.value("dg"), list | tuple) and view.count("dg") == 0:
        problems.append("dg: expected at least one [[dg]] table, found none")
    ids = [view.integer("dg", k, "id") for k in range(view.count("dg"))]
    dg_problems = _dg_problems(view, ids)
    known = None if None in ids else set(ids)
    line_problems = _line_problems(view, known)
    problems += dg_problems + line_problems
    ends = [
        (view.integer("line", k, "from"), view.integer("line", k, "to")) for k in range(view.count("line"))
    ]
    topology_known = known is not None and len(known) == len(ids) and all(None not in e for e in ends)
    if topology_known and not line_problems and len(known) > 1:
        islands = _components(known, ends)
        if len(islands) > 1:
            shown = "; ".join("{" + ", ".join(map(str, sorted(c))) + "}" for c in islands)
            problems.append(
                f"physical graph: expected all DGs connected by lines, found {len(islands)} "
                f"separate parts: {shown}"
            )
    return problems + _timing_problems(view)


def _band_problems(view: FieldView) -> list[str]:
    lo, hi, ref = (view.number("voltage", f) for f in ("min_V", "max_V", "reference_V"))
    if lo is None or hi is None:
        return []
    if lo >= hi:
        return [f"voltage band: expected min_V < max_V, found min_V={lo} V, max_V={hi} V"]
    if ref is not None and not lo <= ref <= hi:
        return [f"voltage band: expected reference_V inside [{lo}, {hi}] V, found {ref} V"]
    return []


def _dg_problems(view: FieldView, ids: list[int | None]) -> list[str]:
    lo, hi = view.number("voltage", "min_V"), view.number("voltage", "max_V")
    band_ok = lo is not None and hi is not None and lo < hi
    problems: list[str] = []
    seen: dict[int, int] = {}
    for k, dg_id in enumerate(ids):
        where = item_label(view, "dg", k)
        if dg_id is not None and dg_id in seen:
            problems.append(f"{where}: id {dg_id} is already used by [[dg]] #{seen[dg_id]}")
        if dg_id is not None:
            seen.setdefault(dg_id, k + 1)
        ref, vmin, vmax = (view.number("dg", k, f) for f in ("reference_V", "vsc_min_V", "vsc_max_V"))
        if vmin is not None and vmax is not None and vmin >= vmax:
            problems.append(
                f"{where}: VSC limits inverted: expected vsc_min_V < vsc_max_V, "
                f"found vsc_min_V={vmin} V, vsc_max_V={vmax} V"
            )
        elif vmin is not None and vmax is not None and ref is not None and not vmin < ref < vmax:
            problems.append(
                f"{where}: expected reference_V inside the VSC command range ({vmin}, {vmax}) V, found {ref} V"
            )
        if band_ok and ref is not None and not lo <= ref <= hi:
            problems.append(
                f"{where}: expected reference_V inside the voltage band [{lo}, {hi}] V, found {ref} V"
            )
    return problems


def _line_problems(view: FieldView, known: set[int] | None) -> list[str]:
    """Lines to unknown DGs (only judged when every DG id is valid), self-lines, duplicates."""
    problems: list[str] = []
    pairs: dict[frozenset[int], int] = {}
    for k in range(view.count("line")):
        where = item_label(view, "line", k)
        a, b = view.integer("line", k, "from"), view.integer("line", k, "to")
        if known is not None:
            for x in (a, b):
                if x is not None and x not in known:
                    problems.append(f"{where}: unknown DG id {x}; expected one of {sorted(known)}")
        if a is None or b is None:
            continue
        if a == b:
            problems.append(f"{where}: a line must join two different DGs, found from = to = {a}")
            continue
        key = frozenset((a, b))
        if key in pairs:
            problems.append(
                f"{where}: duplicate line, DGs {a} and {b} are already joined by [[line]] #{pairs[key]}"
            )
        pairs.setdefault(key, k + 1)
    return problems


def _timing_problems(view: FieldView) -> list[str]:
    defaults = DesignOptions()
    t_s = view.number_or(defaults.control_period_s, "design", "control_period_s")
    t_c = view.number_or(defaults.consensus_period_s, "design", "consensus_period_s")
    if t_s is None or t_c is None:
        return []
    ratio = t_c / t_s
    if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        return [
            "design: expected consensus_period_s to be a whole multiple of control_period_s, found "
            f"{t_c} s / {t_s} s = {ratio:g}"
        ]
    return []


def _components(nodes: set[int], edges: list[tuple[int, int]]) -> list[set[int]]:
    parent = {n: n for n in nodes}

    def find(n: int) -> int:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, set[int]] = {}
    for n in nodes:
        groups.setdefault(find(n), set()).add(n)
    return sorted(groups.values(), key=min)


# Error messages ------------------------------------------------------------------------------

_RANGE_ERRORS = frozenset(
    {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number"}
)


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters: a message quotes what was found, not a file."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _where(loc: tuple[Any, ...], view: FieldView) -> str:
    """Readable location of a pydantic error, naming the DG or line concerned."""
    parts: list[str] = []
    k = 0
    while k < len(loc):
        key = loc[k]
        if key in ("dg", "line") and k + 1 < len(loc) and isinstance(loc[k + 1], int):
            parts.append(item_label(view, key, loc[k + 1]) + " ")
            k += 2
            continue
        if isinstance(key, int):
            parts.append(f"[{key}]")
        else:
            parts.append(("" if not parts or parts[-1].endswith(" ") else ".") + str(key))
        k += 1
    return "".join(parts).strip() or "file"


def _describe(err: Mapping[str, Any], view: FieldView) -> list[str]:
    """One line per problem: the item, what was expected, what was found."""
    loc = tuple(err.get("loc", ()))
    kind = err.get("type", "")
    rng = GRID_RANGES.get(range_key(loc))
    unit = f" {rng.unit}" if rng is not None and rng.unit else ""
    found = err.get("input")
    where = _where(loc, view)
    if kind == "missing":
        return [f"{where}: missing required field"]
    if kind == "extra_forbidden":
        return [f"{_where(loc[:-1], view)}: unknown key {str(loc[-1])!r}"]
    if rng is not None and kind in _RANGE_ERRORS:
        return [f"{where}: expected {rng.expected()}, found {shown(found)}{unit}"]
    if kind == "value_error":
        message = str((err.get("ctx") or {}).get("error", err.get("msg", "")))
        lines = [m for m in message.splitlines() if m.strip()]
        return [f"{where}: {m}" for m in lines] if loc else lines
    if kind.endswith("_type") or kind.endswith("_parsing") or kind == "literal_error":
        if rng is not None:
            expected = rng.expected().replace("a value", "a number", 1)
        else:
            expected = err.get("msg", "").replace("Input should be ", "").split(",")[0]
        return [f"{where}: expected {expected}, found {shown(found)} ({type(found).__name__})"]
    return [f"{where}: {err.get('msg', kind)} (found {shown(found)})"]


def _problems(exc: ValidationError, data: Mapping[str, Any], defaulted: Mapping[tuple, tuple]) -> list[str]:
    """Every field problem, then every cross-field problem among the fields that are valid."""
    errors = exc.errors(include_url=False)
    bad = {tuple(e["loc"]) for e in errors}
    view = FieldView(data, bad)
    problems: list[str] = []
    for err in errors:
        loc = tuple(err["loc"])
        if defaulted.get(loc) in bad:
            continue  # the grid-level default is bad, and said so once
        for line in _describe(err, view):
            if line not in problems:
                problems.append(line)
    if any(bad - {()}):  # a field failed, so the model's own cross-field check did not run
        problems += [p for p in consistency_problems(view) if p not in problems]
    return problems


# Reading TOML within limits -------------------------------------------------------------------

# What can open a nesting level, or hide brackets from the count: strings and comments.
_TOKEN = re.compile(r"""[\[\]{}#"']""")
_SKIP = {
    '"""': re.compile(r'"""(?:[^\\]|\\.)*?"""(?!")', re.DOTALL),
    "'''": re.compile(r"'''.*?'''(?!')", re.DOTALL),
    '"': re.compile(r'"(?:[^"\\\n]|\\.)*"'),
    "'": re.compile(r"'[^'\n]*'"),
    "#": re.compile(r"#[^\n]*"),
}


def _too_deep_at(text: str, limit: int) -> int | None:
    """The offset where ``[``/``{`` nesting (outside strings and comments) first exceeds
    ``limit``, or None. Counts without recursion, so any input is safe to scan."""
    depth = 0
    pos = 0
    while (m := _TOKEN.search(text, pos)) is not None:
        c, pos = m.group(), m.start()
        if c in "[{":
            depth += 1
            if depth > limit:
                return pos
        elif c in "]}":
            depth -= 1
        else:
            opener = text[pos : pos + 3] if text.startswith(c * 3, pos) else c
            skip = _SKIP[opener].match(text, pos)
            if skip is None:
                return None  # an unterminated string: the TOML parser reports it
            pos = skip.end()
            continue
        pos += 1
    return None


def _table_depth(data: Any) -> int:
    """How deeply tables and arrays nest in parsed TOML (dotted keys included), iteratively."""
    deepest = 0
    stack = [(data, 0)]
    while stack:
        node, depth = stack.pop()
        deepest = max(deepest, depth)
        children = node.values() if isinstance(node, Mapping) else node if isinstance(node, list) else ()
        stack.extend((child, depth + 1) for child in children if isinstance(child, Mapping | list))
    return deepest


def read_toml_text(text: str) -> dict[str, Any]:
    """Parse TOML text no larger than :data:`MAX_TOML_BYTES`, nested no deeper than
    :data:`MAX_TOML_DEPTH`.

    Raises
    ------
    ValueError
        Naming the limit exceeded, or the TOML error.
    """
    size = len(text) if len(text) > MAX_TOML_BYTES else len(text.encode("utf-8"))
    if size > MAX_TOML_BYTES:
        raise ValueError(f"too large: expected at most {MAX_TOML_BYTES} bytes, found {size} bytes")
    at = _too_deep_at(text, MAX_TOML_DEPTH)
    if at is not None:
        line = text.count("\n", 0, at) + 1
        raise ValueError(
            f"nested too deeply: expected at most {MAX_TOML_DEPTH} levels of [ ] and {{ }}, "
            f"found more at line {line}"
        )
    try:
        data = tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, and int() refusing a number of > 4300 digits
        raise ValueError(f"not valid TOML: {exc}") from exc
    depth = _table_depth(data)
    if depth > MAX_TOML_DEPTH:
        raise ValueError(
            f"nested too deeply: expected at most {MAX_TOML_DEPTH} levels of tables, found {depth}"
        )
    return data


def read_toml_file(path: str | Path) -> dict[str, Any]:
    """Read and parse a TOML file within the limits of :func:`read_toml_text`.

    Raises
    ------
    OSError
        When the file cannot be opened or read (``FileNotFoundError`` when it is missing).
    ValueError
        When it is too large, not UTF-8, nested too deeply or not TOML.
    """
    with open(path, "rb") as handle:
        raw = handle.read(MAX_TOML_BYTES + 1)
    if len(raw) > MAX_TOML_BYTES:
        raise ValueError(f"too large: expected at most {MAX_TOML_BYTES} bytes, found more")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text: {exc}") from exc
    return read_toml_text(text)


# Loading --------------------------------------------------------------------------------------


def _count_problems(data: Mapping[str, Any]) -> list[str]:
    """Lists longer than a grid can be: refused before their entries are validated one by one."""
    limits = {
        "dg": (MAX_DG_ID, f"the CAN node ids 1 … {MAX_DG_ID}"),
        "line": (MAX_LINES, "one per pair of DGs"),
    }
    problems = []
    for key, (most, why) in limits.items():
        entries = data.get(key)
        if isinstance(entries, list | tuple) and len(entries) > most:
            problems.append(f"{key}: expected at most {most} [[{key}]] tables ({why}), found {len(entries)}")
    return problems


def parse_grid(data: Mapping[str, Any], source: str = "<data>") -> Grid:
    """Validate an already-parsed description (a TOML table) into a :class:`Grid`.

    Raises
    ------
    GridConfigError
        Listing every problem found, field and cross-field.
    """
    if not isinstance(data, Mapping):
        raise GridConfigError(source, [f"expected a table at the top level, found {type(data).__name__}"])
    too_many = _count_problems(data)
    if too_many:
        raise GridConfigError(source, too_many)
    filled, defaulted = _with_dg_defaults(data)
    try:
        return Grid.model_validate(filled)
    except ValidationError as exc:
        raise GridConfigError(source, _problems(exc, filled, defaulted)) from exc


def parse_grid_text(text: str, source: str = "<text>") -> Grid:
    """Parse and validate TOML text."""
    try:
        data = read_toml_text(text)
    except ValueError as exc:
        raise GridConfigError(source, [str(exc)]) from exc
    return parse_grid(data, source)


def load_grid(path: str | Path) -> Grid:
    """Load a microgrid description file.

    Raises
    ------
    GridConfigError
        When the file is missing, unreadable, too large, not TOML or not a valid description.
    """
    p = Path(path)
    try:
        data = read_toml_file(p)
    except FileNotFoundError as exc:
        raise GridConfigError(str(p), ["file not found"]) from exc
    except OSError as exc:
        raise GridConfigError(str(p), [f"cannot read file: {exc.strerror or exc}"]) from exc
    except ValueError as exc:
        raise GridConfigError(str(p), [str(exc)]) from exc
    return parse_grid(data, str(p))


BUILTIN_DEFAULT = "paper_4dg"


def builtin_grid_names() -> list[str]:
    """Names of the grids shipped inside the package."""
    root = resources.files("dcmg.physics.grids")
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def builtin_grid(name: str = BUILTIN_DEFAULT) -> Grid:
    """A grid shipped inside the package (default: the paper's 4-DG / 4-line grid)."""
    names = builtin_grid_names()
    if name not in names:
        raise GridConfigError(f"builtin:{name}", [f"no built-in grid of that name; expected one of {names}"])
    text = resources.files("dcmg.physics.grids").joinpath(f"{name}.toml").read_text(encoding="utf-8")
    return parse_grid_text(text, f"builtin:{name}")


def resolve_grid(spec: str | Path | None) -> Grid:
    """A grid from a CLI argument: a file path, ``builtin:NAME``, or ``None`` for the default."""
    if spec is None:
        return builtin_grid()
    text = str(spec)
    if text.startswith("builtin:"):
        return builtin_grid(text.removeprefix("builtin:"))
    return load_grid(text)


def with_design(grid: Grid, **changes: Any) -> Grid:
    """The same grid with some design options changed, validated like a loaded grid (the
    new options must fit the rest, e.g. the consensus period a multiple of the control period).

    Raises
    ------
    GridConfigError
        Listing every problem of the changed description.
    """
    data = grid.model_dump(by_alias=True, exclude_none=True)
    data["design"] = {**data["design"], **changes}
    return parse_grid(data, f"{grid.name!r} with design options {', '.join(sorted(changes))}")


def grid_hash(grid: Grid) -> str:
    """SHA-256 (hex) of the grid's physical content (band, VSC limits, DGs, lines) in canonical
    JSON: identifies the plant in gain files. Names and design options are left out, so a
    redesign with other options still matches the same plant."""
    physical = grid.model_dump(mode="json", by_alias=True, include={"voltage", "vsc", "dg", "line"})
    canonical = json.dumps(physical, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def grid_to_toml(grid: Grid) -> str:
    """A description file for ``grid`` (round-trips through :func:`parse_grid_text`)."""
    import tomli_w

    data = grid.model_dump(mode="json", by_alias=True, exclude_none=True)
    return tomli_w.dumps(data)


def distance(a: DG, b: DG) -> float:
    """Euclidean distance between two DG positions (1.0 when either has none)."""
    if a.position is None or b.position is None:
        return 1.0
    return math.dist(a.position, b.position)
