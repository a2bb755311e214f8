"""Exact percentiles of more values than memory should hold, in a few passes over them.

:func:`percentiles` gives what ``np.percentile(values, q)`` (method ``linear``) gives for
all the values together, bit for bit, while it holds one batch and a histogram of
:data:`DIGIT_BITS` bits at a time: radix selection on the float64 bit patterns (mapped to
unsigned integers that sort as the floats do), :data:`DIGIT_BITS` bits a pass, so four
passes over the batches find every order statistic it needs exactly. No sampling, no
bucket approximation: the p99 of an hour's command latencies is the p99 of all of them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np

DIGIT_BITS = 16
"""Bits of the 64-bit key resolved per pass (a histogram of 2¹⁶ counts, 512 KiB)."""
_PASSES = 64 // DIGIT_BITS
_SIGN = np.uint64(1 << 63)


def sort_keys(values: np.ndarray) -> np.ndarray:
    """uint64 keys of float64 ``values`` that sort as the values do (NaN excluded)."""
    bits = np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)
    return np.where(bits & _SIGN, ~bits, bits | _SIGN)


def from_keys(keys: np.ndarray) -> np.ndarray:
    """The float64 values of :func:`sort_keys`'s keys."""
    keys = np.asarray(keys, dtype=np.uint64)
    return np.where(keys & _SIGN, keys & ~_SIGN, ~keys).view(np.float64)


def _digit_counts(batches: Iterable[np.ndarray], prefixes: Sequence[int], level: int) -> np.ndarray:
    """For each prefix (the key's top ``level`` digits): how many keys below it have each
    next digit; one pass over the batches."""
    shift = np.uint64(64 - DIGIT_BITS * (level + 1))
    counts = np.zeros((len(prefixes), 1 << DIGIT_BITS), dtype=np.int64)
    mask = np.uint64((1 << DIGIT_BITS) - 1)
    for batch in batches:
        keys = sort_keys(batch)
        digits = (keys >> shift) & mask
        top = keys >> (shift + np.uint64(DIGIT_BITS)) if level else np.zeros_like(keys)
        for i, prefix in enumerate(prefixes):
            counts[i] += np.bincount(digits[top == np.uint64(prefix)], minlength=1 << DIGIT_BITS)
    return counts


def order_statistics(batches: Callable[[], Iterable[np.ndarray]], ranks: Sequence[int]) -> list[float]:
    """The ``ranks``-th smallest values (0-based) of all the values ``batches()`` gives
    (called once a pass: it must give the same values each time; no NaN)."""
    prefixes, rest = [0] * len(ranks), list(ranks)
    for level in range(_PASSES):
        counts = _digit_counts(batches(), sorted(set(prefixes)), level)
        rows = {p: i for i, p in enumerate(sorted(set(prefixes)))}
        for r, prefix in enumerate(prefixes):
            below = np.cumsum(counts[rows[prefix]])
            digit = int(np.searchsorted(below, rest[r], side="right"))
            rest[r] -= int(below[digit - 1]) if digit else 0
            prefixes[r] = (prefix << DIGIT_BITS) | digit
    return [float(v) for v in from_keys(np.array(prefixes, dtype=np.uint64))]


def count_and_max(batches: Iterable[np.ndarray]) -> tuple[int, float]:
    """How many values and the largest (NaN if none); one pass."""
    n, top = 0, -math.inf
    for batch in batches:
        if batch.size:
            n, top = n + batch.size, max(top, float(batch.max()))
    return n, top if n else math.nan


def percentiles(batches: Callable[[], Iterable[np.ndarray]], q: Sequence[float]) -> list[float]:
    """``np.percentile(all values, q)`` (linear interpolation) of the values ``batches()``
    gives, NaN for each without values; five passes over them."""
    n, _ = count_and_max(batches())
    if not n:
        return [math.nan] * len(q)
    index = (n - 1) * np.true_divide(np.asarray(q, dtype=float), 100)
    below = np.floor(index).astype(np.int64)
    above = np.minimum(below + 1, n - 1)
    wanted = sorted({*below.tolist(), *above.tolist()})
    value = dict(zip(wanted, order_statistics(batches, wanted), strict=True))
    return [_lerp(value[lo], value[hi], t) for lo, hi, t in zip(below, above, index - below, strict=True)]


def _lerp(a: float, b: float, t: float) -> float:
    """numpy's ``_lerp`` (``lib/_function_base_impl.py``), so the result is its bit for bit."""
    a, b, t = np.float64(a), np.float64(b), np.float64(t)
    diff = b - a
    return float(b - diff * (1 - t) if t >= 0.5 else a + diff * t)
