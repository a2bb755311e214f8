"""PNG figures (matplotlib, rendered to bytes): a run — voltages with references and the
certified band, per-unit currents, VSC commands with their limits and saturation, zoomed mV
panels per window — the design trade-off, and signals of a CAN log."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from dcmg.simulation.metrics import RecordedRun, window_bounds

ZOOM_COLUMNS = 5
"""Zoomed mV panels per row of the run figure."""


def run_figure(result: RecordedRun, title: str) -> bytes:
    """:func:`run_plot` as PNG bytes."""
    import matplotlib.pyplot as plt

    fig = run_plot(result, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def run_plot(result: RecordedRun, title: str):
    """The run on one page (a matplotlib Figure): PCC voltages with their references and the certified band,
    per-unit currents, VSC commands with their limits and saturation; the events marked and
    labelled on every panel; one legend for the figure; and per window between events a
    panel of V − V_ref in mV, zoomed on the settled part so mV-level regulation shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    windows = window_bounds(result)
    zoom_rows = -(-len(windows) // ZOOM_COLUMNS)
    fig = plt.figure(figsize=(13, 10 + 2.4 * zoom_rows))
    grid = fig.add_gridspec(3 + zoom_rows, ZOOM_COLUMNS, height_ratios=[2.2, 1.6, 1.6] + [1.5] * zoom_rows)
    main = [fig.add_subplot(grid[0, :])]
    main += [fig.add_subplot(grid[r, :], sharex=main[0]) for r in (1, 2)]
    _main_panels(result, main)
    for n, (a, b, label) in enumerate(windows):
        _zoom_panel(result, fig.add_subplot(grid[3 + n // ZOOM_COLUMNS, n % ZOOM_COLUMNS]), a, b, label)
    handles = {}
    for ax in main:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(
        handles.values(),
        handles.keys(),
        loc="upper center",
        bbox_to_anchor=(0.5, 0.975),
        ncol=min(6, len(handles)),
        fontsize=9,
    )
    fig.suptitle(title, y=0.995, fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    return fig


def _main_panels(result: RecordedRun, axes) -> None:
    tr = result.traces
    for i, dg in enumerate(result.grid.dg):
        colour = f"C{i % 10}"
        axes[0].plot(tr.t_s, tr.V_V[:, i], lw=0.9, color=colour, label=dg.name)
        axes[1].plot(tr.t_s, tr.per_unit[:, i], lw=0.9, color=colour)
        axes[2].plot(tr.t_s, tr.applied_V[:, i], lw=0.9, color=colour)
    for n, g in enumerate(result.gains):
        axes[0].axhline(
            g.operating_point.V_ref_V, color="k", lw=0.6, ls=":", label="V_ref" if n == 0 else None
        )
    lo, hi = result.grid.voltage.min_V, result.grid.voltage.max_V
    axes[0].axhspan(lo, hi, color="tab:green", alpha=0.15, label=f"certified band {lo:g}–{hi:g} V")
    for y in (lo, hi):
        axes[0].axhline(y, color="tab:green", lw=0.8, ls="--")
    lim = result.gains[0].limits
    for n, y in enumerate((lim.vsc_min_V, lim.vsc_max_V)):
        axes[2].axhline(y, color="tab:red", lw=0.8, ls="--", label="VSC limits" if n == 0 else None)
    _saturation(tr, axes[2])
    _events(result, axes)
    axes[0].set_ylabel("PCC voltage [V]")
    axes[1].set_ylabel("I_t / P_n [pu]")
    axes[2].set_ylabel("applied VSC voltage [V]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)


def _saturation(tr, ax) -> None:
    sat = tr.saturated.any(axis=1)
    if not sat.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, sat.astype(int), 0]))
    for n, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(
            tr.t_s[a],
            tr.t_s[min(b, tr.t_s.size - 1)],
            color="tab:red",
            alpha=0.15,
            label="a VSC saturated" if n == 0 else None,
        )


def _events(result: RecordedRun, axes) -> None:
    tr = result.traces
    ticks = sorted({k for k, _ in tr.event_ticks if k > 0})
    for n, k in enumerate(ticks):
        for ax in axes:
            ax.axvline(tr.t_s[k], color="grey", lw=0.7, ls="-.", label="scenario event" if n == 0 else None)
        axes[0].annotate(
            f"E{n + 1}",
            (tr.t_s[k], 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -12),
            textcoords="offset points",
            fontsize=8,
            color="dimgrey",
        )


def _zoom_panel(result: RecordedRun, ax, a: int, b: int, label: str) -> None:
    """V − V_ref [mV] over ticks [a, b); the y-range is the settled part's (after the first
    quarter of the window), widened to ±5 mV at least, so one transient does not hide it."""
    tr = result.traces
    V_ref = np.array([g.operating_point.V_ref_V for g in result.gains])
    err_mV = (tr.V_V[a:b] - V_ref) * 1e3
    for i in range(err_mV.shape[1]):
        ax.plot(tr.t_s[a:b], err_mV[:, i], lw=0.8, color=f"C{i % 10}")
    settled = err_mV[(b - a) // 4 :]
    lo, hi = float(np.min(settled)), float(np.max(settled))
    mid, half = (lo + hi) / 2, max(5.0, 0.6 * (hi - lo))
    ax.set_ylim(mid - half, mid + half)
    ax.axhline(0.0, color="k", lw=0.6, ls=":")
    n = len({k for k, _ in tr.event_ticks if 0 < k <= a})
    ax.set_title(("start" if n == 0 else f"after E{n}: {label}")[:48], fontsize=8)
    ax.set_xlabel("time [s]", fontsize=8)
    ax.set_ylabel("V − V_ref [mV]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def tradeoff_figure(points, no_links_spread: float) -> bytes:
    """Communication cost against γ and against the simulated sharing spread, per graph mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for graph, marker in (("soft", "o"), ("hard", "s")):
        pts = sorted(
            (p for p in points if p.graph == graph and p.certified), key=lambda p: p.communication_cost
        )
        if not pts:
            continue
        cost = [p.communication_cost for p in pts]
        ax1.plot(cost, [p.gamma for p in pts], marker=marker, label=f"{graph} graph")
        ax2.plot(cost, [100 * p.worst_spread_pu for p in pts], marker=marker, label=f"{graph} graph")
    ax2.axhline(100 * no_links_spread, color="k", ls=":", label="no communication")
    ax1.set(xlabel="communication cost", ylabel="certified γ (filtered sharing error)")
    ax2.set(xlabel="communication cost", ylabel="worst end-of-window spread [%]", yscale="log")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def signals_figure(curves: Sequence[tuple[str, str, np.ndarray, np.ndarray]], title: str) -> bytes:
    """Signals of a CAN log over simulated time: ``curves`` are (label, unit, time [s],
    values); one panel per unit, its y-axis labelled with it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units = list(dict.fromkeys(unit for _, unit, _, _ in curves))
    fig, axes = plt.subplots(len(units), 1, figsize=(10, 3 + 2.5 * len(units)), sharex=True, squeeze=False)
    for ax, unit in zip(axes[:, 0], units, strict=True):
        for label, u, t, v in curves:
            if u == unit:
                ax.plot(t, v, lw=0.8, label=label)
        names = ", ".join(dict.fromkeys(label.rsplit(".", 1)[-1] for label, u, _, _ in curves if u == unit))
        ax.set_ylabel(f"{names} [{unit}]" if unit else names)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("simulated time (PlantSync tick × control period) [s]")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
