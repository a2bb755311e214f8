"""A per-tick column that grows in one numpy array: a long run keeps 8 bytes per value, not
a Python object per row (an hour at 1 kHz is 3.6 million rows)."""

from __future__ import annotations

import numpy as np

FIRST_ROWS = 1024


class Column:
    """Rows of one quantity (each row the same shape), appended one tick at a time.

    Capacity doubles when full, so appending is amortised O(1) and the array is at most
    twice the data. ``np.asarray(column)`` is the rows so far; ``del column[n:]`` cuts it.
    """

    def __init__(self, dtype: type = float) -> None:
        self.dtype = np.dtype(dtype)
        self._rows: np.ndarray | None = None
        self._n = 0
        self._first_rows = FIRST_ROWS

    def reserve(self, rows: int) -> None:
        """Room for ``rows`` rows before the first append (a run that knows its length):
        the array is allocated once, and its pages are touched only as rows are written, so
        the resident memory grows by the rows' bytes and never in a doubling step."""
        if self._rows is None:
            self._first_rows = max(FIRST_ROWS, rows)

    @property
    def capacity(self) -> int:
        """Rows the allocated array holds (0 before the first append)."""
        return 0 if self._rows is None else len(self._rows)

    def append(self, row) -> None:
        values = np.asarray(row, dtype=self.dtype)
        if self._rows is None:
            self._rows = np.empty((self._first_rows, *values.shape), dtype=self.dtype)
        elif self._n == len(self._rows):
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
        self._rows[self._n] = values
        self._n += 1

    def __getitem__(self, k: int) -> np.ndarray:
        """Row ``k`` (negative from the end), as the column holds it."""
        if not -self._n <= k < self._n:
            raise IndexError(f"row {k} of a column of {self._n}")
        return self._rows[k % self._n]

    def __len__(self) -> int:
        return self._n

    def __delitem__(self, cut: slice) -> None:
        if not isinstance(cut, slice) or cut.stop is not None or cut.step is not None:
            raise TypeError(f"a column is cut with del column[n:], found {cut!r}")
        self._n = min(self._n, max(0, cut.start or 0))

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        rows = np.empty((0,), dtype=self.dtype) if self._rows is None else self._rows[: self._n].copy()
        return rows if dtype is None else rows.astype(dtype)
