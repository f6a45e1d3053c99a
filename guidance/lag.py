"""Lag-aware speed cap: a vehicle that lags its setpoint must be commanded slowly enough to stop in time.

Pure numpy: arrays in, arrays out. The paper's guarantees assume a single integrator (the
velocity is the command, at once). A multicopter follows a velocity setpoint with a lag
``tau`` (about 0.55 s PX4, 1 s ArduCopter) at a bounded acceleration ``a``, and the command
is computed on inputs ``latency`` old. Moving at v toward something, it covers about
``v * T + v^2 / (2 a)`` (T = tau + latency) before it can stop. So each agent's command is
capped, along the direction to its nearest neighbour and to each obstacle, at the speed
that stops within the room left:

    v_safe(g) = a * (sqrt(T^2 + 2 g / a) - T),   g = room (m) beyond a margin

with ``g = (d - margin_neighbour) / 2`` toward a neighbour (each of the two takes
half the gap) and ``g = clearance - margin_obstacle`` toward an obstacle (the obstacle's own
velocity toward the agent is added: the agent need only not close faster than that). Only
the closing component is cut: motion across or away is untouched.

Toward neighbours the speeds may be taken relative to a common frame velocity (``frame_velocity``;
zero by default): the swarm modes move the whole formation with the target, and two agents that
both fly at the target's velocity do not close on each other. Two vehicles with the same linear
response that follow the same frame velocity close at the difference of their commands, so each
keeping its half of the gap in that frame keeps the pair apart. Over the ground an agent cannot
follow a neighbour ahead faster than ``v_safe`` of half the slot gap (1.95 m/s at chase-150's
spacing and ``lag_s = 0.35``, under the target's 3 m/s), and a formation chasing a target
stretches out behind it. The frame is for vehicles that follow it alike: with a 1 s lag at
2.5 m/s^2 (lag-20) it let agents into an obstacle (docs/swarm-modes.md). Obstacles are always
judged by their own velocity.

The obstacle cap comes last and may force an agent toward a neighbour faster than its half
(an obstacle sweeping through a packed group). Then that neighbour takes less than its half:
its own closing speed toward the pressed agent is cut to ``v_safe - excess`` (negative: it
must make way), and so on down the group, up to ``_PASSES`` rounds, each followed by the
obstacle cap again. Without it the pressed agent's half was lost and two agents came within
0.18 r of each other live (swarm-50). See docs/swarm-modes.md.
"""

from __future__ import annotations

import numpy as np

__all__ = ["brake_cap", "cap_along", "nearest_neighbours", "safe_speed", "unit_towards"]

_DENSE_MAX = 48
_PASSES = 10  # rounds of making way (a push passed on through a group), each followed by the obstacle cap
_PRESSED = 1e-3  # m/s: an agent forced toward a neighbour by more than this beyond its half is pressed
_NEIGHBOURS = 6  # the nearest this many neighbours each bound the command (a hexagonal ring)


def safe_speed(room_m: np.ndarray, lag_s: float, accel_mps2: float) -> np.ndarray:
    """The speed (m/s) from which a vehicle with lag ``lag_s`` and braking ``accel_mps2`` stops within ``room_m``."""
    g = np.maximum(room_m, 0.0)
    return accel_mps2 * (np.sqrt(lag_s * lag_s + 2.0 * g / accel_mps2) - lag_s)


def unit_towards(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Length (m), unit vector and ``length > 0`` of each row of rel (N, 2); a zero row's unit is (0, 0)."""
    d = np.hypot(rel[:, 0], rel[:, 1])
    ok = d > 0
    unit = np.zeros_like(rel)
    unit[ok] = rel[ok] / d[ok, None]
    return d, unit, ok


def cap_along(u: np.ndarray, n: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Cut the component of each row of u along unit n down to ``limit`` where it exceeds it."""
    along = u[:, 0] * n[:, 0] + u[:, 1] * n[:, 1]
    excess = np.maximum(along - limit, 0.0)
    return u - excess[:, None] * n


def nearest_neighbours(q: np.ndarray, k: int) -> np.ndarray:
    """(N, k) the indices of each agent's k nearest other agents, nearest first (k < N)."""
    if q.shape[0] <= _DENSE_MAX:
        d2 = ((q[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)
        np.fill_diagonal(d2, np.inf)
        return np.argsort(d2, axis=1, kind="stable")[:, :k]
    from scipy.spatial import cKDTree  # loaded at start by guidance.modes, as in guidance.law

    _, nn = cKDTree(q).query(q, k=k + 1)
    return nn[:, 1:]


def _obstacle_caps(q: np.ndarray, obstacles: np.ndarray, lag_s: float, accel_mps2: float,
                   margin_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per obstacle, (unit (N, 2) toward it, limit (N,)): the closing speed that stops short of it (its speed added)."""
    caps = []
    for ob in obstacles:
        d, unit, ok = unit_towards(ob[None, 0:2] - q)
        toward_agent = -(unit[:, 0] * ob[2] + unit[:, 1] * ob[3])  # the obstacle's speed toward the agent
        limit = safe_speed(d - ob[4] - margin_m, lag_s, accel_mps2) - toward_agent
        caps.append((unit, np.where(ok, limit, np.inf)))
    return caps


def _apply(u: np.ndarray, caps: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    for unit, limit in caps:
        u = cap_along(u, unit, limit)
    return u


def _cap_rows(u: np.ndarray, rows: np.ndarray, unit: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """u with :func:`cap_along` applied for each (row, unit, limit) triple, a row's triples one after another."""
    order = np.argsort(rows, kind="stable")
    rows, unit, limit = rows[order], unit[order], limit[order]
    start = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])  # where each row's run of triples begins
    rank = np.arange(rows.shape[0]) - np.repeat(start, np.diff(np.r_[start, rows.shape[0]]))
    for r in range(int(rank.max()) + 1 if rank.size else 0):
        take = rank == r  # at most one triple per row
        u[rows[take]] = cap_along(u[rows[take]], unit[take], limit[take])
    return u


def brake_cap(u: np.ndarray, q: np.ndarray, obstacles: np.ndarray, lag_s: float, accel_mps2: float,
              neighbour_margin_m: float, obstacle_margin_m: float,
              frame_velocity: np.ndarray | None = None) -> np.ndarray:
    """The commands u (N, 2) capped so each agent can stop short of its nearest neighbours and every obstacle.

    q: (N, 2) positions; obstacles: (M, 5) rows ``[x, y, vx, vy, radius]``; frame_velocity: (2,) m/s,
    the common velocity neighbours' closing speeds are measured from (default zero). Returns a new
    (N, 2) array.
    """
    n = q.shape[0]
    out = np.array(u, dtype=np.float64, copy=True)
    obstacle_caps = _obstacle_caps(q, obstacles, lag_s, accel_mps2, obstacle_margin_m)
    if n < 2:
        return _apply(out, obstacle_caps)
    k = min(_NEIGHBOURS, n - 1)
    # Agent a[p] closes on agent b[p] along unit[p] at most limit[p]; p = agent * k + rank, nearest first.
    a = np.repeat(np.arange(n), k)
    b = nearest_neighbours(q, k).ravel()
    d, unit, ok = unit_towards(q[b] - q[a])
    limit = np.where(ok, safe_speed((d - neighbour_margin_m) / 2.0, lag_s, accel_mps2), np.inf)
    # The frame's own speed along each pair's unit: a's limit is relative to it, b's (along -unit) too.
    shift = np.zeros(limit.shape) if frame_velocity is None else unit @ np.asarray(frame_velocity, dtype=np.float64)
    out = _apply(_cap_rows(out, a, unit, limit + shift), obstacle_caps)  # each agent's neighbours nearest first
    for _ in range(_PASSES):
        excess = (out[a] * unit).sum(axis=1) - shift - limit
        pressed = excess > _PRESSED
        if not pressed.any():
            break
        before = out.copy()
        out = _apply(_cap_rows(out, b[pressed], -unit[pressed], limit[pressed] - excess[pressed] - shift[pressed]),
                     obstacle_caps)
        if np.abs(out - before).max() <= _PRESSED:
            break  # the neighbour has no way to make (an obstacle behind it too): nothing more to pass on
    return out
