"""The run plot: four panels in the style of the paper's Figures 4 to 8.

(a) trajectories of the agents and the target, obstacles drawn at a few instants;
(a') a zoom on the agents around the closest approaches: the tracks, the agents where the
    minimum separation happened and the obstacle where the minimum clearance happened
    (both marked in every panel, from the analysis's exact track minima);
(b) inter-agent distances over time (every pair up to 10 agents, else the minimum and a
    percentile band); (c) agent-obstacle clearance over time (per agent up to 10, else the
    minimum). Rendered off-screen (Agg) to a PNG.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from guidance.offline.analysis import (  # noqa: E402
    Extreme,
    RunSeries,
    clearances,
    track_min_clearance,
    track_min_separation,
)

__all__ = ["plot_run", "run_figure"]

_FEW = 10


def _nearest_neighbour(q: np.ndarray) -> np.ndarray:
    ok = np.all(np.isfinite(q), axis=1)
    out = np.full(q.shape[0], np.nan)
    if ok.sum() >= 2:
        d, _ = cKDTree(q[ok]).query(q[ok], k=2)
        out[ok] = d[:, 1]
    return out


def _draw_tracks(ax, series: RunSeries, instants: np.ndarray, legend: bool) -> None:
    n, m, t = len(series.ids), series.obstacles.shape[1], series.t
    cmap = plt.get_cmap("tab10" if n <= _FEW else "viridis")
    for j in range(n):
        colour = cmap(j % 10) if n <= _FEW else cmap(j / max(n - 1, 1))
        q = series.positions[:, j, :]
        ax.plot(q[:, 1], q[:, 0], color=colour, lw=1.2 if n <= _FEW else 0.5,
                label=f"UAV {series.ids[j]}" if n <= _FEW and legend else None)
        ax.plot(q[0, 1], q[0, 0], "o", color=colour, ms=4 if n <= _FEW else 1.5)
    ax.plot(series.target[:, 1], series.target[:, 0], "k--", lw=1.5, label="target" if legend else None)
    ax.plot(series.target[-1, 1], series.target[-1, 0], "k*", ms=10)
    for a, i in enumerate(instants):
        alpha = 0.25 + 0.6 * a / max(len(instants) - 1, 1)
        for k in range(m):
            x, y, _, _, rad = series.obstacles[i, k]
            if np.isfinite([x, y, rad]).all():
                ax.add_patch(Circle((y, x), rad, color="tab:red", alpha=alpha * 0.5, lw=0))
                if legend and a == len(instants) - 1:
                    ax.annotate(f"{series.obstacle_names[k]} t={t[i]:.1f}s", (y, x), fontsize=7, ha="center")
    if m and legend:
        ax.plot([], [], "o", color="tab:red", alpha=0.5, label=f"obstacle ({len(instants)} instants)")


def _mark(ax, sep: Extreme | None, clr: Extreme | None) -> None:
    """Where the minimum separation and the minimum clearance happened (map axes: y east, x north)."""
    if sep is not None:
        ax.plot(sep.y, sep.x, "kX", ms=9, mfc="gold", label=f"min separation {sep.value:.3f} m, t={sep.t:.2f} s")
    if clr is not None:
        ax.plot(clr.y, clr.x, "kD", ms=7, mfc="tab:red", label=f"min clearance {clr.value:.3f} m, t={clr.t:.2f} s")


def _at(series: RunSeries, values: np.ndarray, when: float) -> np.ndarray:
    """values (K, C) on the series' time axis, linearly interpolated at ``when``."""
    return np.array([np.interp(when, series.t, values[:, c]) for c in range(values.shape[1])])


def plot_run(series: RunSeries, out: str | Path, title: str = "", r: float | None = None,
             rho0: float | None = None) -> Path:
    """Write the four-panel PNG of a run to ``out``; ``r`` and ``rho0`` draw reference lines."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = run_figure(series, title, r, rho0)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_figure(series: RunSeries, title: str = "", r: float | None = None,
               rho0: float | None = None) -> matplotlib.figure.Figure:
    """The four-panel figure of a run (the caller saves and closes it)."""
    n, m = len(series.ids), series.obstacles.shape[1]
    fig, axes = plt.subplots(2, 2, figsize=(15, 11))
    # Fixed margins: the constrained layout engine took 0.7 of the 1.6 s a PNG took to write.
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.05, top=0.94, wspace=0.15, hspace=0.15)
    (ax_xy, ax_zoom), (ax_d, ax_c) = axes
    t = series.t
    sep, clr = track_min_separation(series), track_min_clearance(series)

    # (a) trajectories: x north is drawn up, y east to the right, as on a map.
    instants = np.unique(np.linspace(0, t.size - 1, 5).astype(int)) if m and t.size else np.zeros(0, dtype=int)
    _draw_tracks(ax_xy, series, instants, legend=True)
    _mark(ax_xy, sep, clr)
    ax_xy.set_xlabel("y east (m)")
    ax_xy.set_ylabel("x north (m)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.grid(True, alpha=0.3)
    ax_xy.legend(fontsize=7, loc="best")
    ax_xy.set_title("(a) trajectories")

    # (a') zoom on the agents around the closest approaches
    _draw_tracks(ax_zoom, series, np.zeros(0, dtype=int), legend=False)
    events = [e for e in (sep, clr) if e is not None and np.isfinite([e.x, e.y]).all()]
    if sep is not None and np.isfinite([sep.x, sep.y]).all():
        q_at = _at(series, series.positions.reshape(t.size, -1), sep.t).reshape(-1, 2)
        ax_zoom.plot(q_at[:, 1], q_at[:, 0], "o", color="k", mfc="none", ms=6, label=f"agents at t={sep.t:.2f} s")
    if clr is not None and np.isfinite([clr.x, clr.y]).all():
        o = series.obstacle_names.index(clr.obstacle) if clr.obstacle in series.obstacle_names else 0
        ox, oy, _, _, rad = _at(series, series.obstacles[:, o, :], clr.t)
        if np.isfinite([ox, oy, rad]).all():
            ax_zoom.add_patch(Circle((oy, ox), rad, color="tab:red", alpha=0.35, lw=0,
                                     label=f"{clr.obstacle} at t={clr.t:.2f} s"))
    _mark(ax_zoom, sep, clr)
    finite = series.positions[np.all(np.isfinite(series.positions), axis=2)]
    if events:
        pts = np.array([(e.x, e.y) for e in events])
        half = max(3.0 * (r or 0.0), 0.5 * float(np.ptp(pts, axis=0).max()) + 2.0 * (r or 0.1))
        centre = pts.mean(axis=0)
        ax_zoom.set_xlim(centre[1] - half, centre[1] + half)
        ax_zoom.set_ylim(centre[0] - half, centre[0] + half)
        ax_zoom.set_aspect("equal", adjustable="box")
    elif finite.size:
        pad = 0.05 * float(np.ptp(finite, axis=0).max()) + (r or 0.0)
        ax_zoom.set_xlim(finite[:, 1].min() - pad, finite[:, 1].max() + pad)
        ax_zoom.set_ylim(finite[:, 0].min() - pad, finite[:, 0].max() + pad)
        ax_zoom.set_aspect("equal", adjustable="datalim")
    ax_zoom.set_xlabel("y east (m)")
    ax_zoom.set_ylabel("x north (m)")
    ax_zoom.grid(True, alpha=0.3)
    if events:
        ax_zoom.legend(fontsize=7, loc="best")
    ax_zoom.set_title("(a') around the closest approaches" if events else "(a') the agents")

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
    if sep is not None:
        ax_d.plot(sep.t, sep.value, "kX", ms=9, mfc="gold", label=f"min {sep.value:.3f} m at t={sep.t:.2f} s")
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
        if clr is not None:
            ax_c.plot(clr.t, clr.value, "kD", ms=7, mfc="tab:red", label=f"min {clr.value:.3f} m at t={clr.t:.2f} s")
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
    return fig
