"""The microgrid description: a TOML file validated into frozen, typed objects.

A description names every distributed generator (DG) with its converter filter, its local
ZIP load and its VSC command limits; every RL line with its orientation (``from`` → ``to``
defines the incidence matrix, +1 at ``from``, −1 at ``to``); the allowed voltage band; and
the design options. Units are part of every field name (``_ohm``, ``_H``, ``_F``, ``_V``,
``_A``, ``_W``, ``_s``).

Grid-level defaults (``[voltage] reference_V``, ``[vsc] min_V``/``max_V``) fill any DG that
does not set its own ``reference_V``/``vsc_min_V``/``vsc_max_V``.

Loading never stops at the first problem: :func:`load_grid` raises one
:class:`~dcmg.errors.GridConfigError` listing every problem, each naming the item, what was
expected and what was found.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dcmg.errors import GridConfigError

#: The largest DG id: node ids index per-node CAN frames (see ``dbc/``).
MAX_DG_ID = 64

_FROZEN = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class ZipLoad(BaseModel):
    """The load at one DG's point of common coupling (PCC).

    The constant-impedance part is given either as a resistance ``R_ohm`` or as a
    conductance ``Y_S`` (not both); omit both for no impedance load.
    """

    model_config = _FROZEN

    R_ohm: float | None = Field(None, gt=0, description="constant-impedance load resistance [Ω]")
    Y_S: float | None = Field(None, ge=0, description="constant-impedance load conductance [S]")
    I_A: float = Field(0.0, ge=0, description="constant-current load [A]")
    P_W: float = Field(0.0, ge=0, description="constant-power load (CPL) [W]")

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


class DG(BaseModel):
    """One distributed generator: VSC with RLC filter, its local load and limits."""

    model_config = _FROZEN

    id: int = Field(ge=1, le=MAX_DG_ID, description="node id, also the CAN node number")
    name: str = Field("", description="display name; defaults to 'DG<id>'")
    R_t_ohm: float = Field(gt=0, description="converter filter resistance R_t [Ω]")
    L_t_H: float = Field(gt=0, description="converter filter inductance L_t [H]")
    C_t_F: float = Field(gt=0, description="PCC filter capacitance C_t [F]")
    rating_W: float = Field(gt=0, description="power rating [W]; rated current is rating / nominal voltage")
    reference_V: float = Field(gt=0, description="desired PCC reference voltage [V]")
    vsc_min_V: float = Field(description="lowest VSC voltage command [V]")
    vsc_max_V: float = Field(description="highest VSC voltage command [V]")
    load: ZipLoad = Field(default_factory=ZipLoad)
    position: tuple[float, float] | None = Field(
        None, description="location used for the communication cost (unitless plane coordinates)"
    )

    @model_validator(mode="before")
    @classmethod
    def _default_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and not data.get("name") and "id" in data:
            data = {**data, "name": f"DG{data['id']}"}
        return data


class Line(BaseModel):
    """An RL line between two DGs; ``from``/``to`` fix the orientation of its current."""

    model_config = _FROZEN

    from_dg: int = Field(alias="from", description="DG id at the +1 end of the incidence matrix")
    to_dg: int = Field(alias="to", description="DG id at the −1 end of the incidence matrix")
    R_ohm: float = Field(gt=0, description="line resistance R_l [Ω]")
    L_H: float = Field(gt=0, description="line inductance L_l [H]")
    name: str = Field("", description="display name; defaults to 'DG<from>-DG<to>'")

    @model_validator(mode="before")
    @classmethod
    def _default_name(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and not data.get("name"):
            a = data.get("from", data.get("from_dg", "?"))
            b = data.get("to", data.get("to_dg", "?"))
            data = {**data, "name": f"DG{a}-DG{b}"}
        return data


class VoltageBand(BaseModel):
    """The allowed PCC voltage band, which also bounds the CPL sector."""

    model_config = _FROZEN

    reference_V: float = Field(gt=0, description="nominal (desired) reference voltage [V]")
    min_V: float = Field(gt=0, description="lowest allowed PCC voltage [V]")
    max_V: float = Field(gt=0, description="highest allowed PCC voltage [V]")


class VscDefaults(BaseModel):
    """Default VSC command limits for DGs that do not set their own."""

    model_config = _FROZEN

    min_V: float = Field(0.0, description="lowest VSC voltage command [V]")
    max_V: float = Field(60.0, description="highest VSC voltage command [V]")
    supply_V: float = Field(120.0, gt=0, description="converter DC supply voltage [V] (informative)")


class LoadEnvelope(BaseModel):
    """The loads the design must be stable for, as multiples of each DG's nominal load.

    The impedance loads may drop from nominal to ``impedance_min`` × nominal and the
    constant-power loads range over [``power_min``, ``power_max``] × nominal; the gains are
    placed for the worst corner and the sharing layer is certified over all of it."""

    model_config = _FROZEN

    impedance_min: float = Field(0.0, ge=0, le=1, description="smallest impedance load [× nominal]")
    power_min: float = Field(0.0, ge=0, le=1, description="smallest constant-power load [× nominal]")
    power_max: float = Field(2.0, ge=1, description="largest constant-power load [× nominal]")


class DesignOptions(BaseModel):
    """Options of the offline designer and the node timing."""

    model_config = _FROZEN

    p_dg: float = Field(0.1, gt=0, description="storage weight p_i of every DG in the global LMI")
    p_line: float = Field(0.01, gt=0, description="storage weight p̄_l of every line in the global LMI")
    gamma_bar: float = Field(1000.0, gt=0, description="upper bound γ̄ on γ² of the global L2 gain")
    graph: Literal["hard", "soft"] = Field(
        "soft", description="hard: links only between physical neighbours; soft: any link, costed"
    )
    cost_gamma: float = Field(1.0, ge=0, description="weight c_1 of γ² in the global objective")
    cost_distance: float = Field(1.0, ge=0, description="communication cost per unit of distance")
    physical_link_factor: float = Field(
        0.5, gt=0, description="cost factor of a link between physically adjacent DGs"
    )
    control_period_s: float = Field(1e-3, gt=0, description="local control period T_s [s]")
    consensus_period_s: float = Field(1e-2, gt=0, description="consensus broadcast period T_c [s]")
    sharing_layer: bool = Field(
        True, description="design the distributed secondary (sharing) layer and its topology"
    )
    link_cost_weight: float = Field(
        0.01,
        ge=0,
        description="weight w_c of the communication cost against the sharing H2² in the sharing layer's topology",
    )
    load_envelope: LoadEnvelope = Field(
        default_factory=LoadEnvelope, description="loads the design is placed and certified for"
    )


class Grid(BaseModel):
    """A validated microgrid description. Construct it with :func:`load_grid` or
    :func:`parse_grid`; every instance is internally consistent."""

    model_config = _FROZEN

    name: str = Field(min_length=1, description="short name of the grid")
    description: str = ""
    voltage: VoltageBand
    vsc: VscDefaults = Field(default_factory=VscDefaults)
    design: DesignOptions = Field(default_factory=DesignOptions)
    dg: tuple[DG, ...] = Field(description="the DGs, in matrix order")
    line: tuple[Line, ...] = Field(default=(), description="the lines, in matrix order")

    @model_validator(mode="before")
    @classmethod
    def _fill_dg_defaults(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        data = dict(data)
        voltage = data.get("voltage") if isinstance(data.get("voltage"), Mapping) else {}
        vsc = data.get("vsc") if isinstance(data.get("vsc"), Mapping) else {}
        defaults = {
            "reference_V": voltage.get("reference_V"),
            "vsc_min_V": vsc.get("min_V", VscDefaults().min_V),
            "vsc_max_V": vsc.get("max_V", VscDefaults().max_V),
        }
        dgs = data.get("dg")
        if isinstance(dgs, list | tuple):
            filled = []
            for entry in dgs:
                if isinstance(entry, Mapping):
                    entry = dict(entry)
                    for key, value in defaults.items():
                        if key not in entry and value is not None:
                            entry[key] = value
                filled.append(entry)
            data["dg"] = filled
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Grid:
        problems = consistency_problems(self)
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


def consistency_problems(grid: Grid) -> list[str]:
    """Every cross-field problem of a grid whose fields are individually valid."""
    problems: list[str] = []
    if not grid.dg:
        problems.append("dg: expected at least one [[dg]] table, found none")
    band = grid.voltage
    if band.min_V >= band.max_V:
        problems.append(
            f"voltage band: expected min_V < max_V, found min_V={band.min_V} V, max_V={band.max_V} V"
        )
    elif not band.min_V <= band.reference_V <= band.max_V:
        problems.append(
            f"voltage band: expected reference_V inside [{band.min_V}, {band.max_V}] V, "
            f"found {band.reference_V} V"
        )
    seen: dict[int, int] = {}
    for k, d in enumerate(grid.dg, start=1):
        where = f"[[dg]] #{k} ({d.name})"
        if d.id in seen:
            problems.append(f"{where}: id {d.id} is already used by [[dg]] #{seen[d.id]}")
        seen.setdefault(d.id, k)
        if d.vsc_min_V >= d.vsc_max_V:
            problems.append(
                f"{where}: VSC limits inverted: expected vsc_min_V < vsc_max_V, "
                f"found vsc_min_V={d.vsc_min_V} V, vsc_max_V={d.vsc_max_V} V"
            )
        elif not d.vsc_min_V < d.reference_V < d.vsc_max_V:
            problems.append(
                f"{where}: expected reference_V inside the VSC command range "
                f"({d.vsc_min_V}, {d.vsc_max_V}) V, found {d.reference_V} V"
            )
        if band.min_V < band.max_V and not band.min_V <= d.reference_V <= band.max_V:
            problems.append(
                f"{where}: expected reference_V inside the voltage band [{band.min_V}, {band.max_V}] V, "
                f"found {d.reference_V} V"
            )
    ids = set(seen)
    pairs: dict[frozenset[int], int] = {}
    for k, ln in enumerate(grid.line, start=1):
        where = f"[[line]] #{k} ({ln.from_dg}→{ln.to_dg})"
        unknown = [x for x in (ln.from_dg, ln.to_dg) if x not in ids]
        for x in unknown:
            problems.append(f"{where}: unknown DG id {x}; expected one of {sorted(ids)}")
        if ln.from_dg == ln.to_dg:
            problems.append(f"{where}: a line must join two different DGs, found from = to = {ln.from_dg}")
            continue
        key = frozenset((ln.from_dg, ln.to_dg))
        if key in pairs:
            problems.append(
                f"{where}: duplicate line, DGs {ln.from_dg} and {ln.to_dg} are already joined by "
                f"[[line]] #{pairs[key]}"
            )
        pairs.setdefault(key, k)
    if not problems and len(ids) > 1:
        islands = _components(ids, [(ln.from_dg, ln.to_dg) for ln in grid.line])
        if len(islands) > 1:
            shown = "; ".join("{" + ", ".join(map(str, sorted(c))) + "}" for c in islands)
            problems.append(
                f"physical graph: expected all DGs connected by lines, found {len(islands)} "
                f"separate parts: {shown}"
            )
    opts = grid.design
    ratio = opts.consensus_period_s / opts.control_period_s
    if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        problems.append(
            "design: expected consensus_period_s to be a whole multiple of control_period_s, found "
            f"{opts.consensus_period_s} s / {opts.control_period_s} s = {ratio:g}"
        )
    return problems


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


# Loading -------------------------------------------------------------------------------------

_UNITS = {"_ohm": "Ω", "_H": "H", "_F": "F", "_V": "V", "_A": "A", "_W": "W", "_s": "s", "_S": "S"}


def _unit_of(field: str) -> str:
    for suffix, unit in _UNITS.items():
        if field.endswith(suffix):
            return " " + unit
    return ""


def _where(loc: tuple[Any, ...], raw: Mapping[str, Any]) -> str:
    """Readable location of a pydantic error, naming the DG or line concerned."""
    out = ""
    k = 0
    while k < len(loc):
        key = loc[k]
        if key in ("dg", "line") and k + 1 < len(loc) and isinstance(loc[k + 1], int):
            idx = loc[k + 1]
            label = f"[[{key}]] #{idx + 1}"
            try:
                entry = raw[key][idx]
                if key == "dg" and isinstance(entry, Mapping) and "id" in entry:
                    label += f" (id {entry['id']})"
                if key == "line" and isinstance(entry, Mapping):
                    label += f" ({entry.get('from', '?')}→{entry.get('to', '?')})"
            except (KeyError, IndexError, TypeError):
                pass
            out += (" " if out else "") + label + " "
            k += 2
            continue
        out += ("" if not out or out.endswith(" ") else ".") + str(key)
        k += 1
    return out.strip() or "file"


def _describe(err: Mapping[str, Any], raw: Mapping[str, Any]) -> list[str]:
    loc = tuple(err.get("loc", ()))
    kind = err.get("type", "")
    field = str(loc[-1]) if loc else ""
    unit = _unit_of(field)
    found = err.get("input")
    ctx = err.get("ctx") or {}
    where = _where(loc, raw)
    if kind == "missing":
        return [f"{where}: missing required field"]
    if kind == "extra_forbidden":
        parent = _where(loc[:-1], raw)
        return [f"{parent}: unknown key {field!r}"]
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": "≥", "less_than": "<", "less_than_equal": "≤"}[kind]
        bound = next(iter(ctx.values())) if ctx else "?"
        bound = f"{bound:g}" if isinstance(bound, int | float) else bound
        return [f"{where}: expected a value {op} {bound}{unit}, found {found!r}{unit}"]
    if kind == "value_error":
        message = str(ctx.get("error", err.get("msg", "")))
        lines = [m for m in message.splitlines() if m.strip()]
        if loc:
            return [f"{where}: {m}" for m in lines]
        return lines
    if kind.endswith("_type") or kind.endswith("_parsing") or kind == "literal_error":
        expected = err.get("msg", "").replace("Input should be ", "")
        expected = expected.split(",")[0]
        return [f"{where}: expected {expected}, found {found!r} ({type(found).__name__})"]
    return [f"{where}: {err.get('msg', kind)} (found {found!r})"]


def parse_grid(data: Mapping[str, Any], source: str = "<data>") -> Grid:
    """Validate an already-parsed description (a TOML table) into a :class:`Grid`.

    Raises
    ------
    GridConfigError
        Listing every problem found.
    """
    if not isinstance(data, Mapping):
        raise GridConfigError(source, [f"expected a table at the top level, found {type(data).__name__}"])
    try:
        return Grid.model_validate(data)
    except ValidationError as exc:
        problems: list[str] = []
        for err in exc.errors(include_url=False):
            for line in _describe(err, data):
                if line not in problems:
                    problems.append(line)
        raise GridConfigError(source, problems) from exc


def parse_grid_text(text: str, source: str = "<text>") -> Grid:
    """Parse and validate TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridConfigError(source, [f"not valid TOML: {exc}"]) from exc
    return parse_grid(data, source)


def load_grid(path: str | Path) -> Grid:
    """Load a microgrid description file.

    Raises
    ------
    GridConfigError
        When the file is missing, unreadable, not TOML or not a valid description.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise GridConfigError(str(p), ["file not found"]) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise GridConfigError(str(p), [f"cannot read file: {exc}"]) from exc
    return parse_grid_text(text, str(p))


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
    """The same grid with some design options changed (validated like a loaded grid)."""
    design = DesignOptions.model_validate({**grid.design.model_dump(), **changes})
    return grid.model_copy(update={"design": design})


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
