"""From a run (simulated or logged) to aligned time series, and from those to a summary.

A logged run is asynchronous: every UAV state, the target and each obstacle arrive on their
own. It is aligned on the target's samples: at each one, every UAV's and obstacle's latest
sample (sample and hold) is taken. The time axis is the scenario clock (``st`` of the
target payload) where the log has it, else the log time from the first sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Criteria
from guidance.logs.runlog import RunLog

__all__ = ["RunSeries", "series_from_sim", "series_from_log", "summarize", "pairwise_min", "clearances"]


@dataclass
class RunSeries:
    """K aligned samples of N UAVs and M obstacles; NaN where nothing was known yet."""

    t: np.ndarray  # (K,) s, scenario time
    ids: list[int]
    positions: np.ndarray  # (K, N, 2) m
    target: np.ndarray  # (K, 4) x, y, vx, vy
    obstacles: np.ndarray  # (K, M, 5) x, y, vx, vy, radius
    obstacle_names: list[str]
    setpoints: np.ndarray | None = None  # (K, N, 2) m/s
    branch: np.ndarray | None = None  # (K, N) int8, -1 unknown


def series_from_sim(result) -> RunSeries:  # noqa: ANN001 - guidance.simulate.SimResult
    return RunSeries(result.t, list(result.ids), result.positions, result.target, result.obstacles,
                     list(result.obstacle_names), result.setpoints, result.branch)


def _hold(sample_t: np.ndarray, values: np.ndarray, at: np.ndarray, fill: float = np.nan) -> np.ndarray:
    """values (S, ...) sampled at sample_t (S,), held at times ``at`` (K,)."""
    idx = np.searchsorted(sample_t, at, side="right") - 1
    out = np.full((at.size,) + values.shape[1:], fill, dtype=np.float64)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def series_from_log(runlog: RunLog) -> RunSeries:
    """Align a run log's samples on its target samples."""
    keys = Keys(runlog.prefix) if runlog.prefix else None
    if keys is None:
        raise ValueError(f"{runlog.path}: the log names no Zenoh prefix in its metadata")
    p = keys.prefix + "/"
    target_rows: list[tuple[float, float, float, float, float, float]] = []
    states: dict[int, list[tuple[float, float, float]]] = {}
    setpoints: dict[int, list[tuple[float, float, float, int]]] = {}
    obstacles: dict[str, list[tuple[float, float, float, float, float, float]]] = {}
    branch_code = wire.BRANCH_CODES
    for s in runlog.samples:
        if not s.key.startswith(p):
            continue
        rest = s.key[len(p):]
        try:
            if rest == "target":
                m = wire.decode(s.payload, wire.Target)
                target_rows.append((s.log_time_s, m.st if m.st is not None else math.nan, m.x, m.y, m.vx, m.vy))
            elif rest.startswith("state/"):
                m = wire.decode(s.payload, wire.UavState)
                states.setdefault(m.id, []).append((s.log_time_s, m.x, m.y))
            elif rest.startswith("states/"):
                b = wire.decode(s.payload, wire.StateBatch)
                for i, uid in enumerate(b.ids):
                    states.setdefault(uid, []).append((s.log_time_s, b.x[i], b.y[i]))
            elif rest.startswith("setpoint/"):
                m = wire.decode(s.payload, wire.Setpoint)
                setpoints.setdefault(m.id, []).append((s.log_time_s, m.vx, m.vy, branch_code[m.branch]))
            elif rest.startswith("setpoints/"):
                b = wire.decode(s.payload, wire.SetpointBatch)
                for i, uid in enumerate(b.ids):
                    setpoints.setdefault(uid, []).append((s.log_time_s, b.vx[i], b.vy[i], b.branch[i]))
            elif rest.startswith("obstacle/"):
                m = wire.decode(s.payload, wire.ObstacleState)
                obstacles.setdefault(m.name, []).append((s.log_time_s, m.x, m.y, m.vx, m.vy, m.radius))
        except wire.WireError:
            continue  # a malformed sample in a log is skipped, as the daemon would drop it
    if not target_rows:
        raise ValueError(f"{runlog.path}: the log has no target samples on {keys.target}")
    tg = np.array(sorted(target_rows, key=lambda r: r[0]))
    st = tg[:, 1]
    if np.all(np.isfinite(st)):
        # Held at t = 0 before the scenario clock starts: keep only the last held sample.
        started = st > 0
        first = int(np.argmax(started)) if started.any() else len(st)
        # Held at the end once the scenario is over: keep only the first sample at the end.
        last = int(np.argmax(st >= st.max()))
        keep = np.zeros(len(st), dtype=bool)
        keep[max(first - 1, 0):last + 1] = True
        tg, t_axis = tg[keep], st[keep]
    else:
        t_axis = tg[:, 0] - tg[0, 0]
    at = tg[:, 0]
    ids = sorted(states)
    n = len(ids)
    pos = np.full((at.size, n, 2), np.nan)
    for j, uid in enumerate(ids):
        a = np.array(sorted(states[uid], key=lambda r: r[0]))
        pos[:, j, :] = _hold(a[:, 0], a[:, 1:3], at)
    names = sorted(obstacles)
    obs = np.full((at.size, len(names), 5), np.nan)
    for k, name in enumerate(names):
        a = np.array(sorted(obstacles[name], key=lambda r: r[0]))
        obs[:, k, :] = _hold(a[:, 0], a[:, 1:6], at)
    sp = br = None
    if setpoints:
        sp = np.full((at.size, n, 2), np.nan)
        br = np.full((at.size, n), -1, dtype=np.int8)
        for j, uid in enumerate(ids):
            if uid in setpoints:
                a = np.array(sorted(setpoints[uid], key=lambda r: r[0]))
                held = _hold(a[:, 0], a[:, 1:4], at)
                sp[:, j, :] = held[:, 0:2]
                br[:, j] = np.where(np.isfinite(held[:, 2]), held[:, 2], -1).astype(np.int8)
    return RunSeries(t_axis, ids, pos, tg[:, 2:6], obs, names, sp, br)


def pairwise_min(q: np.ndarray) -> float:
    """Smallest distance between two of the points q (N, 2) with finite coordinates; inf if < 2."""
    q = q[np.all(np.isfinite(q), axis=1)]
    if q.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(q).query(q, k=2)
    return float(d[:, 1].min())


def clearances(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """(N, M) distance from each agent to each obstacle's surface (m); negative inside."""
    diff = q[:, None, :] - obstacles[None, :, 0:2]
    return np.hypot(diff[..., 0], diff[..., 1]) - obstacles[None, :, 4]


def summarize(series: RunSeries, criteria: Criteria | None = None, capture_radius_m: float = 0.05,
              exact: dict | None = None) -> dict:
    """The run summary (the ``--json`` object of simulate, up and summary).

    ``exact`` overrides values computed from the samples with ones measured at every
    step (the offline simulation knows extrema between logged samples).
    """
    k = series.t.size
    min_sep = min((pairwise_min(series.positions[i]) for i in range(k)), default=math.inf)
    if series.obstacles.shape[1]:
        c = [np.nanmin(clearances(series.positions[i], series.obstacles[i])) for i in range(k)
             if np.isfinite(series.obstacles[i]).all() and np.isfinite(series.positions[i]).any()]
        min_clear: float | None = float(min(c)) if c else None
    else:
        min_clear = None
    d_tar = np.hypot(*(series.positions - series.target[:, None, 0:2]).transpose(2, 0, 1))  # (K, N)
    final = [float(x) if np.isfinite(x) else None for x in d_tar[-1]] if k else []
    caught = np.flatnonzero(np.nanmin(np.where(np.isfinite(d_tar), d_tar, np.inf), axis=1) <= capture_radius_m) if k else []
    capture = float(series.t[caught[0]]) if len(caught) else None
    summary = {
        "min_separation_m": None if math.isinf(min_sep) else float(min_sep),
        "min_clearance_m": min_clear,
        "final_distance_m": final,
        "capture_time_s": capture,
        "mean_final_distance_m": float(np.nanmean(d_tar[-1])) if k and np.isfinite(d_tar[-1]).any() else None,
        "duration_s": float(series.t[-1]) if k else 0.0,
        "agents": len(series.ids),
        "samples": int(k),
    }
    if exact:
        summary.update(exact)
    summary["criteria"], summary["passed"] = check_criteria(summary, criteria)
    return summary


def check_criteria(summary: dict, criteria: Criteria | None) -> tuple[dict, bool | None]:
    """Each set criterion with its verdict, and the overall verdict (None if none is set)."""
    if criteria is None or not criteria.any_set():
        return {}, None
    verdicts: dict[str, dict] = {}

    def judge(name: str, limit: float | None, value: float | None, ok, none_passes: bool = False) -> None:  # noqa: ANN001
        if limit is not None:
            passed = none_passes if value is None else bool(ok(value, limit))
            verdicts[name] = {"limit": limit, "value": value, "passed": passed}

    finals = [d for d in summary["final_distance_m"] if d is not None]
    judge("min_separation_m", criteria.min_separation_m, summary["min_separation_m"], lambda v, lim: v > lim)
    judge("min_clearance_m", criteria.min_clearance_m, summary["min_clearance_m"], lambda v, lim: v > lim,
          none_passes=True)  # no obstacle: nothing to hit
    judge("max_final_distance_m", criteria.max_final_distance_m, max(finals) if finals else None, lambda v, lim: v <= lim)
    judge("closest_final_distance_m", criteria.closest_final_distance_m, min(finals) if finals else None,
          lambda v, lim: v <= lim)
    judge("capture_within_s", criteria.capture_within_s, summary["capture_time_s"], lambda v, lim: v <= lim)
    return verdicts, all(v["passed"] for v in verdicts.values())
