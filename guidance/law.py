"""The guidance law of Yan, Guan and Tan (2010), vectorised over the whole swarm.

Pure numpy: arrays in, arrays out, no I/O, no clock. Everything is planar and in one
shared frame (metres, m/s); the caller picks the frame (the swarm frame is north-east).

Each agent i is in one of two branches (the paper's behaviour rule):

* tracking (Section 3.1), when no other agent is closer than ``r``: its velocity is
  planned so that the velocity relative to the target points down the gradient of the
  attractive plus repulsive potential (eq. 10 to 14);
* repelling (Section 3.2), when it has neighbours closer than ``r``: it ignores the
  target and is pushed out of their influence, still avoiding obstacles (eq. 18).

Either result is saturated at ``v_max`` (Theorem 3). See ``docs/guidance-law.md`` for the
derivation, the extension to several obstacles and every degenerate-input rule.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LawParams",
    "LawResult",
    "TRACKING",
    "REPELLING",
    "BRANCH_NAMES",
    "setpoints",
    "evaluate",
    "close_pairs",
    "upper_pairs",
    "validate_inputs",
]

TRACKING = 0
REPELLING = 1
BRANCH_NAMES = ("tracking", "repelling")

# Below this length (m) a relative vector has no usable direction.
_EPS = 1e-12


@dataclass(frozen=True)
class LawParams:
    """Gains and radii of the law; defaults are the paper's Section 4 values.

    xi1:     attraction gain (1/s).
    xi2:     obstacle repulsion gain (m^3/s).
    rho0:    obstacle influence threshold: clearance (m) below which an obstacle pushes.
    q_d:     desired inter-agent distance (m); must exceed ``r`` (else neighbours attract).
    r:       neighbour influence radius (m).
    v_max:   speed limit of the setpoint (m/s).
    rho_min: guard (m): clearances and neighbour distances are floored at it, so an
             agent on or inside an obstacle, or on top of a neighbour, gets the
             strongest finite push instead of a division by zero. Must be below
             ``rho0`` (else obstacle avoidance is off).
    """

    xi1: float = 2.0
    xi2: float = 1.0
    rho0: float = 0.3
    q_d: float = 0.5
    r: float = 0.2
    v_max: float = 2.0
    rho_min: float = 1e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"LawParams.{f.name}: expected a positive number, got {value!r}")
            if not math.isfinite(float(value)) or float(value) <= 0.0:
                raise ValueError(f"LawParams.{f.name}: expected a positive finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.q_d <= self.r:
            # eq. 18's factor (1 - q_d/|q_ij|) is negative only while |q_ij| < q_d: with
            # q_d <= r a neighbour between q_d and r would attract instead of repel.
            raise ValueError(f"LawParams.q_d: expected more than r ({self.r}) so that neighbours repel, got {self.q_d}")
        if self.rho_min >= self.rho0:
            # The push xi2/rho (1/rho - 1/rho0) with rho floored at rho_min >= rho0 is never
            # positive: obstacle avoidance would be silently off.
            raise ValueError(f"LawParams.rho_min: expected less than rho0 ({self.rho0}), else obstacle avoidance "
                             f"is off, got {self.rho_min}")


@dataclass(frozen=True)
class LawResult:
    """What one evaluation of the law gives, per agent.

    setpoints:        (N, 2) float64, commanded velocity (m/s).
    branch:           (N,) int8, ``TRACKING`` (0) or ``REPELLING`` (1).
    neighbour_counts: (N,) int64, agents strictly closer than ``r``.
    obstacle_active:  (N,) bool, some obstacle is within its influence band (clearance <= rho0).
    saturated:        (N,) bool, the raw command exceeded ``v_max`` and was scaled down.
    """

    setpoints: np.ndarray
    branch: np.ndarray
    neighbour_counts: np.ndarray
    obstacle_active: np.ndarray
    saturated: np.ndarray


def _as_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array of shape {_shape_text(shape)}: {exc}") from None
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        raise ValueError(f"{name}: expected shape {_shape_text(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinity")
    return arr


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"


def _target_array(name: str, value: object, n: int) -> np.ndarray:
    """One target for the whole swarm, shape (2,), or one per agent, shape (N, 2)."""
    try:
        per_agent = np.ndim(value) == 2
    except (TypeError, ValueError):
        per_agent = False  # _as_array names the problem
    if per_agent:
        return _as_array(name, value, (n, 2))
    return _as_array(name, value, (2,))


def validate_inputs(
    positions: object, target_pos: object, target_vel: object, obstacles: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check and convert the law's inputs; raise ``ValueError`` naming the bad argument."""
    q = _as_array("positions", positions, (None, 2))
    q_tar = _target_array("target_pos", target_pos, q.shape[0])
    v_tar = _target_array("target_vel", target_vel, q.shape[0])
    if obstacles is None or (hasattr(obstacles, "__len__") and len(obstacles) == 0):  # type: ignore[arg-type]
        obs = np.zeros((0, 5))
    else:
        obs = _as_array("obstacles", obstacles, (None, 5))
        if np.any(obs[:, 4] < 0.0):
            raise ValueError("obstacles: radius (column 4) must be >= 0")
    return q, q_tar, v_tar, obs


def setpoints(
    positions: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacles: np.ndarray,
    params: LawParams = LawParams(),
) -> np.ndarray:
    """Commanded planar velocity of every agent (m/s), shape (N, 2) float64.

    positions:  (N, 2) agent positions (m).
    target_pos: (2,) target position (m); target_vel: (2,) its velocity (m/s). Either may
                instead be (N, 2): a target per agent (each agent's own, as mode "slots" uses).
    obstacles:  (M, 5) rows ``[x, y, vx, vy, radius]`` (m, m/s, m); M may be 0.
    """
    return evaluate(positions, target_pos, target_vel, obstacles, params).setpoints


def evaluate(
    positions: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacles: np.ndarray,
    params: LawParams = LawParams(),
    *,
    checked: bool = True,
) -> LawResult:
    """Like :func:`setpoints`, plus each agent's branch and neighbour count (see LawResult).

    ``checked=False`` skips input validation, for callers whose arrays are already
    float64, finite and of the right shapes (the simulation loop); never for outside input.
    """
    if checked:
        q, q_tar, v_tar, obs = validate_inputs(positions, target_pos, target_vel, obstacles)
    else:
        q, q_tar, v_tar, obs = positions, target_pos, target_vel, obstacles  # type: ignore[assignment]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        result = _evaluate(q, q_tar, v_tar, obs, params)
        bad = ~np.all(np.isfinite(result.setpoints), axis=1)
        if np.any(bad):
            result.setpoints[bad] = _far_field(q[bad], q_tar if q_tar.ndim == 1 else q_tar[bad], params)
            result.saturated[bad] = True
    return result


def _evaluate(q: np.ndarray, q_tar: np.ndarray, v_tar: np.ndarray, obs: np.ndarray, p: LawParams) -> LawResult:
    # Written on x and y component arrays: a tick is a few dozen whole-swarm numpy
    # operations, so small swarms (the paper's three agents) pay little per call.
    n = q.shape[0]
    qx, qy = q[:, 0], q[:, 1]

    # --- obstacles: mu_k |q_ao_k| and the unit vector n_k = q_ao/|q_ao|, per (agent, obstacle)
    # mu_k |q_ao_k| = xi2/rho (1/rho - 1/rho0) inside the band, so the push is written with
    # the unit vector; that keeps an agent at an obstacle's centre finite.
    ax = obs[:, 0] - qx[:, None]  # (N, M)
    ay = obs[:, 1] - qy[:, None]
    d_ao = np.hypot(ax, ay)
    rho = np.maximum(d_ao - obs[:, 4], p.rho_min)
    inside_band = rho <= p.rho0
    push = np.where(inside_band, p.xi2 / rho * (1.0 / rho - 1.0 / p.rho0), 0.0)
    centred = d_ao < _EPS
    if centred.any():
        # At the centre there is no direction: push along -x, deterministically.
        ax, ay, d_ao = np.where(centred, 1.0, ax), np.where(centred, 0.0, ay), np.where(centred, 1.0, d_ao)
    nx, ny = ax / d_ao, ay / d_ao
    push_x = (push * nx).sum(axis=1)  # sum_k mu_k q_ao_k
    push_y = (push * ny).sum(axis=1)

    # --- neighbours: pairs strictly closer than r (dense for small N, KD-tree above)
    i_idx, j_idx = close_pairs(q, p.r)
    if i_idx.size:
        dx, dy = qx[i_idx] - qx[j_idx], qy[i_idx] - qy[j_idx]  # q_ij = q_i - q_j
        d = np.hypot(dx, dy)
        d_eff = np.maximum(d, p.rho_min)
        coincident = d < _EPS
        if coincident.any():
            # Coincident agents: the lower index is pushed along -x, the higher along +x.
            dx, dy, d = np.where(coincident, -1.0, dx), np.where(coincident, 0.0, dy), np.where(coincident, 1.0, d)
        # -(1 - q_d/|q_ij|) q_ij/|q_ij|^2 on i, and its opposite on j
        f = -(1.0 - p.q_d / d_eff) / (d_eff * d)
        fx, fy = f * dx, f * dy
        rep_x = np.bincount(i_idx, fx, n) - np.bincount(j_idx, fx, n)
        rep_y = np.bincount(i_idx, fy, n) - np.bincount(j_idx, fy, n)
        counts = np.bincount(i_idx, minlength=n) + np.bincount(j_idx, minlength=n)
    else:
        rep_x = rep_y = np.zeros(n)
        counts = np.zeros(n, dtype=np.int64)
    repelling = counts > 0

    # --- Section 3.1, vector form of eq. 10 to 14
    at_x, at_y = q_tar[..., 0] - qx, q_tar[..., 1] - qy  # one target, or one per agent
    d_at = np.hypot(at_x, at_y)
    g_x, g_y = p.xi1 * at_x - push_x, p.xi1 * at_y - push_y  # down the gradient of U_att + U_rep
    g_norm = np.hypot(g_x, g_y)
    no_gradient = g_norm < _EPS
    g_norm = np.where(no_gradient, 1.0, g_norm)
    ex, ey = g_x / g_norm, g_y / g_norm  # e; e_perp = (-ey, ex)
    vtx, vty = (float(v_tar[0]), float(v_tar[1])) if v_tar.ndim == 1 else (v_tar[:, 0], v_tar[:, 1])
    # sum_k lambda_k v_obs_k . n_k, with lambda_k = mu_k |q_ao_k| / (xi1 |q_at|)
    lam_v = (push * (obs[:, 2] * nx + obs[:, 3] * ny)).sum(axis=1) / (p.xi1 * np.maximum(d_at, _EPS))
    along = np.abs(ex * vtx + ey * vty + p.xi1 * d_at - lam_v)
    across = ex * vty - ey * vtx  # v_tar . e_perp
    u = np.empty((n, 2))
    u[:, 0] = along * ex - across * ey
    u[:, 1] = along * ey + across * ex
    if no_gradient.any():
        u[no_gradient] = np.broadcast_to(v_tar, (n, 2))[no_gradient]  # at the target, no obstacle push: match it

    # --- Section 3.2, eq. 18
    if repelling.any():
        u[repelling, 0] = (rep_x - push_x)[repelling]
        u[repelling, 1] = (rep_y - push_y)[repelling]

    # --- Theorem 3: saturate at v_max
    speed = np.hypot(u[:, 0], u[:, 1])
    saturated = speed > p.v_max
    if saturated.any():
        u[saturated] *= (p.v_max / speed[saturated])[:, None]

    return LawResult(
        setpoints=u,
        branch=repelling.astype(np.int8),
        neighbour_counts=counts.astype(np.int64),
        obstacle_active=inside_band.any(axis=1),
        saturated=saturated,
    )


@functools.lru_cache(maxsize=64)
def upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Every index pair i < j of n agents, cached (read-only arrays)."""
    i, j = np.triu_indices(n, k=1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def close_pairs(q: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j), i < j, with |q_i - q_j| < r strictly (m): two (P,) int arrays."""
    n = q.shape[0]
    if n < 2:
        return _NO_PAIRS
    if n <= _DENSE_MAX:
        # Small swarms: all pairs at once is cheaper than building a tree (and exact at any magnitude).
        i, j = upper_pairs(n)
    else:
        # The KD-tree overflows on coordinates near the float64 limit: agents beyond _HUGE
        # (any coordinate) are paired by a sorted sweep on x instead, against every agent.
        huge = np.abs(q).max(axis=1) > _HUGE
        normal_idx = np.flatnonzero(~huge)
        found = [np.zeros((0, 2), dtype=np.int64)]
        if normal_idx.size >= 2:
            # Imported here: every part that reads a scenario imports this module, most never
            # need the tree; the daemon and simulate load it at start (guidance.modes).
            from scipy.spatial import cKDTree

            # A sliding-midpoint tree (not median-balanced) finds the same pairs sooner: at 10,000
            # agents 5.4 instead of 7.0 ms on a 0.5 m grid (r = 0.2 m), 6.9 instead of 8.2 ms scattered.
            tree = cKDTree(q[normal_idx], balanced_tree=False, compact_nodes=False)
            pairs = tree.query_pairs(r, output_type="ndarray")  # |q_ij| <= r
            found.append(normal_idx[pairs.astype(np.int64)].reshape(-1, 2))
        if huge.any():
            found.append(_sweep_pairs(q, np.flatnonzero(huge), r))
        pairs = np.concatenate(found)
        i, j = pairs[:, 0], pairs[:, 1]
    d = q[i] - q[j]
    close = np.hypot(d[:, 0], d[:, 1]) < r
    return i[close], j[close]


_NO_PAIRS = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
_HUGE = 1e100
_DENSE_MAX = 48  # below this many agents the O(N^2) pair list beats a KD-tree


def _sweep_pairs(q: np.ndarray, idx: np.ndarray, r: float) -> np.ndarray:
    """Candidate pairs of the agents ``idx`` with every other agent: |x_a - x_b| <= r, as (i < j) rows.

    Only differences of coordinates are formed (no squares), so nothing overflows: agents
    at (1e150, 0) and (1e150, 0.1) are candidates, and the caller's strict test on the
    distance keeps the pair if 0.1 < r.
    """
    order = np.argsort(q[:, 0], kind="stable")
    xs = q[order, 0]
    lo = np.searchsorted(xs, q[idx, 0] - r, side="left")
    hi = np.searchsorted(xs, q[idx, 0] + r, side="right")
    counts = hi - lo
    a = np.repeat(idx, counts)
    starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
    b = order[np.arange(counts.sum()) + starts]
    keep = a != b
    pairs = np.stack([np.minimum(a, b)[keep], np.maximum(a, b)[keep]], axis=1).astype(np.int64)
    return np.unique(pairs, axis=0) if pairs.size else pairs.reshape(0, 2)


def _far_field(q: np.ndarray, q_tar: np.ndarray, p: LawParams) -> np.ndarray:
    """Fallback for rows whose arithmetic overflowed (coordinates near the float64 limit).

    At such distances the command is saturated along the direction to the target; the
    difference is taken on inputs scaled by an exact power of two so it cannot overflow.
    """
    scale = 2.0**-600
    d = q_tar * scale - q * scale  # q_tar (2,) or one row per agent
    norm = np.hypot(d[:, 0], d[:, 1])
    ok = norm > 0
    out = np.zeros_like(q)
    out[ok] = p.v_max * d[ok] / norm[ok][:, None]
    return out
