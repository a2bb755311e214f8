"""PNG figures of a run: voltages with references, per-unit currents, VSC commands with
their limits and saturation intervals shaded (matplotlib, rendered to bytes)."""

from __future__ import annotations

import io

import numpy as np

from dcmg.simulation import SimResult


def run_figure(result: SimResult, title: str) -> bytes:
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
