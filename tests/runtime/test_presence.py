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


def _many_spans(p: Presence, ticks: int) -> None:
    """Node 2 misses every third tick: a span of one tick each time it answers again."""
    for k in range(ticks):
        p.update(k, {0} if k % 3 == 0 else {0, 1})


def test_spooled_spans_report_what_the_list_held_and_the_spool_goes_at_close(tmp_path):
    """Real time closes a span at every late command (hundreds a second): spooled, the
    plant holds one chunk of them; the report is the same."""
    path = tmp_path / "plant_absences.spool"
    in_ram, spooled = Presence((1, 2)), Presence((1, 2), path)
    for p in (in_ram, spooled):
        _many_spans(p, 3 * 1024 * 3 + 7)  # three chunks of spans, a partial one, the last open
    assert spooled.spans == [] and spooled.report() == in_ram.report()
    assert len(in_ram.absences()) > 3 * 1024  # over three chunks
    spooled.close()
    assert not path.exists()


def test_a_restarted_plant_sets_aside_the_absences_its_predecessor_left(tmp_path):
    path = tmp_path / "plant_absences.spool"
    first = Presence((1, 2), path)
    _many_spans(first, 10)
    second = Presence((1, 2), path)
    assert (first.kept, second.kept) == (None, tmp_path / "plant_absences.spool.1")
