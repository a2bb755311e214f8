"""The discrete-time certificate of the sampled loop (design/sampled.py, issue #16)."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg.design.designer_loop import rebuilt_network
from dcmg.design.extended import sampled_decay_per_s, sampled_monodromy
from dcmg.design.pipeline import narrowed, run_design
from dcmg.design.sampled import _reduction, case_maps, lost_period, sampled_certificate, stale_link_timeout_s
from dcmg.design.secondary import scaled
from dcmg.physics.grid import LoadEnvelope, builtin_grid, with_design


@pytest.fixture(scope="module")
def default_result():
    return run_design(builtin_grid())


def test_sampled_decay_is_the_same_on_the_scaled_and_the_physical_model(default_result) -> None:
    """The integrator gain per V·s is recovered from a scaled model (it was off by 100×)."""
    sec = default_result.secondary
    phys = rebuilt_network(default_result)
    for net in (phys, scaled(phys), sec.network):
        got = sampled_decay_per_s(net, sec.weights, sec.gains, 1e-3, 10)
        assert got == pytest.approx(sampled_decay_per_s(phys, sec.weights, sec.gains, 1e-3, 10), rel=1e-9)


def test_the_conserved_sum_of_the_layer_states_is_projected_out(default_result) -> None:
    sec = default_result.secondary
    net = rebuilt_network(default_result)
    M = sampled_monodromy(net, sec.weights, sec.gains, 1e-3, 10)
    assert np.min(np.abs(np.linalg.eigvals(M) - 1.0)) < 1e-9  # Σξ is conserved
    E = _reduction(net.N, M.shape[0])
    assert np.allclose(E.T @ E, np.eye(E.shape[1]))
    assert np.min(np.abs(np.linalg.eigvals(E.T @ M @ E) - 1.0)) > 1e-6


def test_a_lost_period_holds_the_proportional_term_as_the_node_runs_it(default_result) -> None:
    """A link without a value of the round keeps its last difference in the proportional term
    and adds nothing to ξ; a stale neighbour's held difference is dropped. The certificate's
    lost-period map does the same: ξ held, the old usable snapshot read by the loop (the held
    differences), a new own value published."""
    from dcmg.firmware_sim.control_law import LawParams, LawState, law_kernel, local_loop, pack, step

    sec = default_result.secondary
    net = rebuilt_network(default_result)
    N = net.N
    M = lost_period(net, sec.weights, sec.gains, 1e-3, 10)
    n = M.shape[0]
    xi = slice(n - 3 * N, n - 2 * N)
    pub, use = slice(n - 2 * N, n - N), slice(n - N, n)
    assert np.allclose(M[xi, :], np.eye(n)[xi, :])  # ξ⁺ = ξ
    assert np.allclose(M[use, :], np.eye(n)[use, :])  # the old snapshot stays the usable one
    assert not np.allclose(M[: xi.start, use], 0.0)  # and the loop reads it (held differences)
    assert not np.allclose(M[pub, : n - 5 * N], 0.0)  # a new one is published
    assert not np.allclose(M, sampled_monodromy(net, sec.weights, sec.gains, 1e-3, 10))
    assert len(case_maps(net, sec.weights, sec.gains, 1e-3, 10, 3)) == 3 * 4  # corners × blocks

    # a node listening to DGs 2 and 3 with the layer's gains on both links (k_P, k_I)
    params = LawParams(48.0, 10.0, 48.5, 20.0, -0.5, -1.0, -40.0, 1.0, 0.0, 96.0, 1e-3, 2.4,
                       ((2, 1.0),), ((2, 0.5, 3.0), (3, 0.25, 2.0)), 1)  # fmt: skip
    p = pack(params)
    assert p.listen_ids == (2, 3)
    v, xi0, V, I = 0.02, 0.3, 47.5, 11.0
    lim = p.scalar_tuple[11]
    held = [0.1, -0.2]
    after = [0.0, 0.0]
    out = law_kernel.python(
        p.scalar_tuple, p.link_rows, [0.4] * 2, [False] * 2, held, 0.5, True, v, xi0, V, I, after
    )
    u_sat, u, _u_L, u_G, _phi, _y, used, v_next, xi_next = out
    alone = local_loop.python(
        p.scalar_tuple, v, V, I, min(max(xi0 - (0.5 * 0.1 + 0.25 * -0.2), -lim), lim), 0.0
    )
    assert (used, u_G, xi_next, after) == (0, 0.0, xi0, held)
    assert (u_sat, u, v_next) == (alone[0], alone[1], alone[4])

    # through step: a fresh round sets the held differences, a lost one keeps them, stale drops
    fresh = {1: 0.5, 2: 0.4, 3: 0.6}
    _first, state = step(params, LawState(v, xi0), V, I, fresh)
    assert state.held_pu == (0.5 - 0.4, 0.5 - 0.6)
    lost, kept = step(params, state, V, I, {})
    assert kept.held_pu == state.held_pu and kept.xi_V == state.xi_V
    shift = min(max(state.xi_V - (0.5 * 0.1 + 0.25 * -0.1), -lim), lim)
    assert lost.command_V == local_loop.python(p.scalar_tuple, state.integrator_Vs, V, I, shift, 0.0)[0]
    dropped, gone = step(params, state, V, I, {}, stale=[2, 3])
    assert all(d != d for d in gone.held_pu)  # NaN: nothing held
    alone = local_loop.python(p.scalar_tuple, state.integrator_Vs, V, I, min(max(state.xi_V, -lim), lim), 0.0)
    assert dropped.command_V == alone[0]


def test_the_storage_search_is_not_tried_beyond_its_size_and_proves_when_none_exists() -> None:
    """Two maps each stable whose product is not (no common storage can exist): the search
    says so with a negative margin bound; beyond MAX_STATES it is not tried, and the reason
    says so."""
    from dcmg.design import storage_search
    from dcmg.design.sampled import common_storage

    def pair(n: int) -> list[np.ndarray]:
        A = np.zeros((n, n))
        A[0, 1] = 4.0  # nilpotent, with transient growth in the identity's coordinates
        return [0.5 * np.eye(n) + A, 0.5 * np.eye(n) + A.T]  # the product's radius is 16.5

    n = storage_search.MAX_STATES + 1
    P, how = common_storage(pair(n))
    assert P is None and how == f"none (search not tried: {n} states > {n - 1})"
    found = storage_search.search(pair(2))  # (with more states s* = 0: P → singular)
    assert found.P is None and found.margin_bound < 0
    P, how = common_storage(pair(2))
    assert P is None and how.startswith("none (largest margin ≤ -")
    small = common_storage([0.5 * np.eye(3), 0.3 * np.eye(3)])
    assert small[0] is not None and small[1] == "lyapunov equation"


def test_the_storage_search_finds_what_no_own_storage_gives() -> None:
    """Three rotations-with-shear, each stable, whose own Lyapunov storages fail on the others
    but which share one (found by the search and accepted only by the eigenvalue check)."""
    from dcmg.design.sampled import _own_storage, common_storage, contraction

    rng = np.random.default_rng(3)
    maps = []
    for k in range(3):
        c, s_ = np.cos(0.4 + k), np.sin(0.4 + k)
        R = np.array([[c, -s_], [s_, c]])
        S = np.array([[1.0, 1.5 * (k - 1)], [0.0, 1.0]])
        block = 0.55 * S @ R @ np.linalg.inv(S)
        Q = np.linalg.qr(rng.standard_normal((6, 6)))[0]
        maps.append(Q.T @ np.kron(np.eye(3), block) @ Q)
    own = [_own_storage(M) for M in maps]
    assert all(P is not None and contraction(P, maps) >= 1.0 for P in own)
    P, how = common_storage(maps)
    assert how == "barrier search" and contraction(P, maps) < 1.0


def test_stale_link_timeout_follows_the_lost_frame_margin() -> None:
    assert stale_link_timeout_s(3, 10e-3) == pytest.approx(45e-3)
    assert stale_link_timeout_s(-1, 10e-3) == pytest.approx(15e-3)


def _held_through(lost_rounds: set[int], late_from: int | None = None) -> list[tuple[int, bool, bool]]:
    """(round used, difference held, neighbour stale) at every tick of a node listening to
    one neighbour whose frames of ``lost_rounds`` never come (and, from round ``late_from``
    on, come one tick after the snapshot that should use them), the gain file's stale-link
    timeout the exporter's."""
    import math

    from dcmg.contract.faults import Fault
    from dcmg.contract.gainfile import SecondaryLink, Timeouts
    from dcmg.contract.wire import Wire
    from dcmg.design.export import node_timeouts
    from dcmg.firmware_sim.gain_store import LoadResult
    from dcmg.firmware_sim.logic import NodeLogic
    from dcmg.firmware_sim.node import wire_limits
    from tests.firmware_sim.conftest import make_gains

    g = make_gains(neighbours=())
    link = SecondaryLink(node_id=2, gain_V_per_pu=0.5, gain_V_per_pu_s=5.0)
    stale_s = node_timeouts(builtin_grid()).stale_link_s
    assert stale_s == pytest.approx(stale_link_timeout_s(3, g.timing.consensus_period_s))
    timeouts = Timeouts(stale_link_s=stale_s, measurement_s=g.timeouts.measurement_s)
    g = g.model_copy(update={"secondary_neighbours": (link,), "timeouts": timeouts})
    T_s, n_c = g.timing.control_period_s, round(g.timing.consensus_period_s / g.timing.control_period_s)
    node = NodeLogic(1, wire_limits(Wire(), 1))
    node.load(LoadResult(g, Fault.NONE, ""), 0.0)
    node.on_plant_sync(True)
    seen = []
    for k in range(8 * n_c):
        now = k * T_s
        node.on_measurement(48.0, 12.8, k, now)
        seq = node.consensus_round(k)
        node.tick(now, k, node.inbox.round(seq) if seq is not None else None)
        r = k // n_c if late_from is None or k // n_c < late_from else k // n_c - 1
        if k % n_c == 0 and r not in lost_rounds and r >= 0:
            node.on_consensus(2, 0.7, r, now)
        held = node.law_state.held_pu
        seen.append(
            (k // n_c - 1, bool(held) and not math.isnan(held[0]), bool(node.faults & Fault.NEIGHBOUR_STALE))
        )
    return seen


def test_the_node_holds_a_lost_link_through_the_certified_lost_frames_and_no_longer() -> None:
    """The sampled certificate's blocks hold the proportional term through LOST_FRAMES lost
    rounds: the node does, with the exported stale-link timeout ((m + 1.5) T_c; with 3 T_c the
    third lost round was held for one tick and then dropped), and drops it beyond."""
    three = _held_through({1, 2, 3})
    assert all(held and not stale for used, held, stale in three if used >= 1)
    five = _held_through({1, 2, 3, 4, 5})
    # silent for (5 + 1) T_c: dropped from 4.5 T_c after the last frame, in the third period
    assert all(held and not stale for used, held, stale in five if 1 <= used <= 2)
    assert [(h, s) for used, h, s in five if used == 3][-1] == (False, True)
    # heard every period, but each frame one tick too late for its round: held 3 rounds, then
    # dropped (the neighbour's age alone would have held the difference for good)
    late = _held_through(set(), late_from=2)
    assert all(held and not stale for used, held, stale in late if 2 <= used <= 4)
    assert all(not held and stale for used, held, stale in late if used >= 5)


def test_envelope_back_off_halves_the_distance_from_nominal() -> None:
    env = narrowed(LoadEnvelope(impedance_min=0.0, power_min=0.0, power_max=2.0), 0.5)
    assert (env.impedance_min, env.power_min, env.power_max) == (0.5, 0.5, 1.5)


def assert_targets(result):
    """T_c 5–20 ms, T_s 0.5–1.25 × the designed one, 3 consecutive lost consensus frames."""
    sec, d = result.secondary, result.grid.design
    cert = sampled_certificate(
        rebuilt_network(result), sec.weights, sec.gains, d.control_period_s, d.consensus_period_s
    )
    assert cert.passed, [c for c in cert.cases if not c.passed]
    assert cert.lost_frames >= 3
    assert cert.T_c_range_s[0] <= 5e-3 and cert.T_c_range_s[1] >= 20e-3
    assert (
        cert.T_s_range_s[0] <= 0.5 * d.control_period_s and cert.T_s_range_s[1] >= 1.25 * d.control_period_s
    )
    return cert


def test_default_grid_keeps_the_sampled_certificate_over_the_box(default_result) -> None:
    cert = assert_targets(default_result)
    assert cert.cases[0].method in ("lyapunov equation", "barrier search")


@pytest.mark.slow
def test_generated_16_dg_grid_keeps_the_sampled_certificate_over_the_box() -> None:
    """The 16-DG grid's whole box, its design point's common storage by the barrier search over
    129 lifted states (≈ 4 GB and several minutes: opt-in)."""
    from dcmg.physics.generate import random_grid

    cert = assert_targets(run_design(random_grid(16, seed=1)))
    assert cert.cases[0].method == "barrier search"


@pytest.mark.xdist_group("generated_8dg")
def test_generated_8_dg_grid_keeps_the_sampled_certificate_over_the_box(generated_8dg) -> None:
    """The whole box on the generated 8-DG grid, the design point's one storage over the load
    corners × lost-frame blocks included (the barrier search, 66 states). Failed at T_c =
    20 ms and 1.25 T_s before the voltage loops had to hold the continuous-time loop, and at
    the design point while a lost frame dropped the layer's proportional term."""
    _, result = generated_8dg
    cert = assert_targets(result)
    assert cert.cases[0].method == "barrier search"
    assert {c.lost_frames for c in cert.cases} == {3}


@pytest.mark.parametrize("period_s", [0.5e-3, 1e-3])
def test_builtin_grid_certifies_at_the_usual_control_periods(period_s) -> None:
    from dcmg.simulation.certificate import certify

    result = run_design(with_design(builtin_grid(), control_period_s=period_s))
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()


@pytest.fixture(scope="module")
def designs_by_period():
    """run_design of the built-in grid at a control period [s], computed once per module."""
    cache: dict[float, object] = {}

    def design(period_s: float):
        if period_s not in cache:
            cache[period_s] = run_design(with_design(builtin_grid(), control_period_s=period_s))
        return cache[period_s]

    return design


@pytest.mark.parametrize("period_s", [0.05e-3, 0.1e-3, 0.2e-3, 2e-3])
def test_builtin_grid_certifies_at_fast_and_slow_control_periods(period_s, designs_by_period) -> None:
    """Issue #16: 0.05 … 2 ms. The local LMIs certify at every period (they failed at 2 ms on
    solver noise, docs/theory.md §4.3.1), and the independent certificate passes. The dead-zone
    sector is the configured θ = 0.75 at 2 ms; at 0.05–0.2 ms it is θ = 0.3, the largest that
    keeps half of ρ_V once the local supply has no consensus credit (at 0.1 ms and θ = 0.75 no
    anti-windup gain keeps ρ_V > 0 at all, docs/theory.md §4.3.2). In the default suite: in
    the slow set it failed unseen at 0.05–0.2 ms for two sessions (the gain files' fixed
    gain bounds refused the fast loops' gains, and the oracle's difference step drove their
    integrators into the VSC limit)."""
    from dcmg.simulation.certificate import certify

    result = designs_by_period(period_s)
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()
    assert result.secondary is not None
    assert result.local_options.saturation_theta == (0.75 if period_s >= 1e-3 else 0.3)
    if period_s < 2e-3:
        assert not result.warnings, result.warnings


@pytest.mark.parametrize(
    ("period_s", "consensus_s"), [(0.05e-3, 5e-3), (0.05e-3, 50e-3), (1e-3, 5e-3), (1e-3, 50e-3)]
)
def test_builtin_grid_certifies_at_the_ends_of_the_consensus_periods(period_s, consensus_s) -> None:
    """Issue #16's consensus periods 5 … 50 ms at the fastest and the default control period.
    At 0.05 ms with 50 ms (1 000 ticks a round) the layer's storage sat at −9.5e-13 of its
    LMI at unit diagonal and the certificate, rebuilding the LMI from the running code, found
    it +1.37: the designer now takes a storage only with a margin at the entries' scale
    (design/secondary.py MARGINAL_SCALED)."""
    from dcmg.simulation.certificate import certify

    result = run_design(
        with_design(builtin_grid(), control_period_s=period_s, consensus_period_s=consensus_s)
    )
    cert = certify(result, samples=5_000)
    assert cert.passed, cert.failures()
    assert result.secondary is not None


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="measured at 2 ms: the sampled loop at 1.25 T_s is unstable at the heavy end of the load envelope "
    "for every bandwidth candidate of design/envelope.py (spectral radius 1.005 … 1.11), so the voltage loops "
    "are placed for T_s alone; and no layer gains keep the sampled loop stable over the full envelope (best "
    "worst-case decay +21 1/s), so the layer backs off to a smaller envelope",
)
def test_builtin_grid_at_2ms_needs_no_back_off(designs_by_period) -> None:
    result = designs_by_period(2e-3)
    assert not result.warnings, result.warnings
