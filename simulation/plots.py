"""PNG figures of a run: voltages with references, per-unit currents, VSC commands with
their limits and saturation intervals shaded (matplotlib, rendered to bytes)."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from dcmg.simulation.metrics import RecordedRun


def run_figure(result: RecordedRun, title: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.traces
    names = [d.name for d in result.grid.dg]
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True)
    for i, name in enumerate(names):
        axes[0].plot(tr.t_s, tr.V_V[:, i], lw=0.9, label=name)
        axes[1].plot(tr.t_s, tr.per_unit[:, i], lw=0.9, label=name)
        axes[2].plot(tr.t_s, tr.applied_V[:, i], lw=0.9, label=name)
    for g in result.gains:
        axes[0].axhline(g.operating_point.V_ref_V, color="k", lw=0.5, ls=":")
    lo, hi = result.grid.voltage.min_V, result.grid.voltage.max_V
    axes[0].axhspan(lo, hi, color="tab:green", alpha=0.06, label="certified band")
    lim = result.gains[0].limits
    for y in (lim.vsc_min_V, lim.vsc_max_V):
        axes[2].axhline(y, color="tab:red", lw=0.8, ls="--")
    sat = tr.saturated.any(axis=1)
    if sat.any():
        edges = np.flatnonzero(np.diff(np.r_[0, sat.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            axes[2].axvspan(tr.t_s[a], tr.t_s[min(b, tr.t_s.size - 1)], color="tab:red", alpha=0.15)
    for k, _e in tr.event_ticks:
        for ax in axes:
            ax.axvline(tr.t_s[k], color="grey", lw=0.5)
    axes[0].set_ylabel("PCC voltage [V]")
    axes[1].set_ylabel("I_t / P_n [pu]")
    axes[2].set_ylabel("applied VSC voltage [V]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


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
        ax.set_ylabel(f"[{unit}]" if unit else "value")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("simulated time (PlantSync tick × control period) [s]")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
