"""The freshness rule: which inputs the law gets at a tick, and how old ones are dead-reckoned.

Pure numpy (ages in, codes and positions out; no clock, no I/O). The daemon applies it
live and ``check`` applies it to a log's receive times, so the two cannot disagree. The
rule and its timeouts are explained in docs/daemon.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "FRESH",
    "DEAD_RECKONED",
    "DROPPED",
    "StateSelection",
    "ObstacleSelection",
    "state_status",
    "obstacle_status",
    "dead_reckon",
    "select_states",
    "select_obstacles",
    "target_hold_reason",
]

FRESH = 0  # used as received
DEAD_RECKONED = 1  # used at q + v age
DROPPED = 2  # left out of the computation


def _state_masks(age_s: np.ndarray, stale_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(fresh, dead_reckoned) (N,) bool masks: the rule for UAV states, in two comparisons."""
    age = np.asarray(age_s, dtype=np.float64)
    fresh = age <= stale_s
    return fresh, ~fresh & (age <= 2.0 * stale_s)


def _codes(fresh: np.ndarray, dead_reckoned: np.ndarray) -> np.ndarray:
    status = np.full(fresh.shape, DROPPED, dtype=np.int8)
    status[dead_reckoned] = DEAD_RECKONED
    status[fresh] = FRESH
    return status


def state_status(age_s: np.ndarray, stale_s: float) -> np.ndarray:
    """(N,) int8 codes for UAV states of age ``age_s`` (s).

    FRESH if age <= stale_s, DEAD_RECKONED if stale_s < age <= 2 stale_s, DROPPED beyond
    (and for a NaN or infinite age: no state).
    """
    return _codes(*_state_masks(age_s, stale_s))


def obstacle_status(age_s: np.ndarray, stale_s: float, expiry_s: float) -> np.ndarray:
    """(M,) int8 codes for obstacle samples of age ``age_s`` (s).

    FRESH if age <= stale_s, DEAD_RECKONED if stale_s < age <= expiry_s, DROPPED beyond
    (``expiry_s`` wins where it is below ``stale_s``).
    """
    age = np.asarray(age_s, dtype=np.float64)
    status = np.full(age.shape, FRESH, dtype=np.int8)
    status[age > stale_s] = DEAD_RECKONED
    status[age > expiry_s] = DROPPED
    return status


def dead_reckon(pos: np.ndarray, vel: np.ndarray, age_s: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """(N, 2) positions (m): ``pos + vel * age`` on the ``moved`` rows, ``pos`` elsewhere (a copy).

    pos (N, 2) m, vel (N, 2) m/s, age_s (N,) s, moved (N,) bool. Each coordinate is
    computed as ``x + vx * age`` in float64, the same bits as the scalar expression.
    """
    q = np.array(pos, dtype=np.float64, copy=True).reshape(-1, 2)
    v = np.asarray(vel, dtype=np.float64).reshape(-1, 2)
    age = np.asarray(age_s, dtype=np.float64)
    q[moved] += v[moved] * age[moved, None]  # q(now) = q_rx + v_rx (now - t_rx)
    return q


@dataclass(frozen=True)
class StateSelection:
    """The rule applied to N UAV states.

    fresh, dead_reckoned, usable: (N,) bool; usable = fresh | dead_reckoned (the rows the law gets).
    positions: (N, 2) m, dead-reckoned where dead_reckoned (as received elsewhere).
    """

    fresh: np.ndarray
    dead_reckoned: np.ndarray
    usable: np.ndarray
    positions: np.ndarray

    @property
    def status(self) -> np.ndarray:
        """(N,) int8 FRESH / DEAD_RECKONED / DROPPED."""
        return _codes(self.fresh, self.dead_reckoned)


def select_states(pos: np.ndarray, vel: np.ndarray, age_s: np.ndarray, stale_s: float) -> StateSelection:
    """Judge N states (pos (N, 2) m, vel (N, 2) m/s, age_s (N,) s) against ``stale_s`` (s)."""
    fresh, extrap = _state_masks(age_s, stale_s)
    # masks, not codes: at 10,000 UAVs every extra pass over the swarm shows in the tick
    return StateSelection(fresh, extrap, fresh | extrap, dead_reckon(pos, vel, age_s, extrap))


@dataclass(frozen=True)
class ObstacleSelection:
    """The rule applied to M obstacle samples.

    status: (M,) int8 FRESH / DEAD_RECKONED / DROPPED (expired).
    kept:   (M,) bool, status != DROPPED.
    rows:   (K, 5) x, y, vx, vy, radius of the kept rows, in their order, dead-reckoned
            where stale (m, m/s).
    dr_age_s: (K,) the dead-reckoning age used for each kept row (s), 0 if fresh.
    """

    status: np.ndarray
    kept: np.ndarray
    rows: np.ndarray
    dr_age_s: np.ndarray


def select_obstacles(rows: np.ndarray, age_s: np.ndarray, stale_s: float, expiry_s: float) -> ObstacleSelection:
    """Judge M obstacle rows (x, y, vx, vy, radius: (M, 5), m and m/s) of age ``age_s`` (M,) s."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    age = np.asarray(age_s, dtype=np.float64).reshape(-1)
    status = obstacle_status(age, stale_s, expiry_s)
    kept = status != DROPPED
    out = rows[kept].copy()
    age_k = age[kept]
    stale = status[kept] == DEAD_RECKONED
    out[:, 0:2] = dead_reckon(out[:, 0:2], out[:, 2:4], age_k, stale)  # from its last velocity
    return ObstacleSelection(status, kept, out, np.where(stale, age_k, 0.0))


def target_hold_reason(age_s: float | None, target_stale_s: float) -> str:
    """Why every setpoint holds for a target of age ``age_s`` (s; None: none received); '' if usable."""
    if age_s is None:
        return "no target received yet"
    if age_s > target_stale_s:
        return f"target stale: last sample {age_s:.2f} s ago (> target_stale_s {target_stale_s:g} s)"
    return ""
