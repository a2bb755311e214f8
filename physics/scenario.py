"""Scenario files (TOML): timed load, converter, line and disturbance events.

Load components are given as *scale factors* of the grid's nominal ZIP loads, so one
scenario fits every grid:

    name = "paper_10s"
    duration_s = 10.0
    [initial]                 # scale factors at t = 0 (default 1)
    I = 0.0
    P = 0.0
    [[event]]
    t_s = 1.0
    dgs = "all"               # or a list of DG ids
    I = 1.0                   # constant-current loads switched in
    [[event]]
    t_s = 2.0
    dgs = [2]
    converter = "trip"        # or "restart"
    [[event]]
    t_s = 3.0
    line = 4                  # 1-based line number
    line_action = "trip"      # or "restore"
    [[event]]
    t_s = 6.0
    dgs = [1]
    disturbance_A = 2.0       # extra current drawn at the PCC …
    disturbance_s = 0.2       # … for this long
    [[event]]                 # fault injection over CAN (dcmg up), see FAULTS
    t_s = 0.5
    fault = "drop"            # drop | delay | duplicate | corrupt: frames of `message` …
    message = "DG*_Consensus" # … (a DBC name, * and ? as wildcards) …
    probability = 0.05        # … each with this probability …
    fault_s = 1.0             # … for this long (simulated s); delay_s for "delay"
    [[event]]
    t_s = 1.0
    fault = "kill"            # kill | stop | restart a process: node(s) `dgs`, or
    dgs = [2]                 # process = "plant"; "stop" lasts stop_wall_s (wall clock)

Every number must be finite and inside the range :data:`SCENARIO_RANGES` states for it; the
file is read within the size and nesting limits of the grid files. A scenario with several
problems reports them all at once, those between its fields included; given the grid it
runs on, also those against the grid.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from dcmg.errors import ScenarioError
from dcmg.physics.grid import (
    MAX_DG_ID,
    MAX_LINES,
    MAX_NAME_CHARS,
    FieldView,
    Grid,
    Range,
    Record,
    range_key,
    read_toml_file,
    read_toml_text,
    shown,
)

#: The longest scenario [s]: the one-hour soak.
MAX_DURATION_S = 3600.0
#: The most events a scenario may hold.
MAX_EVENTS = 10_000

_TIME = Range(0.0, MAX_DURATION_S, "s")
_SPAN = Range(0.0, MAX_DURATION_S, "s", low_open=True)
_SCALE = Range(0.0, 100.0, "× nominal")
_DG_ID = Range(1, MAX_DG_ID, integer=True)

#: Fault kinds on the bus (applied by the loopback hub or sent by an injector) and on the
#: run's processes (executed by the launcher). Only ``dcmg up`` executes them; the
#: reference simulation and the plant physics treat them as events without effect.
BUS_FAULTS = ("drop", "delay", "duplicate", "corrupt", "babble", "replay")
PROCESS_FAULTS = ("kill", "stop", "restart")
#: What each fault kind needs besides ``t_s`` (and ``dgs`` or ``process`` for processes).
FAULT_NEEDS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "drop": ("message", "probability", "fault_s"),
        "delay": ("message", "delay_s", "fault_s"),
        "duplicate": ("message", "probability", "fault_s"),
        "corrupt": ("message", "probability", "fault_s"),
        "babble": ("message", "frames"),
        "replay": ("message", "frames"),
        "kill": (),
        "stop": ("stop_wall_s",),
        "restart": (),
    }
)

#: Every number of a scenario file and the values it may take, by location (list indices
#: left out: ``event.P`` is the constant-power scale of any event).
SCENARIO_RANGES: Mapping[str, Range] = MappingProxyType(
    {
        "duration_s": _SPAN,
        "initial.Z": _SCALE,
        "initial.I": _SCALE,
        "initial.P": _SCALE,
        "event.t_s": _TIME,
        "event.dgs": _DG_ID,
        "event.Z": _SCALE,
        "event.I": _SCALE,
        "event.P": _SCALE,
        "event.line": Range(1, MAX_LINES, integer=True),
        "event.disturbance_A": Range(-1e5, 1e5, "A"),
        "event.disturbance_s": _SPAN,
        "event.probability": Range(0.0, 1.0),
        "event.fault_s": _SPAN,
        "event.delay_s": Range(0.0, 10.0, "s", low_open=True),
        "event.stop_wall_s": Range(0.0, 600.0, "s", low_open=True),
        "event.frames": Range(1, 1_000_000, integer=True),
        "event.seed": Range(0, 2**32 - 1, integer=True),
    }
)


def _q(key: str, default: Any, description: str) -> Any:
    return SCENARIO_RANGES[key].field(default, description)


class Scales(Record):
    """Scale factors of the grid's nominal ZIP loads."""

    Z: float = _q("initial.Z", 1.0, "scale of the constant-impedance loads")
    I: float = _q("initial.I", 1.0, "scale of the constant-current loads")
    P: float = _q("initial.P", 1.0, "scale of the constant-power loads")


class Event(Record):
    """One timed change: load scales, a converter, a line or a current disturbance."""

    t_s: float = _q("event.t_s", ..., "event time [s]")
    dgs: Literal["all"] | tuple[int, ...] = "all"
    Z: float | None = _q("event.Z", None, "new scale of the constant-impedance loads")
    I: float | None = _q("event.I", None, "new scale of the constant-current loads")
    P: float | None = _q("event.P", None, "new scale of the constant-power loads")
    converter: Literal["trip", "restart"] | None = None
    line: int | None = _q("event.line", None, "1-based line number")
    line_action: Literal["trip", "restore"] | None = None
    disturbance_A: float | None = _q("event.disturbance_A", None, "extra current drawn at the PCC [A]")
    disturbance_s: float | None = _q("event.disturbance_s", None, "how long the disturbance lasts [s]")
    fault: (
        Literal["drop", "delay", "duplicate", "corrupt", "babble", "replay", "kill", "stop", "restart"] | None
    ) = None
    message: str | None = Field(None, min_length=1, max_length=MAX_NAME_CHARS, pattern=r"^[A-Za-z0-9_*?]+$")
    """The DBC message(s) a bus fault acts on: a name, ``*`` and ``?`` as wildcards."""
    probability: float | None = _q("event.probability", None, "share of the frames a fault acts on")
    fault_s: float | None = _q("event.fault_s", None, "how long a bus fault lasts [s, simulated]")
    delay_s: float | None = _q("event.delay_s", None, "how long delayed frames are held [s, simulated]")
    stop_wall_s: float | None = _q(
        "event.stop_wall_s", None, "how long a stopped process stays stopped [wall s]"
    )
    frames: int | None = _q("event.frames", None, "frames a babbling or replaying sender puts out")
    process: Literal["node", "plant"] | None = None
    """Which process a process fault hits: the nodes ``dgs`` (default) or the plant."""
    seed: int = _q("event.seed", 0, "seed of the fault's random choices")

    @field_validator("dgs", mode="before")
    @classmethod
    def _dg_ids(cls, value: Any) -> Any:
        if (isinstance(value, str) and value == "all") or (
            isinstance(value, list | tuple) and value and all(_DG_ID.contains(v) for v in value)
        ):
            return tuple(value) if isinstance(value, list) else value
        raise ValueError(
            f'expected "all" or a non-empty list of DG ids, each {_DG_ID.expected()}, found {shown(value)}'
        )


class Scenario(Record):
    """A validated scenario: a duration, the initial load scales and timed events."""

    name: str = Field(min_length=1, max_length=MAX_NAME_CHARS)
    description: str = Field("", max_length=10 * MAX_NAME_CHARS)
    duration_s: float = _q("duration_s", ..., "length of the run [s]")
    initial: Scales = Field(default_factory=Scales)
    event: tuple[Event, ...] = Field((), max_length=MAX_EVENTS)

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        problems = pairing_problems(FieldView(self.model_dump()))
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def truncated(self, duration_s: float) -> Scenario:
        """The first ``duration_s`` seconds of the scenario (later events dropped)."""
        return self.model_copy(
            update={"duration_s": duration_s, "event": tuple(e for e in self.event if e.t_s <= duration_s)}
        )


# Cross-field checks ---------------------------------------------------------------------------

_PAIRS = (("line", "line_action"), ("disturbance_A", "disturbance_s"))


def _event_label(view: FieldView, k: int) -> str:
    t = view.number("event", k, "t_s")
    return f"event #{k + 1}" + (f" (t = {t:g} s)" if t is not None else "")


_FAULT_KEYS = ("message", "probability", "fault_s", "delay_s", "stop_wall_s", "frames", "process")


def fault_problems(view: FieldView, k: int, entry: Mapping[str, Any]) -> list[str]:
    """A fault event's keys: those its kind needs present, the fault keys it does not use absent."""
    where = _event_label(view, k)
    kind = entry.get("fault")
    if kind not in FAULT_NEEDS:
        used = [key for key in _FAULT_KEYS if entry.get(key) is not None]
        return [f"{where}: '{key}' belongs to a fault event; expected 'fault' with it" for key in used]
    needs = FAULT_NEEDS[kind]
    allowed = set(needs) | ({"process"} if kind in PROCESS_FAULTS else set())
    problems = [
        f"{where}: fault {kind!r} expects '{key}', found none" for key in needs if entry.get(key) is None
    ]
    problems += [
        f"{where}: fault {kind!r} does not use '{key}'"
        for key in _FAULT_KEYS
        if entry.get(key) is not None and key not in allowed
    ]
    if kind in PROCESS_FAULTS and entry.get("process") == "plant" and entry.get("dgs", "all") != "all":
        problems.append(f"{where}: fault {kind!r} on the plant takes no 'dgs'")
    if kind == "restart" and entry.get("process") == "plant":
        problems.append(f"{where}: fault 'restart' acts on nodes only, found process = 'plant'")
    return problems


def pairing_problems(view: FieldView) -> list[str]:
    """Keys of an event that only make sense together (``line`` and ``line_action``, a
    fault and what its kind needs, …)."""
    problems = []
    for k in range(view.count("event")):
        entry = view.value("event", k)
        if not isinstance(entry, Mapping):
            continue
        problems += fault_problems(view, k, entry)
        for a, b in _PAIRS:
            given = [key for key in (a, b) if entry.get(key) is not None]
            if len(given) == 1:
                problems.append(
                    f"{_event_label(view, k)}: expected '{a}' and '{b}' together, found only '{given[0]}'"
                )
    return problems


def fit_problems(view: FieldView, grid: Grid) -> list[str]:
    """Where a scenario does not fit ``grid``: unknown DGs or lines, events after its end,
    a run shorter than one control period."""
    problems = []
    duration = view.number("duration_s")
    period = grid.design.control_period_s
    if duration is not None and duration < period:
        problems.append(
            f"duration_s: expected at least the grid's control period {period:g} s, found {duration:g} s"
        )
    ids = set(grid.dg_ids)
    for k in range(view.count("event")):
        where = _event_label(view, k)
        t = view.number("event", k, "t_s")
        if t is not None and duration is not None and t > duration:
            problems.append(f"{where}: expected t_s ≤ duration_s = {duration:g} s, found {t:g} s")
        dgs = view.value("event", k, "dgs")
        if isinstance(dgs, list | tuple):
            problems += [
                f"{where}: unknown DG id {d}; expected one of {sorted(ids)}"
                for d in dgs
                if isinstance(d, int) and d not in ids
            ]
        line = view.integer("event", k, "line")
        if line is not None and line > grid.n_line:
            problems.append(f"{where}: unknown line {line}; the grid has lines 1 … {grid.n_line}")
    return problems


# Parsing and loading -------------------------------------------------------------------------

_RANGE_ERRORS = frozenset(
    {
        "greater_than",
        "greater_than_equal",
        "less_than",
        "less_than_equal",
        "finite_number",
        "float_type",
        "int_type",
    }
)


def _describe(err: Mapping[str, Any]) -> list[str]:
    """One line per problem: where (dotted), what was expected, what was found."""
    loc = tuple(err.get("loc", ()))
    where = ".".join(str(x) for x in loc)
    kind = err.get("type", "")
    if kind == "missing":
        return [f"{where}: missing required field"]
    if kind == "extra_forbidden":
        return [f"{'.'.join(str(x) for x in loc[:-1]) or 'file'}: unknown key {str(loc[-1])!r}"]
    if kind == "value_error":
        lines = str((err.get("ctx") or {}).get("error", err.get("msg", ""))).splitlines()
        return [f"{where}: {m}" if where else m for m in lines if m.strip()]
    text = f"{where}: {err.get('msg', kind)} (found {shown(err.get('input'))})"
    rng = SCENARIO_RANGES.get(range_key(loc))
    if rng is not None and kind in _RANGE_ERRORS:
        text += f"; expected {rng.expected()}"
    return [text]


def parse_scenario(data: Mapping[str, Any], source: str = "<data>", grid: Grid | None = None) -> Scenario:
    """Validate an already-parsed scenario (a TOML table); with ``grid``, also check that it
    fits that grid (:func:`check_against`).

    Raises
    ------
    ScenarioError
        Listing every problem found: field, cross-field and, with ``grid``, against the grid.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(f"invalid scenario {source}: expected a table, found {type(data).__name__}")
    events = data.get("event")
    if isinstance(events, list) and len(events) > MAX_EVENTS:
        raise ScenarioError(
            f"invalid scenario {source}: event: expected at most {MAX_EVENTS} events, found {len(events)}"
        )
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        bad = {tuple(e["loc"]) for e in errors}
        problems = [line for e in errors for line in _describe(e)]
        view = FieldView(data, bad)
        if any(bad - {()}):  # a field failed, so the model's own cross-field check did not run
            problems += pairing_problems(view)
        problems += fit_problems(view, grid) if grid is not None else []
        raise ScenarioError(_listing(f"invalid scenario {source}", problems)) from exc
    if grid is not None:
        check_against(scenario, grid)
    return scenario


def _listing(head: str, problems: list[str]) -> str:
    unique = list(dict.fromkeys(problems))
    return f"{head}:\n  - " + "\n  - ".join(unique)


def load_scenario(spec: str | Path, grid: Grid | None = None) -> Scenario:
    """A scenario from a file path or ``builtin:NAME``; with ``grid``, checked against it."""
    text_spec = str(spec)
    if text_spec.startswith("builtin:"):
        name = text_spec.removeprefix("builtin:")
        root = resources.files("dcmg.physics.scenarios")
        names = sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))
        if name not in names:
            raise ScenarioError(f"no built-in scenario {name!r}; expected one of {names}")
        data = read_toml_text(root.joinpath(f"{name}.toml").read_text(encoding="utf-8"))
        return parse_scenario(data, text_spec, grid)
    path = Path(text_spec)
    try:
        data = read_toml_file(path)
    except FileNotFoundError as exc:
        raise ScenarioError(f"scenario {path}: file not found") from exc
    except OSError as exc:
        raise ScenarioError(f"scenario {path}: cannot read file: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise ScenarioError(f"scenario {path}: {exc}") from exc
    return parse_scenario(data, str(path), grid)


def check_against(scenario: Scenario, grid: Grid) -> None:
    """Refuse events that name unknown DGs or lines or fall outside the run.

    Raises
    ------
    ScenarioError
        Listing every way the scenario does not fit ``grid``.
    """
    problems = fit_problems(FieldView(scenario.model_dump()), grid)
    if problems:
        raise ScenarioError(_listing(f"scenario {scenario.name!r} does not fit grid {grid.name!r}", problems))
