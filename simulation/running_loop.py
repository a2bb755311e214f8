"""The continuous-time loop that runs, linearised numerically: the certificate's model.

Built, like the oracle's sampled loop (:mod:`dcmg.simulation.oracle`), from black boxes and
never from the designer's model builders (contract "Certificate" in ``.importlinter``):

- the plant is :meth:`dcmg.physics.plant.Plant.vector_field`, the continuous model that
  :meth:`~dcmg.physics.plant.Plant.advance` integrates (the certificate checks that its
  exact discretisation over T_s is the plant step's Jacobian), linearised by central
  differences in the state, the command and the PCC current injection;
- each node is :func:`dcmg.firmware_sim.control_law.law_kernel` with the parameters of the
  gain files the design writes (the oracle's :func:`~dcmg.simulation.oracle.law_jacobian`):
  the command row as it is, the integrators' rows as rates (x⁺ − x)/T_s (forward Euler is
  exact for them), the snapshots tied to the present per-unit currents; the anti-windup
  path is probed by running the kernel with its upper VSC limit below the command.

State order x = [V (N), I_t (N), I_l (L), v (N), ξ (N)] [V, A, A, V·s, V].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dcmg.contract.gainfile import GainSet
from dcmg.firmware_sim.control_law import SCALARS, LawParams, LawState, bumpless_state, law_kernel, pack
from dcmg.physics.plant import Loads, Plant, PlantState
from dcmg.simulation.oracle import NetworkLaw, Point, central_differences, laws_at, network_law

FloatArray = NDArray[np.float64]

VECTOR_FIELD_STEP = 1e-3
"""Central-difference step of the vector field, relative to max(1, |value|) [1]: its linear
part is exact at any step, the CPL's P/V is then linearised to (step)² ≈ 1e-6 relative."""
_VSC_MAX = SCALARS.index("vsc_max_V")


@dataclass(frozen=True)
class PlantModel:
    """ẋ = A x + B_u u + B_w w_v around a point, in the plant's order [V, I_t, I_l]."""

    A: FloatArray
    B_u: FloatArray
    """∂ẋ/∂u, the VSC commands [1/H]."""
    B_w: FloatArray
    """∂ẋ/∂w_v, current injected at each PCC [1/F]."""


@dataclass(frozen=True)
class LoopModel:
    """ẋ = A x + B_w w_v + B_u u_G + B_phi φ and ũ = K x over the module's state order."""

    A: FloatArray
    """Every feedback closed, unsaturated."""
    B_w: FloatArray
    B_u: FloatArray
    """The command's own input (the consensus term u_G enters the command there) [1/H]."""
    B_phi: FloatArray
    """φ = sat(u) − u: into the converter and through the anti-windup [1/H, 1]."""
    K: FloatArray
    """N × n: the unsaturated command deviation ũ [V per state unit]."""
    N: int
    L: int

    def index(self, name: str) -> NDArray[np.intp]:
        """Indices of ``name`` ∈ {V, I_t, I_l, v, xi} in x."""
        N, L = self.N, self.L
        start, size = {
            "V": (0, N),
            "I_t": (N, N),
            "I_l": (2 * N, L),
            "v": (2 * N + L, N),
            "xi": (3 * N + L, N),
        }[name]
        return np.arange(start, start + size)

    def dg(self, i: int) -> NDArray[np.intp]:
        """[V_i, I_t,i, v_i]: the states of DG i."""
        return np.array([self.index(k)[i] for k in ("V", "I_t", "v")])


def plant_model(plant: Plant, state: PlantState, command_V: FloatArray, loads: Loads) -> PlantModel:
    """Central differences of :meth:`Plant.vector_field` at (state, command, no injection)."""
    lay, N = plant.layout, plant.n_dg
    n = lay.size

    def field(z: FloatArray) -> FloatArray:
        return plant.vector_field(PlantState.from_vector(z[:n], lay), z[n : n + N], loads, None, z[n + N :])

    J = central_differences(
        field, np.concatenate([state.vector(lay), command_V, np.zeros(N)]), VECTOR_FIELD_STEP
    )
    return PlantModel(J[:, :n], J[:, n : n + N], J[:, n + N :])


def anti_windup_rate(params: LawParams, point: tuple[float, float, float, float]) -> float:
    """∂v̇/∂φ of one node [1]: the kernel run with its upper VSC limit 1 V below the
    command at ``point`` = (V, I_t, u, ξ), differentiated in that limit (φ = limit − u)."""
    V_V, I_A, u_V, xi_V = point
    p = pack(params)
    state = bumpless_state(params, LawState(xi_V=xi_V), V_V, I_A, u_V)
    have = np.ones(len(p.listen_ids), dtype=np.bool_)
    y = np.zeros(len(p.listen_ids))

    def tick(z: FloatArray) -> FloatArray:
        s = p.scalars.copy()
        s[_VSC_MAX] = z[0]
        none = np.full(len(p.listen_ids), np.nan)
        out = law_kernel(
            s,
            p.links,
            y,
            have,
            none,
            I_A / params.rated_current_A,
            False,
            state.integrator_Vs,
            xi_V,
            V_V,
            I_A,
            none.copy(),
        )
        return np.array([out[4], out[7]])  # φ, v⁺

    J = central_differences(tick, np.array([u_V - 1.0]))
    return float(J[1, 0] / J[0, 0] / params.control_period_s)


def _tied(law: NetworkLaw, rows: slice) -> FloatArray:
    """∂(rows)/∂x with every snapshot equal to the present per-unit current."""
    N = law.v.shape[1]
    return law.x[rows] + law.snap[rows] @ law.x[3 * N : 4 * N]


def loop_model(pm: PlantModel, law: NetworkLaw, aw_rate: FloatArray, T_s: float, L: int) -> LoopModel:
    """The closed loop of the plant model and the nodes' law rows (module docstring)."""
    N = law.v.shape[1]
    u, v, xi = slice(0, N), slice(N, 2 * N), slice(2 * N, 3 * N)
    eye = np.eye(N)
    K = np.hstack([_tied(law, u), law.v[u], law.xi[u]])
    v_rate = np.hstack([_tied(law, v), law.v[v] - eye, law.xi[v]]) / T_s
    xi_rate = np.hstack([_tied(law, xi), law.v[xi], law.xi[xi] - eye]) / T_s
    n_p = pm.A.shape[0]
    plant_rows = np.hstack([pm.A, np.zeros((n_p, 2 * N))]) + pm.B_u @ K
    A = np.vstack([plant_rows, v_rate, xi_rate])
    pad = np.zeros((2 * N, N))
    B_u = np.vstack([pm.B_u, pad])
    B_phi = np.vstack([pm.B_u, np.diag(aw_rate), np.zeros((N, N))])
    return LoopModel(A, np.vstack([pm.B_w, pad]), B_u, B_phi, K, N, L)


def without_links(gains: tuple[GainSet, ...], consensus: bool = False) -> tuple[GainSet, ...]:
    """The gain files with the sharing layer's links removed (and the consensus links
    unless ``consensus``): the nodes' local loops, as they run with the layer off."""
    update: dict[str, tuple] = {"secondary_neighbours": ()}
    if not consensus:
        update["in_neighbours"] = ()
    return tuple(g.model_copy(update=update) for g in gains)


def running_law(gains: tuple[GainSet, ...], point: Point, n_x: int) -> NetworkLaw:
    """Every node's law Jacobian at ``point`` as network rows (plant order for x)."""
    N = len(gains)
    k = np.arange(N)
    return network_law(laws_at(gains, point), n_x, k, N + k)


def anti_windup_rates(gains: tuple[GainSet, ...], point: Point) -> FloatArray:
    s = point.state
    return np.array(
        [
            anti_windup_rate(
                LawParams.from_gains(g), (float(s.V_V[k]), float(s.I_t_A[k]), float(point.command_V[k]), 0.0)
            )
            for k, g in enumerate(gains)
        ]
    )


def line_inputs(pm: PlantModel, incidence: FloatArray) -> FloatArray:
    """∂ẋ/∂w̄: a voltage in series with line l acts as its terminal voltage difference, so
    its column is the line row's coefficient on the DG it leaves [1/H]."""
    N, L = incidence.shape
    B = np.zeros((pm.A.shape[0], L))
    for l in range(L):
        a = int(np.flatnonzero(incidence[:, l])[0])
        B[2 * N + l, l] = pm.A[2 * N + l, a] / incidence[a, l]
    return B
