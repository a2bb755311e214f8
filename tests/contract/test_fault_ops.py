"""Fault's fast & and | give what enum.IntFlag's own operators give, member for member."""

from __future__ import annotations

import enum

import pytest

from dcmg.contract.faults import FATAL, Fault

ALL = (1 << len(Fault.__members__)) - 1  # every flag (NONE counts for the missing top bit)


def test_and_or_are_enums_own_on_every_combination():
    masks = [Fault.NONE, FATAL, Fault.NEIGHBOUR_STALE, ~Fault.MEAS_TIMEOUT, *Fault]
    for value in range(ALL + 1):
        f = Fault(value)
        for m in masks:
            for ours, theirs in (
                (f & m, enum.Flag.__and__(f, m)),
                (f | m, enum.Flag.__or__(f, m)),
                (f & int(m), enum.Flag.__and__(f, int(m))),
                (int(m) | f, enum.Flag.__or__(f, int(m))),
            ):
                assert type(ours) is Fault and ours is theirs, (value, m)


def test_a_non_integer_is_refused():
    with pytest.raises(TypeError, match="unsupported operand"):
        _ = Fault.INTERNAL & 1.5
