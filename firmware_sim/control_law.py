"""The DG control law: local PI with current damping and anti-windup, plus consensus.

Pure and I/O-free, in the style of an interrupt-context control law: one call per control
tick with the sampled PCC voltage and converter current and the neighbours' per-unit
currents, returning the VSC command and the next state. The reference simulation and the
node firmware both call :func:`step`, so there is one implementation of the maths.

    e_s = Σ_j (y_i − y_j) over the secondary links, per link weighted (k_P | k_I) [pu]
    δ   = clip(ξ − Σ_j k_P,ij (y_i − y_j), ±δ_max)           [V]    (secondary layer)
    e   = V − (V_r + δ)                                  [V]
    u_L = k_V e + k_C (I_t − I_t,ref) + k_I v             [V]
    u_G = Σ_j k_ij (y_i − y_j),  y = I_t / P_n            [V]
    u   = u_S + u_L + u_G,  u_sat = clip(u, V_t^min, V_t^max),  φ = u_sat − u
    v  ← v + T_s (e − K_aw φ)                             [V·s]  (forward Euler)
    ξ  ← clip(ξ − T_s Σ_j k_I,ij (y_i − y_j), ±4 δ_max)     [V]    (secondary integral)

A link whose value of the round did not come (a lost or late frame) keeps its last
difference y_i − y_j in the proportional sum and adds nothing to the integral: the layer's
output is held through a loss, as a PWM holds its last duty, and ξ does not integrate a stale
error. The held difference is dropped when the neighbour goes stale (the node's stale-link
timeout, (m + 1.5) T_c for the m = 3 lost frames the sampled certificate covers) and when the
node resumes RUNNING after a fault. Dropping the proportional term
instead (the law before) stepped each reference by k_P e at every loss; with that law the
storage search found no common quadratic storage over the lost-frame blocks of a generated
8-DG grid (none with a margin above 5e-9), with the held term it finds one (docs/theory.md
§6.5).

The secondary layer shifts the voltage reference by a PI of the sharing error, computed
from the snapshots of one consensus period ago (this node's own included, so both ends of
a link see the same difference); with symmetric gains Σ_i δ_i stays zero, so the average
reference is kept (``dcmg.design.secondary`` designs the gains and links).

The maths is :func:`law_kernel`, compiled by numba (:mod:`dcmg.jit`) and called by
:func:`step` for one node and by the reference simulation for all DGs of a tick
(:func:`law_all`) — one implementation, bit-identical in both. Its local voltage loop
(:func:`local_loop`) is also the droop baseline's, through :func:`local_step`, and
:func:`bumpless_state` inverts it for a hot swap of the gains.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np

from dcmg.contract.gainfile import GainSet
from dcmg.jit import jit

SECONDARY_INTEGRAL_MARGIN = 4.0
"""ξ is bounded at this multiple of the δ limit. Measured on a generated 8-DG grid: with ξ
clipped at the δ limit itself, the clip was hit in a load transient and the average
voltage stayed 0.06 … 0.1 V off for the rest of the run."""


@dataclass(frozen=True)
class LawParams:
    """Everything the law needs, in physical units (built from a gain set)."""

    V_ref_V: float
    I_t_ref_A: float
    u_S_V: float
    rated_current_A: float
    k_V: float
    k_C_ohm: float
    k_I_per_s: float
    K_aw: float
    vsc_min_V: float
    vsc_max_V: float
    control_period_s: float
    secondary_limit_V: float
    """|δ| ≤ this: the secondary layer never moves a reference out of the voltage band [V]
    (its integral ξ is bounded at ``SECONDARY_INTEGRAL_MARGIN`` times this)."""
    neighbour_gains: tuple[tuple[int, float], ...] = ()
    """(node id, k_ij [V/pu]) of each in-neighbour of the consensus on the command."""
    secondary_gains: tuple[tuple[int, float, float], ...] = ()
    """(node id, k_P,ij [V/pu], k_I,ij [V/(pu·s)]) of each link of the secondary layer."""
    node_id: int = 0
    """This node's id: ``neighbour_pu[node_id]``, when present, is the value this node sent
    one consensus period ago, used so that both ends of a secondary link compare the same
    snapshots (and Σ δ stays zero)."""

    @cached_property
    def listen_ids(self) -> tuple[int, ...]:
        """Every node whose per-unit current this node uses (read every tick: computed once)."""
        return tuple(sorted({j for j, _ in self.neighbour_gains} | {j for j, *_ in self.secondary_gains}))

    @cached_property
    def packed(self) -> PackedLaw:
        """:func:`pack` of these parameters, kept: a node's tick does not hash them again."""
        return pack(self)

    @classmethod
    def from_gains(cls, gains: GainSet) -> LawParams:
        c, op, lim = gains.controller, gains.operating_point, gains.limits
        return cls(
            V_ref_V=op.V_ref_V,
            I_t_ref_A=op.I_t_ref_A,
            u_S_V=op.u_S_V,
            rated_current_A=op.rated_current_A,
            k_V=c.k_V,
            k_C_ohm=c.k_C_ohm,
            k_I_per_s=c.k_I_per_s,
            K_aw=c.K_aw,
            vsc_min_V=lim.vsc_min_V,
            vsc_max_V=lim.vsc_max_V,
            control_period_s=gains.timing.control_period_s,
            secondary_limit_V=lim.secondary_limit_V,
            neighbour_gains=tuple((n.node_id, n.gain_V_per_pu) for n in gains.in_neighbours),
            secondary_gains=tuple(
                (n.node_id, n.gain_V_per_pu, n.gain_V_per_pu_s) for n in gains.secondary_neighbours
            ),
            node_id=gains.node_id,
        )


class LawState(NamedTuple):
    """The law's state between ticks (a tuple: a node makes one every tick)."""

    integrator_Vs: float = 0.0
    """v: integral of the voltage error, corrected by the anti-windup term [V·s]."""
    xi_V: float = 0.0
    """ξ: the secondary layer's integral of the sharing error, the integral part of the
    reference shift δ [V]."""
    held_pu: tuple[float, ...] = ()
    """Per listened node (:attr:`LawParams.listen_ids` order): the last difference y_i − y_j
    [pu] of a fresh round, held in the proportional term while that link's value of the
    round is missing; NaN (or absent) when there is none."""


class LawOutput(NamedTuple):
    """What one tick of the law puts out (a tuple: a node makes one every tick)."""

    command_V: float
    """Limited VSC command u_sat [V]."""
    unlimited_V: float
    """u before the limits [V]."""
    u_L_V: float
    u_G_V: float
    dead_zone_V: float
    """φ = u_sat − u [V]."""
    per_unit_current: float
    """y_i = I_t / P_n, the value this node broadcasts."""
    saturated: bool
    neighbours_used: int


def per_unit(params: LawParams, I_t_A: float) -> float:
    return I_t_A / params.rated_current_A


SCALARS = (
    "V_ref_V",
    "I_t_ref_A",
    "u_S_V",
    "rated_current_A",
    "k_V",
    "k_C_ohm",
    "k_I_per_s",
    "K_aw",
    "vsc_min_V",
    "vsc_max_V",
    "control_period_s",
    "secondary_limit_V",
)
"""Order of the scalar parameters in :attr:`PackedLaw.scalars`."""


@dataclass(frozen=True)
class PackedLaw:
    """A :class:`LawParams` as the kernel takes it: NumPy arrays for the compiled kernel, the
    same numbers as tuples of floats for the Python one (:func:`step`, a node's tick)."""

    scalars: np.ndarray
    """The parameters named in :data:`SCALARS`, in that order."""
    listen_ids: tuple[int, ...]
    links: np.ndarray
    """One row per listened node: (k_ij [V/pu], k_P,ij [V/pu], k_I,ij [V/(pu·s)], 1 if
    the node is a consensus in-neighbour else 0)."""
    scalar_tuple: tuple[float, ...]
    """:attr:`scalars` as Python floats."""
    link_rows: tuple[tuple[float, float, float, float], ...]
    """:attr:`links` as Python floats, row by row."""


@lru_cache(maxsize=1024)
def pack(params: LawParams) -> PackedLaw:
    ids = params.listen_ids
    rows = {j: [0.0, 0.0, 0.0, 0.0] for j in ids}
    for j, k in params.neighbour_gains:
        rows[j][0], rows[j][3] = float(k), 1.0
    for j, k_P, k_I in params.secondary_gains:
        rows[j][1], rows[j][2] = float(k_P), float(k_I)
    scalars = tuple(float(getattr(params, name)) for name in SCALARS)
    link_rows = tuple(tuple(rows[j]) for j in ids)
    links = np.array(link_rows, dtype=float).reshape(len(ids), 4)
    return PackedLaw(np.array(scalars, dtype=float), ids, links, scalars, link_rows)  # type: ignore[arg-type]


@jit
def local_loop(s, v, V, I, delta, u_G):
    """The local voltage loop of one tick: tracks V_r + ``delta`` with ``u_G`` added to the
    command (``s``: :data:`SCALARS`; ``v``: the integrator). Returns (u_sat, u, u_L, φ, v⁺)."""
    V_ref, I_ref, u_S, k_V, k_C, k_I, K_aw = s[0], s[1], s[2], s[4], s[5], s[6], s[7]
    v_min, v_max, Ts = s[8], s[9], s[10]
    e = V - (V_ref + delta)
    u_L = k_V * e + k_C * (I - I_ref) + k_I * v
    u = u_S + u_L + u_G
    u_sat = min(max(u, v_min), v_max)
    phi = u_sat - u
    v_next = v + Ts * (e - K_aw * phi)
    return u_sat, u, u_L, phi, v_next


@jit
def law_kernel(s, links, y_nb, have_nb, held, y_own, have_own, v, xi, V, I, held_out):
    """One control tick (the equations of the module docstring).

    ``s``: :data:`SCALARS`; ``links``: :attr:`PackedLaw.links`; ``y_nb``/``have_nb``: the
    listened nodes' per-unit currents and whether each is fresh; ``held``: each link's held
    difference [pu] (NaN: none, e.g. its neighbour is stale); ``y_own``/``have_own``: this
    node's snapshot of the same consensus tick; ``v``, ``xi``: the state. ``held_out``
    receives the held differences after the tick (the caller's next ``held``).
    Returns (u_sat, u, u_L, u_G, φ, y, neighbours used, v⁺, ξ⁺).
    """
    rated, Ts, lim = s[3], s[10], s[11]
    y = I / rated
    y_sent = y_own if have_own else y
    e_P = 0.0
    e_I = 0.0
    u_G = 0.0
    used = 0
    for m in range(len(links)):  # len and [m][c]: the same code runs on tuples, as Python
        row = links[m]
        if have_nb[m]:
            d = y_sent - y_nb[m]
            e_P += row[1] * d
            e_I += row[2] * d
            held_out[m] = d
            if row[3] != 0.0:
                u_G += row[0] * (y - y_nb[m])
                used += 1
        else:
            d = held[m]
            held_out[m] = d
            if d == d:  # not NaN: the link's last fresh difference, proportional term only
                e_P += row[1] * d
    delta = min(max(xi - e_P, -lim), lim)
    u_sat, u, u_L, phi, v_next = local_loop(s, v, V, I, delta, u_G)
    # ξ is bounded far outside the output limit: clipping it at one end of a link breaks
    # Σ ξ = 0 (the kept average) for good, so it should only ever bound a long windup
    wide = SECONDARY_INTEGRAL_MARGIN * lim
    xi_next = min(max(xi - Ts * e_I, -wide), wide)
    return u_sat, u, u_L, u_G, phi, y, used, v_next, xi_next


@jit
def law_all(S, LINKS, SOURCE, snapshot, fresh, v, xi, HELD, V, I, row, out):
    """One tick of every DG's law, as :func:`step` computes each (the reference simulation).

    ``S`` (N × scalars), ``LINKS`` (N × M × 4, zero-padded) and ``SOURCE`` (N × M: the DG
    index each link listens to, −1 for padding) are the DGs' :class:`PackedLaw`;
    ``snapshot``/``fresh``: the consensus values in use (by DG index) and which exist;
    ``v``, ``xi`` and ``HELD`` (N × M: each link's held difference, NaN at the start) are
    updated in place; ``out`` (7 × K × N: u_sat, u, u_L, u_G, y, v⁺,
    saturated) receives row ``row``.
    """
    N, M = SOURCE.shape
    y_nb = np.zeros(M)
    have = np.zeros(M, dtype=np.bool_)
    for i in range(N):
        for m in range(M):
            j = SOURCE[i, m]
            have[m] = j >= 0 and fresh[j]
            y_nb[m] = snapshot[j] if have[m] else 0.0
        u_sat, u, u_L, u_G, phi, y, _used, v_next, xi_next = law_kernel(
            S[i], LINKS[i], y_nb, have, HELD[i], snapshot[i], fresh[i], v[i], xi[i], V[i], I[i], HELD[i]
        )
        v[i], xi[i] = v_next, xi_next
        out[0, row, i], out[1, row, i], out[2, row, i], out[3, row, i] = u_sat, u, u_L, u_G
        out[4, row, i], out[5, row, i], out[6, row, i] = y, v_next, 1.0 if phi != 0.0 else 0.0


def pack_all(params: list[LawParams], ids: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, LINKS, SOURCE) of :func:`law_all` for the DGs with node ids ``ids`` (in order)."""
    packed = [pack(p) for p in params]
    M = max([len(q.listen_ids) for q in packed] + [1])
    S = np.array([q.scalars for q in packed])
    LINKS = np.zeros((len(params), M, 4))
    SOURCE = np.full((len(params), M), -1, dtype=np.int64)
    index = {j: k for k, j in enumerate(ids)}
    for k, q in enumerate(packed):
        for m, j in enumerate(q.listen_ids):
            if j in index:  # a link to a node that is not on the grid carries nothing
                LINKS[k, m], SOURCE[k, m] = q.links[m], index[j]
    return S, LINKS, SOURCE


def warm_up() -> None:
    """Load the compiled law now (a pure call on dummy values), as firmware initialises
    before it enables its control interrupt: a reference simulation's first tick then does
    not wait for numba. (A node runs the law as Python, :func:`step`: nothing to load.)"""
    law_kernel(
        np.ones(len(SCALARS)),
        np.zeros((1, 4)),
        np.zeros(1),
        np.zeros(1, np.bool_),
        np.full(1, np.nan),
        0.0,
        False,
        0.0,
        0.0,
        1.0,
        0.0,
        np.zeros(1),
    )


def step(
    params: LawParams,
    state: LawState,
    V_V: float,
    I_t_A: float,
    neighbour_pu: Mapping[int, float],
    stale: Collection[int] = (),
) -> tuple[LawOutput, LawState]:
    """One control tick. ``neighbour_pu`` holds the neighbour values of the round (and this
    node's own snapshot under its id); a missing neighbour keeps its held difference in the
    proportional term unless it is in ``stale`` (the caller's stale-link timeout), when it
    contributes nothing."""
    p = params.packed
    ids = p.listen_ids
    own = neighbour_pu.get(params.node_id)
    get = neighbour_pu.get
    kept = state.held_pu or _NO_HELD[len(ids)]
    held = [_NAN if j in stale else d for j, d in zip(ids, kept, strict=False)] if stale else kept
    held_out = [_NAN] * len(ids)
    # The law as Python: one node's tick is a few dozen float operations, cheaper than the
    # compiled kernel's argument unboxing, and a node process never loads numba. Bit for bit
    # the compiled kernel's (no fast-math; a test checks).
    u_sat, u, u_L, u_G, phi, y, used, v_next, xi_next = law_kernel.python(
        p.scalar_tuple,
        p.link_rows,
        [get(j, 0.0) for j in ids],
        [j in neighbour_pu for j in ids],
        held,
        0.0 if own is None else float(own),
        own is not None,
        state.integrator_Vs,
        state.xi_V,
        float(V_V),
        float(I_t_A),
        held_out,
    )
    # positional: the fields in order (command, unlimited, u_L, u_G, φ, y, saturated, used)
    out = LawOutput(u_sat, u, u_L, u_G, phi, y, phi != 0.0, int(used))
    return out, LawState(v_next, xi_next, tuple(held_out))


_NAN = float("nan")


class _NoHeld(dict[int, tuple[float, ...]]):
    """n → a tuple of n NaN (no link holds a difference yet)."""

    def __missing__(self, n: int) -> tuple[float, ...]:
        self[n] = value = (_NAN,) * n
        return value


_NO_HELD = _NoHeld()


def local_step(
    params: LawParams, state: LawState, V_V: float, I_t_A: float, reference_shift_V: float
) -> tuple[LawOutput, LawState]:
    """One tick of the local voltage loop alone, tracking V_r + ``reference_shift_V``: no
    consensus term and no sharing layer (ξ is kept as it is). The droop baseline's loop."""
    u_sat, u, u_L, phi, v_next = local_loop.python(
        params.packed.scalar_tuple,
        state.integrator_Vs,
        float(V_V),
        float(I_t_A),
        float(reference_shift_V),
        0.0,
    )
    out = LawOutput(
        command_V=u_sat,
        unlimited_V=u,
        u_L_V=u_L,
        u_G_V=0.0,
        dead_zone_V=phi,
        per_unit_current=per_unit(params, I_t_A),
        saturated=phi != 0.0,
        neighbours_used=0,
    )
    return out, LawState(integrator_Vs=v_next, xi_V=state.xi_V, held_pu=state.held_pu)


def bumpless_state(
    params: LawParams, state: LawState, V_V: float, I_t_A: float, u_local_V: float
) -> LawState:
    """The law state with which ``params`` computes the local command ``u_local_V`` (u_S +
    u_L, the command without the consensus term) from the measurement (V, I_t): the
    integrator solved from u_L = k_V e + k_C (I_t − I_t,ref) + k_I v, with e taken against
    the reference shifted by ξ. A hot swap of the gains then does not make the command jump.
    ξ is kept. Without integral action (k_I = 0) there is nothing to solve for: the state
    starts afresh."""
    if params.k_I_per_s == 0.0:
        return LawState()
    e = V_V - (params.V_ref_V + state.xi_V)
    u_L = u_local_V - params.u_S_V
    v = (u_L - params.k_V * e - params.k_C_ohm * (I_t_A - params.I_t_ref_A)) / params.k_I_per_s
    return LawState(integrator_Vs=v, xi_V=state.xi_V)


def start_state(params: LawParams, V_V: float, I_t_A: float) -> LawState:
    """The law state with which a node takes over a converter running at its operating point:
    the integrator is solved (:func:`bumpless_state`) so the first local command is u_S, the
    command the design's equilibrium needs. Starting from v = 0 instead makes the first
    command u_S + k_V e + k_C (I_t − I_t,ref): with the initial loads away from the design's
    nominal ones, measured on the built-in grid, that is the VSC limit (60 V) and a start-up
    excursion to 56 V, outside the 45.6–50.4 V band for 0.1 s before any load event."""
    return bumpless_state(params, LawState(), V_V, I_t_A, params.u_S_V)


def safe_command(V_V: float, vsc_min_V: float, vsc_max_V: float) -> float:
    """The command of a node without closed-loop control (no gains, or a fatal fault): the
    measured PCC voltage, so the converter drives no voltage across its filter and its
    current decays to zero — the converter is softly disabled. (0 V would short the bus
    through the filter of a voltage-source converter; it needs no gains either.)"""
    return min(max(V_V, vsc_min_V), vsc_max_V)
