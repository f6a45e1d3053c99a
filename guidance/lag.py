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
the closing component is cut: motion across or away is untouched. See docs/swarm-modes.md.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["brake_cap", "cap_along", "safe_speed", "unit_towards"]

_DENSE_MAX = 48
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


def brake_cap(u: np.ndarray, q: np.ndarray, obstacles: np.ndarray, lag_s: float, accel_mps2: float,
              neighbour_margin_m: float, obstacle_margin_m: float) -> np.ndarray:
    """The commands u (N, 2) capped so each agent can stop short of its nearest neighbours and every obstacle.

    q: (N, 2) positions; obstacles: (M, 5) rows ``[x, y, vx, vy, radius]``. Returns a new (N, 2) array.
    """
    n = q.shape[0]
    out = np.array(u, dtype=np.float64, copy=True)
    if n >= 2:
        k = min(_NEIGHBOURS, n - 1)
        if n <= _DENSE_MAX:
            d2 = ((q[:, None, :] - q[None, :, :]) ** 2).sum(axis=2)
            np.fill_diagonal(d2, np.inf)
            nearest = np.argsort(d2, axis=1, kind="stable")[:, :k]
        else:
            _, nn = cKDTree(q).query(q, k=k + 1)
            nearest = nn[:, 1:]
        for c in range(k):  # nearest first
            d, unit, ok = unit_towards(q[nearest[:, c]] - q)
            limit = np.where(ok, safe_speed((d - neighbour_margin_m) / 2.0, lag_s, accel_mps2), np.inf)
            out = cap_along(out, unit, limit)
    for ob in obstacles:
        d, unit, ok = unit_towards(ob[None, 0:2] - q)
        toward_agent = -(unit[:, 0] * ob[2] + unit[:, 1] * ob[3])  # the obstacle's speed toward the agent
        limit = safe_speed(d - ob[4] - obstacle_margin_m, lag_s, accel_mps2) - toward_agent
        out = cap_along(out, unit, np.where(ok, limit, np.inf))
    return out
