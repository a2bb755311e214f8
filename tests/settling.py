"""What a design's certified sharing rate promises a run: the per-unit spread settles within
the windows long enough for it (used by the generated-grid scenario tests)."""

from __future__ import annotations

SETTLED_TIME_CONSTANTS = 1.5
"""A window is long enough when it lasts this many time constants 1/|decay| of the design's
slowest sampled sharing mode (e^-1.5 ≈ 0.22 of the spread an event leaves)."""
SETTLED_SPREAD = 0.01
"""Per-unit spread [pu] at the end of a long-enough window."""
MIN_LONG_WINDOWS = 2
"""Windows that must be long enough: a design whose sharing slows down does not make the
check vacuous (paper_10s has two 3 s windows: −0.5 1/s still qualifies them)."""
UNSETTLED_SPREAD = 0.05
"""Per-unit spread [pu] at the end of any window (a 1 s window after a 10 A step)."""


def assert_sharing_settles(metrics, decay_per_s: float) -> None:
    """Every window of ``metrics`` ends with the spread under :data:`UNSETTLED_SPREAD`, and
    under :data:`SETTLED_SPREAD` when it lasts :data:`SETTLED_TIME_CONSTANTS` time constants
    of ``decay_per_s`` (the design's sampled sharing decay [1/s], < 0), the mean voltage
    within 0.1 % of 48 V."""
    assert decay_per_s < 0.0, decay_per_s
    long_windows = [
        w for w in metrics.windows if (w.end_s - w.start_s) * -decay_per_s >= SETTLED_TIME_CONSTANTS
    ]
    assert len(long_windows) >= MIN_LONG_WINDOWS, (decay_per_s, len(long_windows))
    for w in metrics.windows:
        long_enough = w in long_windows
        limit = SETTLED_SPREAD if long_enough else UNSETTLED_SPREAD
        assert w.sharing_spread < limit, (w.label, w.sharing_spread, limit)
        assert w.mean_voltage_error < 0.001 * 48.0, w.label
