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
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dcmg.errors import ScenarioError
from dcmg.physics.grid import Grid

_FROZEN = ConfigDict(frozen=True, extra="forbid")


class Scales(BaseModel):
    model_config = _FROZEN
    Z: float = Field(1.0, ge=0, description="scale of the constant-impedance loads")
    I: float = Field(1.0, ge=0, description="scale of the constant-current loads")
    P: float = Field(1.0, ge=0, description="scale of the constant-power loads")


class Event(BaseModel):
    model_config = _FROZEN
    t_s: float = Field(ge=0, description="event time [s]")
    dgs: Literal["all"] | tuple[int, ...] = "all"
    Z: float | None = Field(None, ge=0)
    I: float | None = Field(None, ge=0)
    P: float | None = Field(None, ge=0)
    converter: Literal["trip", "restart"] | None = None
    line: int | None = Field(None, ge=1)
    line_action: Literal["trip", "restore"] | None = None
    disturbance_A: float | None = None
    disturbance_s: float | None = Field(None, gt=0)


class Scenario(BaseModel):
    model_config = _FROZEN
    name: str
    description: str = ""
    duration_s: float = Field(gt=0)
    initial: Scales = Field(default_factory=Scales)
    event: tuple[Event, ...] = ()

    def truncated(self, duration_s: float) -> Scenario:
        """The first ``duration_s`` seconds of the scenario (later events dropped)."""
        return self.model_copy(
            update={"duration_s": duration_s, "event": tuple(e for e in self.event if e.t_s <= duration_s)}
        )


def parse_scenario(data: dict, source: str = "<data>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = ".".join(str(x) for x in err["loc"])
            problems.append(f"{loc}: {err['msg']} (found {err.get('input')!r})")
        raise ScenarioError(f"invalid scenario {source}:\n  - " + "\n  - ".join(problems)) from exc


def load_scenario(spec: str | Path) -> Scenario:
    """A scenario from a file path or ``builtin:NAME``."""
    text_spec = str(spec)
    if text_spec.startswith("builtin:"):
        name = text_spec.removeprefix("builtin:")
        root = resources.files("dcmg.physics.scenarios")
        names = sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))
        if name not in names:
            raise ScenarioError(f"no built-in scenario {name!r}; expected one of {names}")
        return parse_scenario(
            tomllib.loads(root.joinpath(f"{name}.toml").read_text(encoding="utf-8")), text_spec
        )
    path = Path(text_spec)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ScenarioError(f"scenario {path}: file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {path}: not valid TOML: {exc}") from exc
    return parse_scenario(data, str(path))


def check_against(scenario: Scenario, grid: Grid) -> None:
    """Refuse events that name unknown DGs or lines or fall outside the run."""
    ids = set(grid.dg_ids)
    problems = []
    for k, ev in enumerate(scenario.event, start=1):
        where = f"event #{k} (t = {ev.t_s:g} s)"
        if ev.t_s > scenario.duration_s:
            problems.append(
                f"{where}: expected t_s ≤ duration_s = {scenario.duration_s:g} s, found {ev.t_s:g} s"
            )
        if ev.dgs != "all":
            for d in ev.dgs:
                if d not in ids:
                    problems.append(f"{where}: unknown DG id {d}; expected one of {sorted(ids)}")
        if ev.line is not None and ev.line > grid.n_line:
            problems.append(f"{where}: unknown line {ev.line}; the grid has lines 1 … {grid.n_line}")
        if (ev.line is None) != (ev.line_action is None):
            problems.append(f"{where}: 'line' and 'line_action' go together")
        if (ev.disturbance_A is None) != (ev.disturbance_s is None):
            problems.append(f"{where}: 'disturbance_A' and 'disturbance_s' go together")
    if problems:
        raise ScenarioError(
            f"scenario {scenario.name!r} does not fit grid {grid.name!r}:\n  - " + "\n  - ".join(problems)
        )
