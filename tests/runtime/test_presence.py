"""The lockstep plant's account of absent nodes."""

from __future__ import annotations

from dcmg.runtime.presence import Absence, Presence


def test_a_silent_node_is_absent_until_it_answers_again_and_a_late_command_brings_back_the_wait():
    p = Presence((1, 2))
    assert not p.complete({0})
    p.update(0, {0})  # node 2 silent for a whole wait: absent
    assert p.complete({0})  # the plant no longer waits for it
    p.heard(1)  # a late command of node 2 during tick 1
    p.update(1, {0})
    assert not p.complete({0})  # tick 2 waits for node 2 again
    p.update(2, {0, 1})
    assert p.absences() == [Absence(2, 0, 2)] and p.missed == [0, 2]


def test_an_absence_without_return_is_open_to_the_end():
    p = Presence((1, 2, 3))
    p.update(0, {0, 1, 2})
    p.update(1, {0, 2})
    p.update(2, {0, 2})
    assert p.report() == {"missed_by_node": {"1": 0, "2": 2, "3": 0}, "absences": [[2, 1, None]]}
