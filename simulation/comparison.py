"""The side-by-side table of ``dcmg compare``: one row of headline metrics per controller run.

Pure formatting of :class:`~dcmg.simulation.metrics.RunMetrics`, shared by the command and by
the test that keeps the README's copy of the table in step with what the command prints.
"""

from __future__ import annotations

from dcmg.simulation.metrics import RunMetrics
from dcmg.simulation.reference import CONTROLLERS

#: (controller, sharing, label) of every run of ``dcmg compare``, in table order.
COMPARED_RUNS: tuple[tuple[str, str, str], ...] = (
    *((c, "design", c) for c in CONTROLLERS),
    ("proposed", "none", "proposed-no-sharing"),
    ("proposed", "redispatch", "proposed-redispatch"),
)

HEADER = (
    "| controller | worst steady err [V] | worst end-of-window spread [pu] | final spread [pu] "
    "| max peak dev [V] | max peak ∫ [V·s] | sat [s] |\n|---|---|---|---|---|---|---|"
)


def comparison_row(label: str, metrics: RunMetrics) -> str:
    """One table row: worst steady-state error [V], worst and final per-unit spread, largest
    peak deviation [V], largest integrator peak [V·s] and total saturated time [s] of all DGs."""
    dgs = [d for w in metrics.windows for d in w.dgs]
    peak = max(d.peak_deviation_V for d in dgs)
    integ = max(d.peak_integrator_Vs for d in dgs)
    sat = sum(d.saturated_s for d in dgs)
    worst_spread = max(w.sharing_spread for w in metrics.windows)
    return (
        f"| {label} | {metrics.worst_steady_error_V():.4f} | {worst_spread:.4f} "
        f"| {metrics.final_sharing_spread():.4f} | {peak:.3f} | {integ:.4f} | {sat:.3f} |"
    )


def comparison_table(rows: list[str]) -> str:
    """The markdown table of ``rows`` under :data:`HEADER`."""
    return "\n".join([HEADER, *rows]) + "\n"
