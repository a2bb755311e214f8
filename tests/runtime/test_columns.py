"""The plant's per-tick columns: numpy rows that grow, cut and read back exactly."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dcmg.runtime.columns import FIRST_ROWS, Column


@given(st.integers(0, 3 * FIRST_ROWS), st.integers(1, 5))
def test_rows_read_back_in_order_across_growth(n, width):
    rows = np.arange(n * width, dtype=float).reshape(n, width)
    column = Column()
    for r in rows:
        column.append(r)
    assert len(column) == n and bool(column) == (n > 0)
    got = np.asarray(column)
    assert got.size == 0 if n == 0 else np.array_equal(got, rows)


def test_a_cut_keeps_the_first_rows_and_appends_after_them():
    column = Column(bool)
    for k in range(10):
        column.append([k % 2 == 0, True])
    del column[4:]
    column.append([False, False])
    assert np.asarray(column).tolist() == [
        [True, True],
        [False, True],
        [True, True],
        [False, True],
        [False, False],
    ]
    with pytest.raises(TypeError, match="del column"):
        del column[1]


def test_a_reserved_column_is_allocated_once_for_the_run_and_still_grows_beyond_it():
    ticks = 5 * FIRST_ROWS + 3  # a run's length, as the plant knows it at the start
    column = Column()
    column.reserve(ticks)
    capacities = set()
    for k in range(ticks):
        column.append([k, -k])
        capacities.add(column.capacity)
    assert capacities == {ticks}  # one allocation: no doubling step in the resident memory
    column.append([0, 0])
    assert column.capacity == 2 * ticks and len(column) == ticks + 1
    assert np.asarray(column)[ticks - 1].tolist() == [ticks - 1, -(ticks - 1)]
