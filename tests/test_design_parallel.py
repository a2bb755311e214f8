"""The designer's side-by-side solves (dcmg.design.parallel): results in order, the same
bit for bit as one after the other, early stops that cancel, errors where they belong."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dcmg.design import parallel
from dcmg.design.secondary import envelope_decays_per_s, robust_periods
from dcmg.errors import EnvironmentSettingError


def test_results_come_in_the_order_of_the_items(monkeypatch):
    monkeypatch.setenv(parallel.ENV, "3")
    threads: set[str] = set()
    gate = threading.Barrier(2, timeout=30)

    def slow_first(x: int) -> int:
        threads.add(threading.current_thread().name)
        if x < 2:  # the first two run at once or the barrier breaks
            gate.wait()
        return x * x

    assert list(parallel.ordered(slow_first, range(7))) == [x * x for x in range(7)]
    assert len(threads) >= 2 and threading.current_thread().name not in threads


def test_an_error_is_raised_where_its_result_would_be(monkeypatch):
    monkeypatch.setenv(parallel.ENV, "2")

    def fn(x: int) -> int:
        if x == 3:
            raise ValueError("three")
        return x

    seen = []
    with pytest.raises(ValueError, match="three"):
        for v in parallel.ordered(fn, range(10)):
            seen.append(v)
    assert seen == [0, 1, 2]


def test_closing_early_cancels_what_has_not_started(monkeypatch):
    monkeypatch.setenv(parallel.ENV, "2")
    started: list[int] = []
    lock = threading.Lock()

    def fn(x: int) -> int:
        with lock:
            started.append(x)
        return x

    results = parallel.ordered(fn, range(1000))
    assert next(results) == 0
    results.close()
    assert max(started) < 10  # a few ahead at most, never the whole list


def test_a_bad_worker_count_names_the_variable(monkeypatch):
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(parallel.ENV, bad)
        with pytest.raises(EnvironmentSettingError, match=f"{parallel.ENV}.*found '{bad}'"):
            parallel.workers()


@pytest.mark.xdist_group("generated_8dg")
def test_the_gain_fit_decays_are_the_same_with_one_worker_or_two(generated_8dg_layer, monkeypatch):
    """envelope_decays_per_s over every load corner and the robust periods: one worker and
    two give the same floats (each task is pure; only the order of computing differs)."""
    r, net, T_s, n_c = generated_8dg_layer
    sec = r.secondary
    periods = robust_periods(T_s, r.grid.design.consensus_period_s)
    periods = (*periods, (T_s, n_c), periods[0])  # repeated pairs (T_c = 5 ms repeats one)
    assert net.n >= parallel.POOL_FROM_STATES  # a loop the pool serves
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv(parallel.ENV, n)
        memo: dict = {}
        out[n] = (envelope_decays_per_s(net, sec.weights, sec.gains, T_s, n_c, periods, memo=memo), memo)
    assert out["1"][0] == out["2"][0] and np.isfinite(out["1"][0][0])
    assert out["1"][1].keys() == out["2"][1].keys()
    for key, value in out["1"][1].items():
        other = out["2"][1][key]
        assert (value == other) if isinstance(value, float) else value.slowest_per_s == other.slowest_per_s


@pytest.mark.xdist_group("generated_8dg")
def test_the_layer_certificate_is_the_same_with_one_worker_or_two_and_without_the_screen(
    generated_8dg, monkeypatch
):
    """certify_storage on the 8-DG design's layer (a loop the pool serves): the storage,
    multipliers, γ² and θ come out identical with one worker, with two, and with the
    frequency screen switched off; and the pooled scans leave the process's warning
    filters as they were (``warnings.catch_warnings`` in a task would not)."""
    import warnings

    from dcmg.design import secondary

    _, r = generated_8dg
    sec = r.secondary
    net, a = sec.network, sec.weights
    thetas = (0.75, *secondary.THETA_LADDER)
    assert net.n >= parallel.POOL_FROM_STATES
    filters = list(warnings.filters)
    runs = {}
    for name, workers, screened in (("one", "1", True), ("two", "2", True), ("unscreened", "2", False)):
        monkeypatch.setenv(parallel.ENV, workers)
        if not screened:
            monkeypatch.setattr(secondary.FrequencyScreen, "refutes", lambda self, *args: False)  # noqa: ARG005
        runs[name] = secondary.certify_storage(net, a, thetas)
    assert warnings.filters == filters
    (P, lam, tau, g), theta = runs["one"]
    for other in ("two", "unscreened"):
        (P2, lam2, tau2, g2), theta2 = runs[other]
        assert theta2 == theta and g2 == g
        np.testing.assert_array_equal(P2, P)
        np.testing.assert_array_equal(lam2, lam)
        np.testing.assert_array_equal(tau2, tau)
