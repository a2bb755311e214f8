"""The default design pipeline: operating point → bandwidth for the load envelope → local
designs → lines → network LMI → sharing layer.

Pure: the pipeline takes a grid and options and returns a frozen :class:`DesignResult`.
Progress is reported through an optional callback and stage times through an injected
clock, so the CLI decides what is printed and measured.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from dcmg.blas import single_blas_thread
from dcmg.contract.plausibility import COMMAND_RANGE_V, commandable_V
from dcmg.design.envelope import (
    NoStableBandwidth,
    choose_bandwidth,
    envelope_corners,
    envelope_sector,
    vertex_radii,
)
from dcmg.design.lines import LineIndices, line_indices
from dcmg.design.local import RHO_KEEP_LADDER, DGPlant, LocalDesign, LocalOptions, LocalProblems, design_local
from dcmg.design.network_lmi import GlobalDesign, GlobalOptions, NetworkData, design_global
from dcmg.design.sampled import T_S_FACTORS
from dcmg.design.secondary import ROBUST_T_S_FACTOR, SecondaryDesign, SecondaryOptions, design_secondary
from dcmg.design.sectors import cpl_sector
from dcmg.design.whole_network import STATUS as WHOLE_NETWORK
from dcmg.design.whole_network import certify_whole_network, no_layer_network, whole_network_design
from dcmg.errors import InfeasibleDesign
from dcmg.physics.grid import Grid, LoadEnvelope, distance, grid_hash
from dcmg.physics.model import GridArrays, grid_arrays
from dcmg.physics.operating_point import OperatingPoint, solve_operating_point

Progress = Callable[[str, int, int], None]
"""progress(stage, done, total)"""

METHOD = "dissipative"
MAX_SOFT_CANDIDATES = 28
NEAREST = 3


@dataclass(frozen=True)
class DesignResult:
    """Everything the designer decided, and how long each stage took."""

    method: str
    grid: Grid
    grid_hash: str
    arrays: GridArrays
    operating_point: OperatingPoint
    plants: tuple[DGPlant, ...]
    local: tuple[LocalDesign, ...]
    lines: tuple[LineIndices, ...]
    network: NetworkData
    global_design: GlobalDesign
    local_options: LocalOptions
    global_options: GlobalOptions
    secondary: SecondaryDesign | None = None
    """The distributed sharing layer (None when the grid turns it off or the back-off drops it)."""
    stage_seconds: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    """Every back-off step the designer took (:data:`BACKOFF_ORDER`): a weaker design than asked."""
    load_envelope: LoadEnvelope | None = None
    """The load envelope actually certified (None: the grid's own)."""

    @property
    def certified_envelope(self) -> LoadEnvelope:
        return self.grid.design.load_envelope if self.load_envelope is None else self.load_envelope

    @property
    def designer_model(self):
        """The designer's own model of the loop as plain matrices (:mod:`dcmg.design.designer_loop`):
        what the independent certificate compares with the code that runs."""
        from dcmg.design.designer_loop import designer_loop  # it reads DesignResult: imported late

        return designer_loop(self)

    @property
    def network_certificate(self) -> str:
        """Which certificate covers the loop without the layer: "compositional" or "whole-network"."""
        return "whole-network" if self.global_design.status == WHOLE_NETWORK else "compositional"


def local_options_for(grid: Grid, solver: str = "CLARABEL") -> LocalOptions:
    """Local-design options from the grid's design section: the voltage-loop bandwidth
    follows the control period (ω_n T_s = 0.25 rad, ω_i = ω_n / 5)."""
    wn = 0.25 / grid.design.control_period_s
    return LocalOptions(natural_frequency_per_s=wn, integral_pole_per_s=wn / 5.0, solver=solver)


def global_options_for(grid: Grid, solver: str = "CLARABEL") -> GlobalOptions:
    """Network-LMI options from the grid's design section."""
    return GlobalOptions(cost_gamma=grid.design.cost_gamma, gamma_sq_max=grid.design.gamma_bar, solver=solver)


def link_costs(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """(allowed, cost) N × N: which links the graph mode allows and what each costs."""
    N = grid.n_dg
    adjacent = np.zeros((N, N), dtype=bool)
    for ln in grid.line:
        a, b = grid.index_of(ln.from_dg), grid.index_of(ln.to_dg)
        adjacent[a, b] = adjacent[b, a] = True
    cost = np.zeros((N, N))
    for i in range(N):
        for j in range(N):
            if i != j:
                c = grid.design.cost_distance * distance(grid.dg[i], grid.dg[j])
                cost[i, j] = c * (grid.design.physical_link_factor if adjacent[i, j] else 1.0)
    allowed = adjacent.astype(float) if grid.design.graph == "hard" else 1.0 - np.eye(N)
    return allowed, cost


OBJECTIVES = {"printed": (1e-3, 1.0), "scripts": (0.1, 2.0)}
"""(α_I, exponent e) of the operating point's α_I I_s^e term: the paper as printed, or the
authors' scripts (0.1 I_s², docs/theory.md §2, E20)."""


def within_command_range(grid: Grid, arrays: GridArrays) -> tuple[GridArrays, list[str]]:
    """The arrays with each VSC's limits inside the wire's command range
    (:func:`~dcmg.contract.plausibility.commandable_V`) and a note per DG clipped: the
    node cannot command beyond the range, so the loop that runs saturates there.

    Raises
    ------
    InfeasibleDesign
        When the grid's voltage band itself lies beyond the range: no node could command it.
    """
    lo_V, hi_V = COMMAND_RANGE_V
    if grid.voltage.max_V > hi_V:
        raise InfeasibleDesign(
            f"grid {grid.name!r}: voltage band {grid.voltage.min_V:g} … {grid.voltage.max_V:g} V; expected "
            f"within the CAN command and measurement range {lo_V:g} … {hi_V:g} V of dbc/microgrid.dbc"
        )
    limits = [commandable_V(lo, hi) for lo, hi in zip(arrays.vsc_min_V, arrays.vsc_max_V, strict=True)]
    lo, hi = (np.array(v, dtype=float) for v in zip(*limits, strict=True))
    notes = [
        f"{d.name}: VSC limits {a:g} … {b:g} V designed as {c:g} … {e:g} V, the CAN command range"
        for d, a, b, c, e in zip(grid.dg, arrays.vsc_min_V, arrays.vsc_max_V, lo, hi, strict=True)
        if (a, b) != (c, e)
    ]
    return replace(arrays, vsc_min_V=lo, vsc_max_V=hi), notes


def operating_point(grid: Grid, arrays: GridArrays, names: tuple[str, ...], objective: str) -> OperatingPoint:
    """Th. "Equilibrium" with the objective named by ``objective`` (a key of :data:`OBJECTIVES`)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: expected one of {sorted(OBJECTIVES)}, found {objective!r}")
    weight, exponent = OBJECTIVES[objective]
    return solve_operating_point(
        arrays,
        grid.voltage.min_V,
        grid.voltage.max_V,
        weight_sharing=weight,
        dg_names=names,
        sharing_exponent=exponent,
    )


def dg_plants(
    grid: Grid, arrays: GridArrays, op: OperatingPoint, envelope: LoadEnvelope | None = None
) -> tuple[DGPlant, ...]:
    band = (grid.voltage.min_V, grid.voltage.max_V)
    env = grid.design.load_envelope if envelope is None else envelope
    plants = tuple(
        DGPlant(
            name=d.name,
            R_t_ohm=float(arrays.R_t_ohm[k]),
            L_t_H=float(arrays.L_t_H[k]),
            C_t_F=float(arrays.C_t_F[k]),
            Y_load_S=float(arrays.Y_load_S[k]),
            rated_current_A=float(arrays.rated_current_A[k]),
            cpl=cpl_sector(float(arrays.P_load_W[k]), float(op.V_ref_V[k]), *band),
            headroom_V=float(min(op.headroom_low_V[k], op.headroom_high_V[k])),
        )
        for k, d in enumerate(grid.dg)
    )
    bounds = (env.impedance_min, env.power_min, env.power_max)
    return tuple(
        replace(
            p,
            envelope=envelope_sector(p.cpl, p.Y_load_S, *bounds),
            envelope_corners_S=envelope_corners(p.cpl, p.Y_load_S, *bounds),
        )
        for p in plants
    )


@single_blas_thread()
def run_design(
    grid: Grid,
    *,
    local_options: LocalOptions | None = None,
    global_options: GlobalOptions | None = None,
    solver: str = "CLARABEL",
    progress: Progress | None = None,
    clock: Callable[[], float] = time.perf_counter,
    objective: str = "printed",
) -> DesignResult:
    """Design and certify (by the LMIs; the independent check is :func:`certify`).

    Raises
    ------
    InfeasibleOperatingPoint, InfeasibleDesign
        Naming the stage and the reason.
    """
    report = progress or (lambda stage, done, total: None)  # noqa: ARG005 - progress(stage, done, total)
    seconds: dict[str, float] = {}
    gopts = global_options or global_options_for(grid, solver)
    # the local LMIs certify the consensus port only when the network LMI uses the channel:
    # otherwise u_G = 0 and the DG supply has no y_s term to pay (docs/theory.md §4.3.2)
    lopts = local_options or replace(local_options_for(grid, solver), consensus_port=gopts.consensus)

    t = clock()
    arrays, range_notes = within_command_range(grid, grid_arrays(grid))
    names = tuple(d.name for d in grid.dg)
    op = operating_point(grid, arrays, names, objective)
    seconds["operating point"] = clock() - t
    report("operating point", 1, 1)

    t = clock()
    base = lopts
    local_env, plants, (local, lopts, period_notes) = locals_for_envelope(
        grid, arrays, op, base, local_options is None, report
    )
    seconds["local LMIs"] = clock() - t

    t = clock()
    lines = tuple(line_indices(ln.R_ohm, ln.L_H) for ln in grid.line)
    seconds["line indices"] = clock() - t
    report("line indices", 1, 1)

    alternative = local_options is None and not period_notes and local_env is None
    if alternative and grid.design.sharing_layer and grid.n_dg > 1:
        local, lopts, stages, period_notes = _range_or_T_s(
            grid, arrays, op, plants, lines, base, gopts, clock, report, (local, lopts), seconds
        )
    else:
        stages = network_and_layer(
            grid, arrays, op, plants, local, lines, lopts, gopts, clock, report, local_env
        )
    seconds |= stages.seconds
    notes = [*range_notes, *period_notes, *stages.notes]
    glob, secondary, envelope, plants, net = (
        stages.glob,
        stages.secondary,
        stages.envelope or local_env,
        stages.plants,
        stages.net,
    )
    return DesignResult(
        method=METHOD,
        grid=grid,
        grid_hash=grid_hash(grid),
        arrays=arrays,
        operating_point=op,
        plants=plants,
        local=tuple(local),
        lines=lines,
        network=net,
        global_design=glob,
        local_options=lopts,
        global_options=gopts,
        secondary=secondary,
        stage_seconds=seconds,
        warnings=tuple(notes),
        load_envelope=envelope,
    )


def _range_or_T_s(grid, arrays, op, plants, lines, base, gopts, clock, report, robust, seconds):
    """(local, options, stages, period notes): the layer's back-off ladder
    (:data:`LAYER_STEPS`) on the voltage loops placed stable over the T_s range and, once
    those fail as asked, on the loops placed for T_s alone, step by step: the first design
    that certifies wins, so the weaker step is never designed (measured on the generated
    8-DG grid: with the range loops 'smaller envelope', whose Z×0 window then ended 1.33 V
    off, with the T_s-only loops 'design-point periods' over the whole envelope: the
    envelope is worth more than the T_s range). At one step, the loops with the weaker
    network certificate or dead-zone sector (:attr:`LoopChoice.weakness`) come second, the range
    loops first on a tie. The same choice as designing both ladders whole and keeping the
    milder back-off, without the design the comparison would throw away."""
    ranged = loop_choice("range bandwidth", grid, arrays, robust, lines, gopts, clock, report)
    found = ladder(grid, arrays, op, plants, [ranged], LAYER_STEPS[:1], gopts, clock, report)
    choices = [ranged]
    if found is None:
        t = clock()
        plain = _T_s_only(grid, arrays, plants, base, robust[1])
        seconds["local LMIs at T_s only"] = clock() - t
        if plain is not None:
            choices.append(loop_choice("T_s only", grid, arrays, plain, lines, gopts, clock, report))
        found = ladder(grid, arrays, op, plants, choices, LAYER_STEPS, gopts, clock, report)
    if found is None:
        found = without_layer(grid, arrays, plants, choices, gopts, clock)
    chosen, stages = found
    for other in choices:
        if other is not chosen:
            seconds |= {f"{k} ({other.name}, not taken)": v for k, v in other.seconds.items()}
    if chosen is ranged:
        return chosen.local, chosen.options, stages, []
    note = (
        "voltage loops: placed for T_s only, so the sampled certificate's T_s range is narrower: "
        f"with the bandwidth stable over T_s × {T_S_FACTORS} the sharing layer did not certify up to "
        f"'{stages.backoff_step or 'as asked'}' ({'; '.join(r.split(';')[0] for r in ranged.reasons)})"
    )
    return chosen.local, chosen.options, stages, [note]


def _T_s_only(grid, arrays, plants, base: LocalOptions, ranged: LocalOptions):
    """(local designs, options) placed for T_s alone, or None: when no local design
    certifies there, or the bandwidth is the range one (the same loops)."""
    try:
        opts = choose_bandwidth(arrays, plants, base, grid.design.control_period_s)
        if _bandwidth(opts) == _bandwidth(ranged):
            return None
        return design_locals(plants, opts, lambda _done: None)
    except InfeasibleDesign:  # the range design stands as it is
        return None


def _bandwidth(options: LocalOptions) -> tuple[float, float, float]:
    return options.natural_frequency_per_s, options.damping, options.integral_pole_per_s


@dataclass(frozen=True)
class LoopChoice:
    """One set of voltage loops the sharing layer's back-off ladder is tried on, with its
    network LMI (compositional; None when it failed, for the reason ``failed``)."""

    name: str
    local: tuple[LocalDesign, ...]
    options: LocalOptions
    net: NetworkData
    glob: GlobalDesign | None
    failed: str
    seconds: dict[str, float]
    """Stage times [s] spent on these loops (filled as the ladder goes)."""
    reasons: list[str]
    """Why each step tried so far failed, in order."""
    memo: dict
    """The gain fits' sampled decays on these loops (:func:`~dcmg.design.secondary.envelope_decays_per_s`)."""

    @property
    def weakness(self) -> tuple[bool, float]:
        """What these loops give up before the layer: the whole-network certificate
        instead of the compositional one, a smaller dead-zone sector θ."""
        return self.glob is None, -self.options.saturation_theta


def loop_choice(name, grid, arrays, designed, lines, gopts, clock, report) -> LoopChoice:
    """The :class:`LoopChoice` of ``designed`` = (local designs, options), its network LMI solved."""
    local, lopts = designed
    allowed, cost = link_costs(grid)
    net = NetworkData(
        incidence=arrays.incidence, dg=tuple(local), lines=lines, allowed=allowed, link_cost=cost
    )
    t = clock()
    glob, failed = compositional(net, gopts)
    report("global LMI", 1, 1)
    return LoopChoice(name, tuple(local), lopts, net, glob, failed, {"global LMI": clock() - t}, [], {})


def ladder(grid, arrays, op, plants, choices: list[LoopChoice], steps, gopts, clock, report):
    """(choice, stages) of the first step of ``steps`` that certifies the layer, tried on
    each choice in turn (ordered by :attr:`LoopChoice.weakness` after the first step; a
    step a choice has tried already is skipped), or None."""
    for k, step in enumerate(steps):
        order = choices if k == 0 else sorted(choices, key=lambda c: c.weakness)
        for c in order:
            if len(c.reasons) > k:
                continue
            t = clock()
            try:
                sec, env, used, what = layer_at(
                    step, grid, arrays, op, plants, c.local, c.options, memo=c.memo
                )
            except InfeasibleDesign as exc:
                c.reasons.append(f"{step}: {exc}")
                continue
            finally:
                c.seconds["sharing layer"] = c.seconds.get("sharing layer", 0.0) + clock() - t
                report("sharing layer", 1, 1)
            notes = [] if step == AS_ASKED else [_backoff_note(step, c.reasons, what)]
            try:
                return c, finish(grid, arrays, c, sec, env, used, notes, step, gopts, clock)
            except InfeasibleDesign as exc:  # no whole-network certificate for these loops
                c.reasons.append(f"{step}: {exc}")
    return None


def without_layer(grid, arrays, plants, choices: list[LoopChoice], gopts, clock):
    """(choice, stages) without the sharing layer: the first choice by weakness whose
    network certifies (the range loops' reason raised when none does)."""
    note = "currents are not shared by the layer"
    failure: InfeasibleDesign | None = None
    for c in sorted(choices, key=lambda c: c.weakness):
        try:
            notes = [_backoff_note("no layer", c.reasons, note)]
            return c, finish(grid, arrays, c, None, None, plants, notes, "no layer", gopts, clock)
        except InfeasibleDesign as exc:
            failure = failure if c is not choices[0] else exc
    assert failure is not None
    raise failure


@dataclass(frozen=True)
class Stages:
    """The network LMI and the sharing layer for one set of local designs."""

    net: NetworkData
    glob: GlobalDesign
    secondary: SecondaryDesign | None
    envelope: LoadEnvelope | None
    plants: tuple[DGPlant, ...]
    notes: tuple[str, ...]
    layer_notes: tuple[str, ...]
    """The sharing layer's back-off notes (empty: certified as asked)."""
    backoff_step: str | None
    """The step of :data:`BACKOFF_ORDER` the layer backed off to (None: as asked)."""
    seconds: dict[str, float]

    @property
    def backed_off(self) -> bool:
        return self.backoff_step is not None


def network_and_layer(
    grid, arrays, op, plants, local, lines, lopts, gopts, clock, report, envelope: LoadEnvelope | None = None
) -> Stages:
    """The compositional network LMI, the sharing layer (backed off as needed) and, when the
    compositional LMI fails, the whole-network certificate, for these local designs;
    ``envelope``: the load envelope the plants carry (None: the grid's own)."""
    choice = loop_choice("designed", grid, arrays, (local, lopts), lines, gopts, clock, report)
    secondary, certified, layer_notes, step = None, None, [], None
    if grid.design.sharing_layer and grid.n_dg > 1:
        t = clock()
        secondary, certified, plants, layer_notes, step = backed_off_layer(
            grid, arrays, op, plants, choice.local, lopts, envelope
        )
        choice.seconds["sharing layer"] = clock() - t
        report("sharing layer", 1, 1)
    return finish(grid, arrays, choice, secondary, certified, plants, layer_notes, step, gopts, clock)


def finish(grid, arrays, choice: LoopChoice, secondary, envelope, plants, layer_notes, step, gopts, clock):
    """The :class:`Stages` of ``choice`` with this layer outcome (``step``: a step of
    :data:`LAYER_STEPS` or :data:`BACKOFF_ORDER`, None: as asked), the whole-network certificate solved when the
    compositional LMI failed.

    Raises
    ------
    InfeasibleDesign
        When neither network certificate holds.
    """
    step = None if step == AS_ASKED else step
    glob, notes, seconds = choice.glob, [], dict(choice.seconds)
    if glob is None:
        t = clock()
        glob, note = whole_network(
            grid, arrays, plants, choice.local, secondary, gopts, choice.options, choice.failed
        )
        notes.append(note)
        seconds["whole-network certificate"] = clock() - t
    return Stages(
        choice.net,
        glob,
        secondary,
        envelope,
        plants,
        (*notes, *layer_notes),
        tuple(layer_notes),
        step,
        seconds,
    )


def compositional(net: NetworkData, gopts: GlobalOptions) -> tuple[GlobalDesign | None, str]:
    """(the compositional network LMI's design, "") or (None, why it failed)."""
    try:
        return design_global(net, gopts), ""
    except InfeasibleDesign as exc:
        return None, str(exc)


def whole_network(
    grid, arrays, plants, local, secondary, gopts: GlobalOptions, lopts: LocalOptions, failed: str
):
    """(GlobalDesign, warning) when the compositional LMI failed: the sharing layer's
    certificate (one storage over the whole loop that runs), or without the layer the
    whole-network certificate of the local loops at the nominal loads
    (:mod:`dcmg.design.whole_network`).

    Raises
    ------
    InfeasibleDesign
        When neither certifies the loop, with both reasons.
    """
    if secondary is not None:
        cert, which = secondary, "the sharing layer's whole-loop certificate"
    else:
        nominal = tuple(replace(p, envelope=None) for p in plants)
        model = no_layer_network(
            nominal, local, arrays.incidence, arrays.R_line_ohm, arrays.L_line_H, gopts.weight_voltage
        )
        try:
            cert = certify_whole_network(model, lopts.saturation_theta)
        except InfeasibleDesign as exc:
            raise InfeasibleDesign(f"{failed}; fall-back: {exc}") from exc
        which = "the whole-network certificate of the local loops"
    note = (
        f"network: the compositional network LMI has no solution ({failed}); the loop is certified by {which} "
        f"instead (one storage over all states, γ = {cert.gamma:.4g}, θ = {cert.theta:g}); it does not compose: "
        "a change to any DG or line needs a new design"
    )
    return whole_network_design(cert, grid.n_dg, len(grid.line)), note


BACKOFF_ORDER = ("design-point periods", "smaller envelope", "slower layer", "no layer")
"""What the designer gives up, in this order, when the sharing layer cannot be certified."""
AS_ASKED = "as asked"
LAYER_STEPS = (AS_ASKED, *BACKOFF_ORDER[:-1])
"""The sharing-layer designs tried, in order (:func:`layer_at`); then no layer."""
ENVELOPE_SHRINK = 0.5
"""Each envelope back-off halves the envelope's distance from the nominal loads."""
SLOWER_SCALES = tuple(2.0**k for k in range(-10, -3))
"""Gain scales s = k_P / k_ref of the slower layer (the default search starts at 2⁻⁶)."""


def narrowed(env: LoadEnvelope, share: float) -> LoadEnvelope:
    """The envelope with its distance from the nominal loads (1, 1, 1) scaled by ``share``."""
    return LoadEnvelope(
        impedance_min=1.0 - share * (1.0 - env.impedance_min),
        power_min=1.0 - share * (1.0 - env.power_min),
        power_max=1.0 + share * (env.power_max - 1.0),
    )


def backed_off_layer(
    grid, arrays, op, plants, local, lopts: LocalOptions, envelope: LoadEnvelope | None = None
):
    """(secondary or None, certified envelope or None, plants, warnings, step or None): the
    sharing layer as asked, else the first step of :data:`BACKOFF_ORDER` that certifies, each
    one named. ``envelope``: the one the plants carry (None: the grid's own), which the
    smaller-envelope step narrows. The local gains stay those placed for it."""
    reasons: list[str] = []
    memo: dict = {}  # the gain fits' decays on these loops, shared by the steps
    for step in LAYER_STEPS:
        try:
            sec, env, used, what = layer_at(step, grid, arrays, op, plants, local, lopts, envelope, memo)
        except InfeasibleDesign as exc:
            reasons.append(f"{step}: {exc}")
            continue
        if step == AS_ASKED:
            return sec, None, plants, [], None
        return sec, env, used, [_backoff_note(step, reasons, what)], step
    return (
        None,
        None,
        plants,
        [_backoff_note("no layer", reasons, "currents are not shared by the layer")],
        "no layer",
    )


def layer_at(step: str, grid, arrays, op, plants, local, lopts: LocalOptions, envelope=None, memo=None):
    """(secondary, certified envelope or None, plants, what it gave up) at one step of
    :data:`LAYER_STEPS`.

    Raises
    ------
    InfeasibleDesign
        When the layer does not certify at that step.
    """
    theta = lopts.saturation_theta
    if step == AS_ASKED:
        _require_stable_voltage_loops(grid, arrays, plants, local)
        return sharing_layer(grid, arrays, plants, local, theta, memo=memo), None, plants, ""
    if step == "design-point periods":
        what = "gains fitted at the designed T_s and T_c only, not over the sampled certificate's range"
        return sharing_layer(grid, arrays, plants, local, theta, robust=False, memo=memo), None, plants, what
    if step == "smaller envelope":
        env = narrowed(envelope or grid.design.load_envelope, ENVELOPE_SHRINK)
        small = dg_plants(grid, arrays, op, env)
        try:
            sec = sharing_layer(grid, arrays, small, local, theta, robust=False, memo=memo)
        except InfeasibleDesign as exc:
            raise InfeasibleDesign(f"({env}) {exc}") from exc
        return sec, env, small, f"certified envelope {env}"
    if step != "slower layer":
        raise ValueError(f"layer_at: expected a step of {LAYER_STEPS}, found {step!r}")
    sec = sharing_layer(grid, arrays, plants, local, theta, scales=SLOWER_SCALES, robust=False, memo=memo)
    return sec, None, plants, f"k_P = {sec.gains.k_P_V_per_pu:.3g} V/pu"


def _require_stable_voltage_loops(grid, arrays, plants, local) -> None:
    """Raise InfeasibleDesign when the voltage loops alone (no layer) are unstable at an
    end of the load envelope at T_s × :data:`~dcmg.design.secondary.ROBUST_T_S_FACTOR`,
    where the layer as asked must be stable: the consensus snapshot, held a whole
    consensus period, does not stabilise a mode of the control period, and the gain fit
    would search every gain to find so (64-DG grid, voltage loops placed for T_s only)."""
    T_s = grid.design.control_period_s * ROBUST_T_S_FACTOR
    radii = vertex_radii(arrays, plants, np.vstack([d.K for d in local]), T_s)
    if np.any(radii >= 1.0):
        raise InfeasibleDesign(
            f"secondary layer: the voltage loops alone are unstable at T_s = {T_s:g} s (sampled spectral "
            f"radius {radii[0]:.5f} light, {radii[1]:.5f} heavy loads, {np.max(radii):.5f} at worst, expected "
            "< 1), where the gains "
            "as asked must hold the loop stable"
        )


def _backoff_note(step: str, reasons: list[str], what: str) -> str:
    return f"sharing layer backed off to '{step}' ({what}); the stronger designs failed: " + "; ".join(
        reasons
    )


LOCAL_THETA_LADDER = (0.5, 0.3)
"""Regional dead-zone sectors tried, in order, after the configured one when a DG's local
LMI has no anti-windup gain for it: a smaller θ certifies a smaller command region
(headroom / (1 − θ)), measured necessary at a 0.1 ms control period (ω_n = 2.5 krad/s)."""


LOCAL_ENVELOPE_SHARES = (0.5, 0.25, 0.125)
"""The envelope's distance from the nominal loads, tried in order when no voltage-loop
bandwidth keeps the sampled loop stable over the grid's own envelope (the first back-off)."""


def locals_for_envelope(grid, arrays, op, lopts: LocalOptions, choose: bool, report):
    """(certified envelope or None, plants, (local designs, options, warnings)): the local
    stage over the grid's load envelope; when no voltage-loop bandwidth keeps the sampled
    loop stable over it (:class:`~dcmg.design.envelope.NoStableBandwidth`), over the first
    of :data:`LOCAL_ENVELOPE_SHARES` of it that allows one, with a warning naming both.

    Raises
    ------
    InfeasibleDesign
        When even the smallest envelope has no stable bandwidth, with every reason.
    """
    T_s, reasons = grid.design.control_period_s, []
    for share in (1.0, *LOCAL_ENVELOPE_SHARES):
        env = None if share == 1.0 else narrowed(grid.design.load_envelope, share)
        plants = dg_plants(grid, arrays, op, env)
        try:
            local, options, notes = locals_for_range(arrays, plants, lopts, T_s, choose, report)
        except NoStableBandwidth as exc:
            reasons.append(f"{env or grid.design.load_envelope}: {str(exc).splitlines()[0]}")
            continue
        if env is not None:
            notes = [
                f"load envelope: no voltage-loop bandwidth keeps the sampled loop at T_s = {T_s:g} s stable "
                f"over the grid's envelope ({reasons[0]}); certified over the smaller envelope {env} "
                "instead: loads outside it are not covered",
                *notes,
            ]
        return env, plants, (local, options, notes)
    raise InfeasibleDesign(
        "local gains: no voltage-loop bandwidth keeps the sampled loop stable even over the smallest "
        "envelope tried:\n  " + "\n  ".join(reasons)
    )


def locals_for_range(arrays, plants, lopts: LocalOptions, T_s: float, choose: bool, report):
    """(local designs, options, warnings): with ``choose``, the voltage-loop bandwidth is
    first chosen stable over the control periods T_s × :data:`T_S_FACTORS` (the sampled
    certificate's range); when no local design certifies with it (a slower loop needs a
    stronger anti-windup, measured on the generated 8-DG grid), at T_s alone, with a warning."""
    progress = lambda done: report("local LMIs", done, len(plants))  # noqa: E731 - one-line adapter
    if not choose:
        return (*design_locals(plants, lopts, progress), [])
    try:
        robust = choose_bandwidth(arrays, plants, lopts, T_s, T_S_FACTORS)
        report("load envelope", 1, 1)
        return (*design_locals(plants, robust, progress), [])
    except InfeasibleDesign as exc:
        reason = str(exc).splitlines()[0]
    plain = choose_bandwidth(arrays, plants, lopts, T_s)
    report("load envelope", 1, 1)
    note = (
        f"voltage loops: no bandwidth stable over T_s × {T_S_FACTORS} certifies locally ({reason}); "
        f"placed for T_s = {T_s:g} s only, so the sampled certificate's T_s range is narrower"
    )
    return (*design_locals(plants, plain, progress), [note])


def design_locals(
    plants: tuple[DGPlant, ...], options: LocalOptions, progress: Callable[[int], None]
) -> tuple[list[LocalDesign], LocalOptions]:
    """Every DG's local design at one dead-zone sector θ: the largest of the configured one
    and :data:`LOCAL_THETA_LADDER` below it at which every DG keeps ρ_V at its full share
    (``rho_keep`` of its unsaturated best), else the first θ at which every DG certifies with
    a smaller share of :data:`~dcmg.design.local.RHO_KEEP_LADDER`.

    ρ_V before θ: the network LMI needs the line-port index (its γ grows like 1/ρ_V), and with
    the supply s_V alone (no consensus credit, docs/theory.md §4.3.2) a large θ costs ρ_V: on
    the tucci6 grid θ = 0.75 keeps at most a quarter of it, and the network LMI then has no
    solution, while θ = 0.5 keeps half.

    Raises
    ------
    InfeasibleDesign
        From the smallest θ tried, naming the DG that fails.
    """
    ladder = (options.saturation_theta, *(t for t in LOCAL_THETA_LADDER if t < options.saturation_theta))
    first, rest = RHO_KEEP_LADDER[:1], RHO_KEEP_LADDER[1:]
    problems = LocalProblems()  # compiled once for every DG and θ
    held: dict[float, list[LocalDesign]] = {}
    for theta in ladder:  # the full share of ρ_V on every DG
        opts = replace(options, saturation_theta=theta)
        held[theta] = []
        try:
            for plant in plants:
                held[theta].append(design_local(plant, opts, first, problems))
                progress(len(held[theta]))
        except InfeasibleDesign:
            continue
        return held[theta], opts
    failure: InfeasibleDesign | None = None
    for theta in ladder:  # smaller shares; the DGs that held the full share keep their design
        opts = replace(options, saturation_theta=theta)
        local = list(held[theta])
        try:
            for k, plant in enumerate(plants[len(local) :]):
                local.append(design_local(plant, opts, rest if k == 0 else RHO_KEEP_LADDER, problems))
                progress(len(local))
        except InfeasibleDesign as exc:
            failure = exc
            continue
        return local, opts
    assert failure is not None
    raise failure


def sharing_layer(
    grid: Grid,
    arrays: GridArrays,
    plants: tuple[DGPlant, ...],
    local: tuple[LocalDesign, ...],
    theta: float,
    cost_weight: float | None = None,
    scales: tuple[float, ...] | None = None,
    robust: bool = True,
    memo: dict | None = None,
) -> SecondaryDesign:
    """Gains, links and certificate of the secondary layer over the links the graph mode allows.

    The greedy topology search costs (links added) × (candidates) H2 evaluations: beyond
    ``MAX_SOFT_CANDIDATES`` candidate links (soft graphs of more than 8 DGs) the candidates
    are the physical neighbours and each DG's ``NEAREST`` cheapest links."""
    allowed, cost = link_costs(grid)
    N = grid.n_dg
    candidates = tuple((i, j) for i in range(N) for j in range(i + 1, N) if allowed[i, j])
    if len(candidates) > MAX_SOFT_CANDIDATES:
        keep = {tuple(sorted((grid.index_of(ln.from_dg), grid.index_of(ln.to_dg)))) for ln in grid.line}
        for i in range(N):
            order = [j for j in np.argsort(cost[i], kind="stable") if j != i][:NEAREST]
            keep |= {(min(i, int(j)), max(i, int(j))) for j in order}
        candidates = tuple(c for c in candidates if c in keep)
    options = SecondaryOptions(
        control_period_s=grid.design.control_period_s,
        consensus_period_s=grid.design.consensus_period_s,
        theta=theta,
        cost_gamma=grid.design.cost_gamma,
        cost_weight=grid.design.link_cost_weight if cost_weight is None else cost_weight,
    )
    options = replace(options, robust=robust)
    if scales is not None:
        options = replace(options, search=replace(options.search, scales=scales))
    return design_secondary(
        plants,
        local,
        arrays.incidence,
        arrays.R_line_ohm,
        arrays.L_line_H,
        candidates,
        cost,
        options,
        memo,
    )
