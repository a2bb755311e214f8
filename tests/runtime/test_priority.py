"""Real-time scheduling of the tick loops (dcmg.runtime.priority)."""

from __future__ import annotations

import os
import threading

import pytest

from dcmg.runtime.priority import PriorityRefused, check_priority, realtime_priority

linux = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="SCHED_FIFO is Linux's")


@pytest.mark.parametrize("priority", [0, 100, -3])
def test_a_priority_outside_fifo_s_range_is_refused_by_name(priority):
    with pytest.raises(
        PriorityRefused, match=rf"--rt-priority: expected 1 … 99 \(SCHED_FIFO\), found {priority}"
    ):
        check_priority(priority)


def test_no_priority_changes_nothing():
    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    with realtime_priority(None):
        assert (os.sched_getscheduler(0) if before is not None else None) == before


@linux
def test_inside_the_loop_runs_at_fifo_and_after_it_as_before_or_the_refusal_says_how_to_allow_it():
    """Run on a thread of its own: the policy is the calling thread's (the hub sets it per
    bus thread), and a failure here cannot leave the test process at FIFO."""
    seen: dict[str, object] = {}

    def probe():
        before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        try:
            with realtime_priority(7):
                seen["inside"] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        except PriorityRefused as exc:
            seen["refused"] = str(exc)
        seen["before"], seen["after"] = (
            before,
            (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority),
        )

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    assert seen["after"] == seen["before"]
    if "refused" in seen:
        assert "CAP_SYS_NICE" in seen["refused"] and "ulimit -r" in seen["refused"]
    else:
        assert seen["inside"] == (os.SCHED_FIFO, 7)
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the test process itself never changed


def test_a_run_s_priorities_must_all_fit_below_99():
    """dcmg up --rt-priority N puts the plant at N + 2: N = 98 cannot be given."""
    with pytest.raises(PriorityRefused, match=r"expected 1 … 97 \(SCHED_FIFO\), found 98"):
        check_priority(98, 100)


@linux
@pytest.mark.parametrize("priority", [0, 100])
def test_a_node_or_plant_given_a_priority_out_of_range_is_refused_by_name_not_by_the_os(priority):
    """dcmg node / dcmg plant go straight to realtime_priority (no launcher check first)."""
    refused = pytest.raises(PriorityRefused, match=rf"expected 1 … 99 \(SCHED_FIFO\), found {priority}")
    with refused, realtime_priority(priority):
        pass
