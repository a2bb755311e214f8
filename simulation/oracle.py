"""The oracle: the sampled loop rebuilt from the code that runs, by numerical linearisation.

It shares nothing with the designer's model builders (``.importlinter``, contract "Oracle"):
the plant is :meth:`dcmg.physics.plant.Plant.advance` — one control period with its
sub-steps, exactly as the plant process integrates it — and each node is
:func:`dcmg.firmware_sim.control_law.law_kernel` with the parameters of the gain files the
design writes. Both are treated as black boxes and linearised by central differences at
the operating point. The oracle then

- compares that linearisation with the designer's continuous-time model (the designer's
  plant discretised exactly over T_s, its controller by the node's forward Euler) and
  reports the largest relative difference per block (plant Φ, Γ_u, Γ_w; command, integrator
  and sharing rows);
- assembles the loop as the nodes run it (command applied one tick late, consensus
  snapshots taken at each consensus tick and used one consensus period later) lifted over
  one consensus period, at the nominal loads and at every corner of the load envelope,
  and checks it by its spectral radius and a discrete Lyapunov certificate
  (Mᵀ P M − P = −I, P ≻ 0, and the contraction of zᵀPz per consensus period, checked
  from P itself).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import eigh, expm, null_space, solve_discrete_lyapunov
from scipy.optimize import root

from dcmg.blas import single_blas_thread
from dcmg.contract.gainfile import GainSet
from dcmg.design.certificate import Certificate, Check
from dcmg.design.export import gain_sets
from dcmg.errors import CertificateError
from dcmg.firmware_sim.control_law import LawParams, LawState, bumpless_state, law_kernel, pack
from dcmg.physics.model import grid_arrays
from dcmg.physics.plant import Loads, Plant, PlantState

FloatArray = NDArray[np.float64]

MODEL_TOLERANCE = 1e-6
"""Largest relative difference accepted between the designer's model and the oracle's."""
FD_STEP = 1e-4
"""Central-difference step, relative to max(1, |value|) of each input."""
MESH_FRACTION = 0.9
"""An eigenvector with more than this share of its norm in circulating line current is a
mesh mode: it injects nothing at any node, so no controller moves it."""
PLANT_SUBSTEPS = 4
"""Sub-steps per control period of the plant process (runtime/plant_process.py)."""


class DesignerModel(Protocol):
    """What the oracle reads of the designer's model (``dcmg.design.designer_loop``)."""

    A: FloatArray
    B_u: FloatArray
    B_i: FloatArray
    K_u: FloatArray
    layout: object
    U: FloatArray | None
    cpl_as_conductance: bool


@dataclass(frozen=True)
class LawJacobian:
    """∂(u_sat, v⁺, ξ⁺, y)/∂(V, I_t, v, ξ, listened snapshots…, own snapshot) of one node."""

    rows: FloatArray
    """4 × (4 + M + 1): outputs by inputs, in the orders above."""
    sources: tuple[int, ...]
    """DG index of each listened snapshot (M)."""


@dataclass(frozen=True)
class PlantJacobian:
    """x⁺ = Φ x + Γ_u u + Γ_w w_v around a point, in the plant's order [V, I_t, I_l]."""

    Phi: FloatArray
    Gamma_u: FloatArray
    Gamma_w: FloatArray


@dataclass(frozen=True)
class Corner:
    """A point of the load envelope: impedance loads × z, CPLs × p."""

    impedance: float
    power: float


@dataclass(frozen=True)
class LoopFigures:
    """The lifted sampled loop at one envelope corner."""

    corner: Corner
    spectral_radius: float
    decay_per_s: float
    """log(spectral radius)/T_c over every mode [1/s]."""
    movable_decay_per_s: float
    """The same without the mesh modes [1/s]."""
    max_shift_V: float
    """Largest |δ| the sharing layer needs at this corner's steady state [V]."""
    lyapunov_contraction: float
    """max zᵀMᵀPMz / zᵀPz with P solving Mᵀ P M − P = −I: the storage zᵀPz shrinks at least
    by this factor every consensus period (< 1 certifies; inf when no P exists)."""


@dataclass(frozen=True)
class OracleReport:
    model_difference: dict[str, float]
    """Relative difference per block, max|Δ| / max|designer's block|."""
    corners: tuple[LoopFigures, ...]
    control_period_s: float
    consensus_period_s: float
    shift_limit_V: float
    """The sharing layer's reference-shift limit in the gain files [V]."""

    @property
    def max_difference(self) -> float:
        return max(self.model_difference.values())

    @property
    def worst(self) -> LoopFigures:
        return max(self.corners, key=lambda c: c.spectral_radius)


def central_differences(
    f: Callable[[FloatArray], FloatArray],
    z0: FloatArray,
    step: float = FD_STEP,
    largest: FloatArray | None = None,
) -> FloatArray:
    """Jacobian of ``f`` at ``z0`` by central differences (columns per input), each input's
    step ``step`` · max(1, |value|), at most ``largest[j]`` where given."""
    cols = []
    for j in range(z0.size):
        h = step * max(1.0, abs(float(z0[j])))
        h = h if largest is None else min(h, float(largest[j]))
        up, down = z0.copy(), z0.copy()
        up[j] += h
        down[j] -= h
        cols.append((f(up) - f(down)) / (2.0 * h))
    return np.column_stack(cols)


def plant_jacobian(plant: Plant, state: PlantState, u_V: FloatArray, loads: Loads) -> PlantJacobian:
    """Central differences of one :meth:`Plant.advance` (the whole control period)."""
    lay, topo, N = plant.layout, plant.full_topology(), plant.n_dg
    x0 = state.vector(lay)

    def step(z: FloatArray) -> FloatArray:
        x, u, w = z[: lay.size], z[lay.size : lay.size + N], z[lay.size + N :]
        nxt, _ = plant.advance(PlantState.from_vector(x, lay), u, loads, topo, w)
        return nxt.vector(lay)

    J = central_differences(step, np.concatenate([x0, u_V, np.zeros(N)]))
    n = lay.size
    return PlantJacobian(J[:, :n], J[:, n : n + N], J[:, n + N :])


def law_jacobian(
    params: LawParams, index: dict[int, int], point: tuple[float, float, float, float], y_pu: FloatArray
) -> LawJacobian:
    """Central differences of one :func:`law_kernel` tick at ``point`` = (V [V], I_t [A],
    command u [V], ξ [V]): the integrator set so that the law commands u there, every
    snapshot fresh and equal to the per-unit currents ``y_pu`` of the point (by DG index)."""
    V_V, I_A, u_V, xi_V = point
    p = pack(params)
    state = bumpless_state(params, LawState(xi_V=xi_V), V_V, I_A, u_V)
    M = len(p.listen_ids)
    have = np.ones(M, dtype=np.bool_)

    def tick(z: FloatArray) -> FloatArray:
        none = np.full(M, np.nan)
        out = law_kernel(
            p.scalars, p.links, z[4:-1], have, none, z[-1], True, z[2], z[3], z[0], z[1], none.copy()
        )
        return np.array([out[0], out[7], out[8], out[5]])

    own = float(y_pu[index[params.node_id]])
    snapshots = [float(y_pu[index[j]]) for j in p.listen_ids]
    z0 = np.array([V_V, I_A, state.integrator_Vs, state.xi_V, *snapshots, own])
    largest = LAW_PROBE_V / np.maximum(command_sensitivity(params, M), 1e-300)
    return LawJacobian(central_differences(tick, z0, largest=largest), tuple(index[j] for j in p.listen_ids))


LAW_PROBE_V = 0.1
"""Largest change of the command [V] one difference step of the law's inputs may cause:
the law is linear only until the VSC limit, and a fast loop's gains are large (built-in
grid at T_s = 0.05 ms: k_I = −6.6e5 V/(V·s), so the default step of its integrator, 1e-4
V·s, moved the command 66 V, into the limit and the anti-windup: a relative difference of
136 against the designer's model, where the unsaturated law agrees to 1e-9)."""


def command_sensitivity(params: LawParams, listened: int) -> FloatArray:
    """A bound of |∂u/∂z| [V per unit] for each input z = (V, I_t, v, ξ, snapshots…, own
    value) of :func:`law_jacobian`, from the gain set's own gains."""
    k_P = sum(abs(kp) for _, kp, _ in params.secondary_gains)
    k_c = sum(abs(k) for _, k in params.neighbour_gains)
    per_unit = abs(params.k_V) * k_P + k_c
    # the current enters through k_C and, per unit, through the consensus on the command
    per_amp = abs(params.k_C_ohm) + k_c / params.rated_current_A
    head = [abs(params.k_V), per_amp, abs(params.k_I_per_s), abs(params.k_V)]
    return np.array([*head, *([per_unit] * listened), per_unit])


@dataclass(frozen=True)
class NetworkLaw:
    """Every node's law Jacobian as network matrices (rows per DG, plant order for x)."""

    x: FloatArray
    """4N × n_x: ∂(u, v⁺, ξ⁺, y)/∂x (stacked by output)."""
    v: FloatArray
    xi: FloatArray
    snap: FloatArray
    """4N × N: ∂/∂(the snapshots in use, by DG)."""


def network_law(laws: list[LawJacobian], n_x: int, iV: NDArray, iI: NDArray) -> NetworkLaw:
    N = len(laws)
    X, Vm, Xi, S = (np.zeros((4 * N, m)) for m in (n_x, N, N, N))
    for i, lj in enumerate(laws):
        r = np.arange(4) * N + i
        X[r, iV[i]], X[r, iI[i]] = lj.rows[:, 0], lj.rows[:, 1]
        Vm[r, i], Xi[r, i] = lj.rows[:, 2], lj.rows[:, 3]
        for m, j in enumerate(lj.sources):
            S[r, j] += lj.rows[:, 4 + m]
        S[r, i] += lj.rows[:, -1]
    return NetworkLaw(X, Vm, Xi, S)


@dataclass(frozen=True)
class Point:
    """The operating point the loop is linearised at, and the loads there."""

    loads: Loads
    state: PlantState
    command_V: FloatArray
    y_pu: FloatArray


def sharing_groups(gains: tuple[GainSet, ...]) -> list[list[int]]:
    """DG indices of each connected group of the sharing layer's links (singletons included)."""
    index = {g.node_id: k for k, g in enumerate(gains)}
    group = list(range(len(gains)))

    def root(k: int) -> int:
        while group[k] != k:
            k = group[k]
        return k

    for k, g in enumerate(gains):
        for link in g.secondary_neighbours:
            if link.node_id in index:
                group[root(index[link.node_id])] = root(k)
    out: dict[int, list[int]] = {}
    for k in range(len(gains)):
        out.setdefault(root(k), []).append(k)
    return list(out.values())


def equilibrium_V(plant: Plant, gains: tuple[GainSet, ...], loads: Loads) -> FloatArray:
    """The PCC voltages [V] the loop settles at under ``loads``: within each group of the
    sharing layer the per-unit currents are equal and the reference shifts sum to zero
    (Σ ξ is conserved from rest); a DG without links sits at its reference.

    Raises
    ------
    CertificateError
        When no such steady state is found (naming the loads).
    """
    V_ref = np.array([g.operating_point.V_ref_V for g in gains])
    rated = np.array([g.operating_point.rated_current_A for g in gains])
    groups = sharing_groups(gains)

    def residual(V: FloatArray) -> FloatArray:
        y = plant.dc_steady_state(V, loads).I_t_A / rated
        out = []
        for grp in groups:
            out += [y[k] - y[grp[0]] for k in grp[1:]]
            out.append(float(np.sum(V[grp] - V_ref[grp])) / float(np.mean(V_ref[grp])))
        return np.array(out)

    sol = root(residual, V_ref, method="hybr")
    if not sol.success or np.max(np.abs(residual(sol.x))) > 1e-9:
        raise CertificateError(f"oracle: no steady state of the loop under loads {loads}: {sol.message}")
    return sol.x


def operating_point(plant: Plant, gains: tuple[GainSet, ...], loads: Loads) -> Point:
    """The DC steady state the loop settles at under ``loads`` (:func:`equilibrium_V`) and the
    command that holds it (u = V + R_t I_t)."""
    V = equilibrium_V(plant, gains, loads)
    state = plant.dc_steady_state(V, loads)
    u = V + plant.grid.R_t_ohm * state.I_t_A
    rated = np.array([g.operating_point.rated_current_A for g in gains])
    return Point(loads, state, u, state.I_t_A / rated)


def reference_shift_V(gains: tuple[GainSet, ...], point: Point) -> FloatArray:
    """δ = V − V_r of every DG at ``point`` [V] (the sharing layer's integral there)."""
    return point.state.V_V - np.array([g.operating_point.V_ref_V for g in gains])


def laws_at(gains: tuple[GainSet, ...], point: Point) -> list[LawJacobian]:
    index = {g.node_id: k for k, g in enumerate(gains)}
    s, shift = point.state, reference_shift_V(gains, point)
    return [
        law_jacobian(
            LawParams.from_gains(g),
            index,
            (float(s.V_V[k]), float(s.I_t_A[k]), float(point.command_V[k]), float(shift[k])),
            point.y_pu,
        )
        for k, g in enumerate(gains)
    ]


def lifted_loop(pj: PlantJacobian, law: NetworkLaw, n_c: int) -> FloatArray:
    """The monodromy over one consensus period of z = [x, v, ξ, pending command, published
    snapshot, snapshot in use]: at a consensus tick the published snapshot comes into use and
    a new one is published; the command computed at a tick is applied over the next one."""
    nx, N = pj.Phi.shape[0], law.v.shape[1]
    off = np.cumsum([0, nx, N, N, N, N, N])
    nz = int(off[-1])
    rows = {"u": slice(0, N), "v": slice(N, 2 * N), "xi": slice(2 * N, 3 * N), "y": slice(3 * N, 4 * N)}

    def blk(T: FloatArray, r: int, c: int, X: FloatArray) -> None:
        T[off[r] : off[r + 1], off[c] : off[c + 1]] = X

    def tick(consensus: bool) -> FloatArray:
        S = np.eye(nz)
        if consensus:
            blk(S, 5, 5, np.zeros((N, N)))
            blk(S, 5, 4, np.eye(N))
        T = np.zeros((nz, nz))
        blk(T, 0, 0, pj.Phi)
        blk(T, 0, 3, pj.Gamma_u)
        for r, name in ((1, "v"), (2, "xi"), (3, "u")):
            sl = rows[name]
            blk(T, r, 0, law.x[sl])
            blk(T, r, 1, law.v[sl])
            blk(T, r, 2, law.xi[sl])
            blk(T, r, 5, law.snap[sl])
        blk(T, 4, 0, law.x[rows["y"]]) if consensus else blk(T, 4, 4, np.eye(N))
        blk(T, 5, 5, np.eye(N))
        return T @ S

    M = np.eye(nz)
    for k in range(n_c):
        M = tick(k == 0) @ M
    return M


def conserved(law: NetworkLaw, nx: int, tol: float = 1e-12) -> FloatArray:
    """Rows ℓᵀ of the quantities the lifted loop conserves exactly: Σ ξ over each connected
    group of the sharing layer (symmetric links), and ξ of a DG without integral links."""
    N = law.v.shape[1]
    coupled = np.abs(law.snap[2 * N : 3 * N]) > tol
    adj = coupled | coupled.T
    group = np.arange(N)
    for _ in range(N):  # label propagation: the smallest index of each connected group
        group = np.minimum(group, np.array([group[adj[i] | (np.arange(N) == i)].min() for i in range(N)]))
    out = []
    for g in np.unique(group):
        ell = np.zeros(nx + 5 * N)
        ell[nx + N + np.flatnonzero(group == g)] = 1.0
        out.append(ell)
    return np.array(out)


def loop_figures(
    M: FloatArray,
    ell: FloatArray,
    cycles: FloatArray,
    lines: slice,
    T_c: float,
    corner: Corner,
    shift_V: float,
) -> LoopFigures:
    """Spectral radius, decay with and without mesh modes, and the discrete Lyapunov
    certificate of the lifted loop ``M`` restricted to the complement of the conserved
    quantities ``ell`` (rows kept only if ℓᵀM = ℓᵀ holds, else the mode stays and counts)."""
    keep = [row for row in ell if np.max(np.abs(row @ M - row)) <= 1e-9 * max(1.0, np.max(np.abs(M)))]
    Q = null_space(np.array(keep)) if keep else np.eye(M.shape[0])
    Mr = Q.T @ M @ Q
    w, V = np.linalg.eig(Mr)
    full = Q @ V
    if cycles.size:
        circ = cycles @ (cycles.T @ full[lines])
        frac = np.sum(np.abs(circ) ** 2, axis=0) / np.maximum(np.sum(np.abs(full) ** 2, axis=0), 1e-300)
    else:
        frac = np.zeros(w.size)
    rho = float(np.max(np.abs(w)))
    movable = np.abs(w[frac <= MESH_FRACTION])
    rho_m = float(np.max(movable)) if movable.size else 0.0
    lyap = np.inf
    if rho < 1.0:
        P = solve_discrete_lyapunov(Mr.T, np.eye(Mr.shape[0]))
        P = (P + P.T) / 2
        if np.linalg.eigvalsh(P).min() > 0.0:
            lyap = float(eigh(Mr.T @ P @ Mr, P, eigvals_only=True).max())
    return LoopFigures(
        corner, rho, float(np.log(rho) / T_c), float(np.log(max(rho_m, 1e-300)) / T_c), shift_V, lyap
    )


def envelope_corners(result) -> tuple[Corner, ...]:
    env = result.certified_envelope  # the grid's own, or the smaller one the design backed off to
    corners = [Corner(1.0, 1.0)]
    corners += [
        Corner(z, p) for z, p in itertools.product((env.impedance_min, 1.0), (env.power_min, env.power_max))
    ]
    return tuple(dict.fromkeys(corners))


def provisional_gains(result) -> tuple[GainSet, ...]:
    """The gain files the design writes (the certificate's figures in them aside: the law
    reads none of them), also when a node would refuse them (the certificate says so)."""
    draft = Certificate(
        checks=(),
        slowest_pole_per_s=float("nan"),
        hinf_norm=float("nan"),
        gamma=result.global_design.gamma,
        largest_stable_period_s=float("nan"),
        worst_sampled_margin=float("nan"),
    )
    return gain_sets(result, draft, plausible=False)


def _rel(oracle: FloatArray, designer: FloatArray, scale: FloatArray | None = None) -> float:
    ref = designer if scale is None else scale
    return float(
        np.max(np.abs(oracle - designer), initial=0.0) / max(np.max(np.abs(ref), initial=0.0), 1e-300)
    )


def _designer_to_plant(model: DesignerModel, N: int) -> tuple[NDArray, NDArray]:
    """(designer indices of the physical states, the plant index of each)."""
    lay = model.layout
    d = np.concatenate([lay.V, lay.I_t, lay.I_l])
    o = np.concatenate([np.arange(N), N + np.arange(N), 2 * N + np.arange(lay.I_l.size)])
    return d, o


def plant_difference(plant: Plant, gains, model: DesignerModel, base: Loads) -> dict[str, float]:
    """The designer's plant discretised exactly over T_s against the plant step's Jacobian
    with the CPL removed (or, if the designer holds it as a conductance, replaced by its
    tangent at V_r: Y − P/V², I + 2P/V)."""
    V = np.array([g.operating_point.V_ref_V for g in gains])
    if model.cpl_as_conductance:
        loads = Loads(base.Y_S - base.P_W / V**2, base.I_A + 2.0 * base.P_W / V, np.zeros_like(V))
    else:
        loads = Loads(base.Y_S, base.I_A, np.zeros_like(V))
    pt = operating_point(plant, gains, loads)
    pj = plant_jacobian(plant, pt.state, pt.command_V, loads)
    N = plant.n_dg
    d, o = _designer_to_plant(model, N)
    A_open = model.A - model.B_u @ model.K_u
    n = d.size
    block = np.zeros((n + 2 * N, n + 2 * N))
    block[:n, :n] = A_open[np.ix_(d, d)]
    block[:n, n : n + N] = model.B_u[d]
    block[:n, n + N :] = model.B_i[d]
    E = expm(block * plant.period_s)
    others = np.setdiff1d(np.arange(model.A.shape[0]), d)
    return {
        "plant Φ": _rel(pj.Phi[np.ix_(o, o)], E[:n, :n]),
        "plant Γ_u": _rel(pj.Gamma_u[o], E[:n, n : n + N]),
        "plant Γ_w": _rel(pj.Gamma_w[o], E[:n, n + N :]),
        "plant reads no controller state": _rel(
            np.zeros((n, others.size)), A_open[np.ix_(d, others)], A_open[np.ix_(d, d)]
        ),
    }


def law_difference(law: NetworkLaw, model: DesignerModel, T_s: float) -> dict[str, float]:
    """The nodes' laws (snapshots tied to the present per-unit currents, integrators by
    their forward-Euler rate) in the designer's coordinates against the designer's law."""
    N = law.v.shape[1]
    lay = model.layout
    d, o = _designer_to_plant(model, N)
    n = model.A.shape[0]
    eta = np.arange(lay.size, n)

    def in_designer(sl: slice, rate: bool) -> FloatArray:
        out = np.zeros((N, n))
        out[:, d] = (law.x[sl] + law.snap[sl] @ law.x[3 * N :])[:, o]
        out[:, lay.v] = law.v[sl] - (np.eye(N) if rate and sl.start == N else 0.0)
        if model.U is not None:
            xi = law.xi[sl] - (np.eye(N) if rate and sl.start == 2 * N else 0.0)
            out[:, eta] = xi @ model.U
        return out / T_s if rate else out

    diffs = {
        "command ũ": _rel(in_designer(slice(0, N), False), model.K_u),
        "integrator v̇": _rel(in_designer(slice(N, 2 * N), True), model.A[lay.v]),
    }
    if model.U is not None:
        diffs["sharing integral η̇"] = _rel(model.U.T @ in_designer(slice(2 * N, 3 * N), True), model.A[eta])
    return diffs


@single_blas_thread()
def oracle_report(result, model: DesignerModel, substeps: int = PLANT_SUBSTEPS) -> OracleReport:
    """Model comparison and the sampled-loop checks at every envelope corner (module docstring)."""
    gains = provisional_gains(result)
    timing = gains[0].timing
    T_s, n_c = timing.control_period_s, timing.consensus_ticks
    plant = Plant(grid_arrays(result.grid), T_s, substeps)
    base = plant.nominal_loads()
    diffs = plant_difference(plant, gains, model, base)
    lay = plant.layout
    nominal = operating_point(plant, gains, base)
    diffs |= law_difference(network_law(laws_at(gains, nominal), lay.size, lay.V, lay.I_t), model, T_s)
    cycles = null_space(plant.grid.incidence) if plant.grid.n_line else np.zeros((0, 0))
    figures = []
    for c in envelope_corners(result):
        loads = Loads(base.Y_S * c.impedance, base.I_A, base.P_W * c.power)
        pt = operating_point(plant, gains, loads)
        law = network_law(laws_at(gains, pt), lay.size, lay.V, lay.I_t)
        M = lifted_loop(plant_jacobian(plant, pt.state, pt.command_V, loads), law, n_c)
        lines = slice(int(lay.I_l[0]), int(lay.I_l[-1]) + 1) if lay.I_l.size else slice(0, 0)
        shift = float(np.max(np.abs(reference_shift_V(gains, pt))))
        figures.append(loop_figures(M, conserved(law, lay.size), cycles, lines, n_c * T_s, c, shift))
    limit = min(g.limits.secondary_limit_V for g in gains)
    return OracleReport(diffs, tuple(figures), T_s, n_c * T_s, limit)


def oracle_checks(result, model: DesignerModel) -> tuple[Check, ...]:
    """The oracle's findings as certificate checks."""
    return report_checks(oracle_report(result, model))


def report_checks(rep: OracleReport) -> tuple[Check, ...]:
    """An :class:`OracleReport` as certificate checks (:mod:`dcmg.simulation.certificate`)."""
    block = max(rep.model_difference, key=rep.model_difference.get)
    diff = rep.max_difference
    checks = [
        Check(
            "oracle: designer's model vs the linearised running code, max relative difference",
            diff <= MODEL_TOLERANCE,
            diff,
            MODEL_TOLERANCE,
            "<=",
            f"(largest in {block})",
        )
    ]
    for f in rep.corners:
        where = f"impedance ×{f.corner.impedance:g}, CPL ×{f.corner.power:g}"
        checks.append(
            Check(
                f"oracle: steady reference shift inside its limit ({where})",
                f.max_shift_V < rep.shift_limit_V,
                f.max_shift_V,
                rep.shift_limit_V,
                "<",
            )
        )
        checks.append(
            Check(
                f"oracle: sampled loop spectral radius ({where})",
                f.spectral_radius < 1.0,
                f.spectral_radius,
                1.0,
                "<",
            )
        )
        checks.append(
            Check(
                f"oracle: discrete Lyapunov contraction per consensus period ({where})",
                f.lyapunov_contraction < 1.0,
                f.lyapunov_contraction,
                1.0,
                "<",
            )
        )
    return tuple(checks)
