"""From a run (simulated or logged) to aligned time series, and from those to a summary.

A logged run is asynchronous: every UAV state, the target and each obstacle arrive on their
own. It is aligned on the target's samples: at each one, every UAV's and obstacle's position
is interpolated linearly between its own two samples around that instant (held after its
last sample, unknown before its first); velocities, radii and setpoints are held. The time
axis is the scenario clock (``st`` of the target payload) where the log has it, else the
log time from the first sample.

The extremes (minimum separation and clearance) are those of the piecewise-linear track
through the aligned samples, not of the samples alone: between two samples every relative
vector is linear in time, so the minimum of its length over the interval has a closed form
(:func:`segment_min`), and the reported minimum, its time and place are exact for that track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from guidance import law
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Criteria
from guidance.daemon.freshness import QueueLateness
from guidance.logs.runlog import LogSample, RunLog

__all__ = ["Extreme", "RunSeries", "clearances", "min_pair_distance", "pairwise_min", "segment_min", "series_from_log",
           "series_from_sim", "summarize", "track_min_clearance", "track_min_separation"]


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

    def rows(self, keep: np.ndarray) -> "RunSeries":
        """The samples where ``keep`` (K,) bool is true: a window of the run, same UAVs and obstacles."""
        sp = self.setpoints[keep] if self.setpoints is not None else None
        br = self.branch[keep] if self.branch is not None else None
        return RunSeries(self.t[keep], self.ids, self.positions[keep], self.target[keep], self.obstacles[keep],
                         self.obstacle_names, sp, br)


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


def _interp(sample_t: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """values (S, C) sampled at sample_t (S,), linearly interpolated at ``at`` (K,): held after
    the last sample, NaN before the first."""
    out = np.column_stack([np.interp(at, sample_t, values[:, c]) for c in range(values.shape[1])])
    out[at < sample_t[0]] = np.nan
    return out


def series_from_log(runlog: RunLog) -> RunSeries:
    """Align a run log's samples on its target samples.

    A sample is placed at its receipt by the recorder less what a queue on the way held it back
    (per key, from the sender's stamps: :class:`guidance.daemon.freshness.QueueLateness`, the
    daemon's rule): a bridge whose loop stalled publishes the positions it then reads with their
    arrival stamps, late, and placed at their receipt they would put a moving UAV 0.7 s behind
    itself (measured: two UAVs judged 0.62 m apart that the stand-in flew 1.19 m apart).
    """
    keys = Keys(runlog.prefix) if runlog.prefix else None
    if keys is None:
        raise ValueError(f"{runlog.path}: the log names no Zenoh prefix in its metadata")
    p = keys.prefix + "/"
    target_rows: list[tuple[float, float, float, float, float, float]] = []
    states: dict[int, list[tuple[float, float, float]]] = {}
    setpoints: dict[int, list[tuple[float, float, float, int]]] = {}
    obstacles: dict[str, list[tuple[float, float, float, float, float, float]]] = {}
    branch_code = wire.BRANCH_CODES
    queue = QueueLateness()

    def placed(s: LogSample, stamp: float) -> float:
        """The sample's receipt less what a queue held it back (from its sender's stamp ``stamp``)."""
        return s.log_time_s - queue.lateness(s.key, s.log_time_s, stamp)

    for s in runlog.samples:
        if not s.key.startswith(p):
            continue
        rest = s.key[len(p):]
        try:
            if rest == "target":
                m = wire.decode(s.payload, wire.Target)
                at = placed(s, m.t)
                target_rows.append((at, m.st if m.st is not None else math.nan, m.x, m.y, m.vx, m.vy))
            elif rest.startswith("state/"):
                m = wire.decode(s.payload, wire.UavState)
                at = placed(s, m.t)
                states.setdefault(m.id, []).append((at, m.x, m.y))
            elif rest.startswith("states/"):
                b = wire.decode(s.payload, wire.StateBatch)
                at = placed(s, b.t)
                for i, uid in enumerate(b.ids):
                    states.setdefault(uid, []).append((at, b.x[i], b.y[i]))
            elif rest.startswith("setpoint/"):
                m = wire.decode(s.payload, wire.Setpoint)
                at = placed(s, m.t)
                setpoints.setdefault(m.id, []).append((at, m.vx, m.vy, branch_code[m.branch]))
            elif rest.startswith("setpoints/"):
                b = wire.decode(s.payload, wire.SetpointBatch)
                at = placed(s, b.t)
                for i, uid in enumerate(b.ids):
                    setpoints.setdefault(uid, []).append((at, b.vx[i], b.vy[i], b.branch[i]))
            elif rest.startswith("obstacle/"):
                m = wire.decode(s.payload, wire.ObstacleState)
                at = placed(s, m.t)
                obstacles.setdefault(m.name, []).append((at, m.x, m.y, m.vx, m.vy, m.radius))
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
        pos[:, j, :] = _interp(a[:, 0], a[:, 1:3], at)
    names = sorted(obstacles)
    obs = np.full((at.size, len(names), 5), np.nan)
    for k, name in enumerate(names):
        a = np.array(sorted(obstacles[name], key=lambda r: r[0]))
        obs[:, k, :] = _hold(a[:, 0], a[:, 1:6], at)
        obs[:, k, 0:2] = _interp(a[:, 0], a[:, 1:3], at)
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


def min_pair_distance(q: np.ndarray) -> float:
    """The distance (m) between the closest two of the agents at q (N, 2), all finite; inf below two agents."""
    n = q.shape[0]
    if n < 2:
        return math.inf
    if n <= 48:
        i, j = law.upper_pairs(n)
        d = q[i] - q[j]
        return float(np.sqrt(np.min(d[:, 0] ** 2 + d[:, 1] ** 2)))
    d, _ = cKDTree(q).query(q, k=2)
    return float(d[:, 1].min())


def pairwise_min(q: np.ndarray) -> float:
    """Smallest distance between two of the points q (N, 2) with finite coordinates; inf if < 2."""
    return min_pair_distance(q[np.all(np.isfinite(q), axis=1)])


def _sample_min(q: np.ndarray) -> tuple[float, int, int]:
    """Smallest distance between two of the points q (N, 2) with finite coordinates, and the pair (i < j)."""
    ok = np.flatnonzero(np.all(np.isfinite(q), axis=1))
    if ok.size < 2:
        return math.inf, 0, 0
    d, nn = cKDTree(q[ok]).query(q[ok], k=2)
    a = int(np.argmin(d[:, 1]))
    i, j = int(ok[a]), int(ok[nn[a, 1]])
    return float(d[a, 1]), min(i, j), max(i, j)


@dataclass
class Extreme:
    """Where and when a minimum over the track happened (swarm frame)."""

    value: float  # m
    t: float  # s, scenario time
    x: float  # m, the midpoint of the pair, or the agent's position
    y: float
    uavs: tuple[int, ...]  # UAV ids (two for a separation, one for a clearance)
    obstacle: str | None = None

    def as_dict(self) -> dict:
        d = {"value_m": self.value, "t_s": self.t, "x_m": self.x, "y_m": self.y, "uavs": list(self.uavs)}
        if self.obstacle is not None:
            d["obstacle"] = self.obstacle
        return d


def segment_min(d0: np.ndarray, d1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum of |d0 + s (d1 - d0)| over s in [0, 1], and the s where it is, elementwise.

    d0, d1: (..., 2) a relative vector at the two ends of an interval. |d(s)|^2 is a
    quadratic in s; its minimum is at s* = -d0.e / e.e (e = d1 - d0), clipped to [0, 1].
    Rows with a NaN give NaN.
    """
    e = d1 - d0
    ee = e[..., 0] ** 2 + e[..., 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ee > 0, -(d0[..., 0] * e[..., 0] + d0[..., 1] * e[..., 1]) / np.where(ee > 0, ee, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.hypot(d0[..., 0] + s * e[..., 0], d0[..., 1] + s * e[..., 1]), s


_CHUNK = 1 << 20  # elements per vectorised block (bounds memory on long runs of large swarms)


def _known_ends(dist: np.ndarray, s: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where an interval has an unknown end (NaN), its value is its known end's (s 0 or 1)."""
    unknown = np.isnan(dist)
    if not unknown.any():
        return dist, s
    use_end = unknown & (np.isnan(p0) | (p1 < p0))
    return np.where(unknown, np.fmin(p0, p1), dist), np.where(use_end, 1.0, np.where(unknown, 0.0, s))


def _point_at(q: np.ndarray, m: int, s: float, i: int) -> np.ndarray:
    """Agent i's position on the track at fraction s of interval m (q: (K, N, 2))."""
    if s <= 0.0:
        return q[m, i]
    if s >= 1.0:
        return q[m + 1, i]
    return q[m, i] + s * (q[m + 1, i] - q[m, i])


def _when(t: np.ndarray, m: int, s: float) -> float:
    k = t.size
    return float(t[min(m, k - 1)] + s * (t[min(m + 1, k - 1)] - t[min(m, k - 1)]))


def track_min_separation(series: RunSeries) -> Extreme | None:
    """Smallest distance between two agents on the piecewise-linear track; None if < 2 agents.

    Every pair on every interval between consecutive samples, in closed form (up to 48
    agents, in blocks of intervals); above that only the pairs that can beat the smallest
    distance so far on an interval: KD-tree candidates within it plus twice the interval's
    largest displacement. An interval with an unknown end (NaN) counts its known end.
    """
    q, t, n = series.positions, series.t, len(series.ids)
    if n < 2 or t.size == 0:
        return None
    if t.size == 1:
        q = np.concatenate([q, q])
    best = (math.inf, 0, 0.0, 0, 0)  # value, interval, s, i, j
    if n <= 48:
        i_idx, j_idx = np.triu_indices(n, k=1)
        step = max(1, _CHUNK // i_idx.size)
        for a in range(0, q.shape[0] - 1, step):
            d = q[a:a + step + 1, i_idx] - q[a:a + step + 1, j_idx]  # (B + 1, P, 2)
            point = np.hypot(d[..., 0], d[..., 1])
            dist, s = _known_ends(*segment_min(d[:-1], d[1:]), point[:-1], point[1:])
            if np.isnan(dist).all():
                continue
            b, c = divmod(int(np.nanargmin(dist)), i_idx.size)
            if dist[b, c] < best[0]:
                best = (float(dist[b, c]), a + b, float(s[b, c]), int(i_idx[c]), int(j_idx[c]))
    else:
        # Every sample's own closest pair first: that is what an interval with an unknown end
        # (NaN) counts, and the intervals below only see agents known at both ends.
        for m in range(q.shape[0]):
            value, i, j = _sample_min(q[m])
            if value < best[0]:
                at_end = m == q.shape[0] - 1
                best = (value, m - 1 if at_end else m, 1.0 if at_end else 0.0, i, j)
        bound = best[0]
        for m in range(q.shape[0] - 1):
            q0, q1 = q[m], q[m + 1]
            ok = np.flatnonzero(np.all(np.isfinite(q0), axis=1) & np.all(np.isfinite(q1), axis=1))
            if ok.size < 2 or not math.isfinite(bound):
                continue
            disp = float(np.max(np.hypot(*(q1[ok] - q0[ok]).T)))
            pairs = cKDTree(q0[ok]).query_pairs(min(bound, best[0]) + 2 * disp, output_type="ndarray")
            if pairs.size == 0:
                continue
            i, j = ok[pairs[:, 0]], ok[pairs[:, 1]]
            dist, s = segment_min(q0[i] - q0[j], q1[i] - q1[j])
            c = int(np.argmin(dist))
            if dist[c] < best[0]:
                best = (float(dist[c]), m, float(s[c]), int(min(i[c], j[c])), int(max(i[c], j[c])))
    value, m, s, i, j = best
    if not math.isfinite(value):
        return None
    mid = (_point_at(q, m, s, i) + _point_at(q, m, s, j)) / 2
    return Extreme(value, _when(t, m, s), float(mid[0]), float(mid[1]), (series.ids[i], series.ids[j]))


def track_min_clearance(series: RunSeries) -> Extreme | None:
    """Smallest clearance from an agent to an obstacle surface on the piecewise-linear track.

    Per (agent, obstacle) and interval: the closed-form minimum distance to the moving
    centre, less the larger of the interval's two radii. An interval with an unknown end
    (agent or obstacle NaN) counts its known end. None without obstacles.
    """
    q, ob, t = series.positions, series.obstacles, series.t
    n, m_obs = q.shape[1], ob.shape[1]
    if m_obs == 0 or n == 0 or t.size == 0:
        return None
    if t.size == 1:
        q, ob = np.concatenate([q, q]), np.concatenate([ob, ob])
    best = (math.inf, 0, 0.0, 0, 0)  # value, interval, s, agent, obstacle
    step = max(1, _CHUNK // (n * m_obs))
    for a in range(0, q.shape[0] - 1, step):
        obb = ob[a:a + step + 1]
        d = q[a:a + step + 1, :, None, :] - obb[:, None, :, 0:2]  # (B + 1, N, M, 2)
        rad = obb[:, None, :, 4]  # (B + 1, 1, M)
        point = np.hypot(d[..., 0], d[..., 1]) - rad
        dist, s = segment_min(d[:-1], d[1:])
        clear, s = _known_ends(dist - np.fmax(rad[:-1], rad[1:]), s, point[:-1], point[1:])
        if np.isnan(clear).all():
            continue
        b, rest = divmod(int(np.nanargmin(clear)), n * m_obs)
        i, o = divmod(rest, m_obs)
        if clear[b, i, o] < best[0]:
            best = (float(clear[b, i, o]), a + b, float(s[b, i, o]), i, o)
    value, m, s, i, o = best
    if not math.isfinite(value):
        return None
    p = _point_at(q, m, s, i)
    return Extreme(value, _when(t, m, s), float(p[0]), float(p[1]), (series.ids[i],), series.obstacle_names[o])


def clearances(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """(N, M) distance from each agent to each obstacle's surface (m); negative inside."""
    diff = q[:, None, :] - obstacles[None, :, 0:2]
    return np.hypot(diff[..., 0], diff[..., 1]) - obstacles[None, :, 4]


def summarize(series: RunSeries, criteria: Criteria | None = None, capture_radius_m: float = 0.05,
              exact: dict | None = None, r: float | None = None) -> dict:
    """The run summary (the ``--json`` object of simulate, up and summary).

    ``exact`` overrides values computed from the samples with ones measured at every
    step (the offline simulation knows extrema between logged samples). With the law's
    neighbour radius ``r``, ``packing_ratio`` is the mean final distance over the tightest
    possible gathering (:func:`guidance.modes.packing_bound`); else it is None.
    """
    k = series.t.size
    sep, clear = track_min_separation(series), track_min_clearance(series)
    min_sep = math.inf if sep is None else sep.value
    min_clear = None if clear is None else clear.value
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
        # When and where on the sampled track (the exact simulated extremes can differ slightly).
        "min_separation_at": None if sep is None or not sep.uavs else sep.as_dict(),
        "min_clearance_at": None if clear is None else clear.as_dict(),
    }
    if exact:
        summary.update(exact)
    summary["packing_ratio"] = None
    if r is not None and summary["mean_final_distance_m"] is not None and len(series.ids) >= 2:
        from guidance.modes import packing_bound

        bound = packing_bound(len(series.ids), r)
        summary["packing_ratio"] = summary["mean_final_distance_m"] / bound if bound > 0 else None
    summary["criteria"], summary["passed"] = check_criteria(summary, criteria)
    return summary


def with_true_separation(summary: dict, truth: dict | None, criteria: Criteria | None) -> dict:
    """The summary with the stand-in's own closest approach folded in, and judged again.

    ``truth``: ``sitl.closest.closest_from_log``'s ``{"distance_m", "pair", "at_sim_s"}`` (3-D, every
    physics step, airborne vehicles), or None. The run log's tracks are what telemetry said: on a
    machine too loaded for the stack, states arrive 0.3 to 0.6 s apart and the closest approach
    between them is a guess (1.14 m from the log where the stand-in flew two UAVs 0.98 m apart).
    Separation is judged on the smaller of the two, and both are reported.
    """
    if truth is None:
        return summary
    out = dict(summary)
    out["true_min_separation_m"] = truth["distance_m"]
    out["true_min_separation_at"] = {"value_m": truth["distance_m"], "uavs": list(truth["pair"]),
                                     "sitl_t_s": truth["at_sim_s"]}
    est = summary.get("min_separation_m")
    judged = dict(out)
    judged["min_separation_m"] = truth["distance_m"] if est is None else min(est, truth["distance_m"])
    out["criteria"], out["passed"] = check_criteria(judged, criteria)
    return out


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
