"""The run plot: three panels in the style of the paper's Figures 4 to 8.

(a) trajectories of the agents and the target, obstacles drawn at a few instants;
(b) inter-agent distances over time (every pair up to 10 agents, else the minimum and a
    percentile band); (c) agent-obstacle clearance over time (per agent up to 10, else the
    minimum). Rendered off-screen (Agg) to a PNG.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from guidance.offline.analysis import RunSeries, clearances  # noqa: E402

__all__ = ["plot_run"]

_FEW = 10


def _nearest_neighbour(q: np.ndarray) -> np.ndarray:
    ok = np.all(np.isfinite(q), axis=1)
    out = np.full(q.shape[0], np.nan)
    if ok.sum() >= 2:
        d, _ = cKDTree(q[ok]).query(q[ok], k=2)
        out[ok] = d[:, 1]
    return out


def plot_run(series: RunSeries, out: str | Path, title: str = "", r: float | None = None,
             rho0: float | None = None) -> Path:
    """Write the three-panel PNG of a run to ``out``; ``r`` and ``rho0`` draw reference lines."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n, m = len(series.ids), series.obstacles.shape[1]
    fig, (ax_xy, ax_d, ax_c) = plt.subplots(1, 3, figsize=(17, 5.2), constrained_layout=True)
    t = series.t

    # (a) trajectories: x north is drawn up, y east to the right, as on a map.
    cmap = plt.get_cmap("tab10" if n <= _FEW else "viridis")
    for j in range(n):
        colour = cmap(j % 10) if n <= _FEW else cmap(j / max(n - 1, 1))
        q = series.positions[:, j, :]
        ax_xy.plot(q[:, 1], q[:, 0], color=colour, lw=1.2 if n <= _FEW else 0.5,
                   label=f"UAV {series.ids[j]}" if n <= _FEW else None)
        ax_xy.plot(q[0, 1], q[0, 0], "o", color=colour, ms=4 if n <= _FEW else 1.5)
    ax_xy.plot(series.target[:, 1], series.target[:, 0], "k--", lw=1.5, label="target")
    ax_xy.plot(series.target[-1, 1], series.target[-1, 0], "k*", ms=10)
    if m:
        instants = np.unique(np.linspace(0, t.size - 1, 5).astype(int))
        for a, i in enumerate(instants):
            alpha = 0.25 + 0.6 * a / max(len(instants) - 1, 1)
            for k in range(m):
                x, y, _, _, rad = series.obstacles[i, k]
                if np.isfinite([x, y, rad]).all():
                    ax_xy.add_patch(Circle((y, x), rad, color="tab:red", alpha=alpha * 0.5, lw=0))
                    if a == len(instants) - 1:
                        ax_xy.annotate(f"{series.obstacle_names[k]} t={t[i]:.1f}s", (y, x), fontsize=7, ha="center")
        ax_xy.plot([], [], "o", color="tab:red", alpha=0.5, label="obstacle (5 instants)")
    ax_xy.set_xlabel("y east (m)")
    ax_xy.set_ylabel("x north (m)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.grid(True, alpha=0.3)
    ax_xy.legend(fontsize=7, loc="best")
    ax_xy.set_title("(a) trajectories")

    # (b) inter-agent distances
    if 2 <= n <= _FEW:
        for i, j in combinations(range(n), 2):
            d = np.hypot(*(series.positions[:, i, :] - series.positions[:, j, :]).T)
            ax_d.plot(t, d, lw=1, label=f"d{series.ids[i]},{series.ids[j]}")
    elif n > _FEW:
        nn = np.array([_nearest_neighbour(series.positions[i]) for i in range(t.size)])
        ax_d.fill_between(t, np.nanpercentile(nn, 5, axis=1), np.nanpercentile(nn, 95, axis=1), alpha=0.3,
                          label="nearest neighbour, 5-95 %")
        ax_d.plot(t, np.nanmedian(nn, axis=1), lw=1, label="nearest neighbour, median")
        ax_d.plot(t, np.nanmin(nn, axis=1), "k", lw=1.2, label="minimum over all pairs")
    if r is not None:
        ax_d.axhline(r, color="grey", ls=":", label=f"r = {r:g} m")
    ax_d.axhline(0, color="k", lw=0.5)
    ax_d.set_xlabel("time (s)")
    ax_d.set_ylabel("inter-agent distance (m)")
    ax_d.grid(True, alpha=0.3)
    ax_d.legend(fontsize=7)
    ax_d.set_title("(b) distances between agents")

    # (c) agent-obstacle clearance
    if m:
        c = np.array([np.min(clearances(series.positions[i], series.obstacles[i]), axis=1) for i in range(t.size)])
        if n <= _FEW:
            for j in range(n):
                ax_c.plot(t, c[:, j], lw=1, label=f"UAV {series.ids[j]}")
        else:
            ax_c.plot(t, np.nanmin(c, axis=1), "k", lw=1.2, label="minimum over agents")
        if rho0 is not None:
            ax_c.axhline(rho0, color="grey", ls=":", label=f"rho0 = {rho0:g} m")
        ax_c.axhline(0, color="tab:red", lw=0.8, label="obstacle surface")
        ax_c.legend(fontsize=7)
    else:
        ax_c.text(0.5, 0.5, "no obstacle", transform=ax_c.transAxes, ha="center", va="center")
    ax_c.set_xlabel("time (s)")
    ax_c.set_ylabel("clearance to obstacle surface (m)")
    ax_c.grid(True, alpha=0.3)
    ax_c.set_title("(c) distances between agents and obstacles")

    if title:
        fig.suptitle(title)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
