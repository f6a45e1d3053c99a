"""The freshness rule: which inputs the law gets at a tick, and how old ones are dead-reckoned.

Pure numpy (ages in, codes and positions out; no clock, no I/O). The daemon applies it
live and ``check`` applies it to a log's receive times, so the two cannot disagree. The
rule and its timeouts are explained in docs/daemon.md.
"""

from __future__ import annotations

import math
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
    "QueueLateness",
    "GHOST_S",
    "neighbour_ghosts",
    "resume_hold_reason",
]

FRESH = 0  # dead-reckoned by its (short) age, q + v age (states and obstacles alike)
DEAD_RECKONED = 1  # stale: dead-reckoned q + v age, and counted and logged as stale
DROPPED = 2  # left out of the computation

AGE_QUANTUM_S = 1e-4  # s: dead-reckoning ages are rounded to this (short numbers in TickInputs; 0.2 mm at 2 m/s)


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


def reckoning_age(age_s: np.ndarray) -> np.ndarray:
    """(N,) the dead-reckoning age of each row (s): its age, at least 0, rounded to AGE_QUANTUM_S."""
    age = np.asarray(age_s, dtype=np.float64)
    return np.round(np.maximum(age, 0.0) / AGE_QUANTUM_S) * AGE_QUANTUM_S


@dataclass(frozen=True)
class StateSelection:
    """The rule applied to N UAV states.

    fresh, dead_reckoned, usable: (N,) bool; usable = fresh | dead_reckoned (the rows the law gets).
    positions: (N, 2) m, every usable row dead-reckoned to the tick by its age (as received elsewhere).
    dr_age_s: (N,) the dead-reckoning age used for each usable row (s; :func:`reckoning_age`), 0 elsewhere.
    """

    fresh: np.ndarray
    dead_reckoned: np.ndarray
    usable: np.ndarray
    positions: np.ndarray
    dr_age_s: np.ndarray

    @property
    def status(self) -> np.ndarray:
        """(N,) int8 FRESH / DEAD_RECKONED / DROPPED."""
        return _codes(self.fresh, self.dead_reckoned)


def select_states(pos: np.ndarray, vel: np.ndarray, age_s: np.ndarray, stale_s: float) -> StateSelection:
    """Judge N states (pos (N, 2) m, vel (N, 2) m/s, age_s (N,) s) against ``stale_s`` (s)."""
    fresh, extrap = _state_masks(age_s, stale_s)
    usable = fresh | extrap
    # Every usable state is carried to the tick, not only stale ones: a state received 0.2 s
    # late (link jitter, a queue) is 0.4 m behind at 2 m/s, and the law would steer
    # neighbours by where they were. (It did not by itself make a link with 20 % loss and
    # 200 ms jitter safe: that took the lag-aware cap, docs/faults.md.)
    dr_age = np.where(usable, reckoning_age(age_s), 0.0)
    # masks, not codes: at 10,000 UAVs every extra pass over the swarm shows in the tick
    return StateSelection(fresh, extrap, usable, dead_reckon(pos, vel, dr_age, usable), dr_age)


@dataclass(frozen=True)
class ObstacleSelection:
    """The rule applied to M obstacle samples.

    status: (M,) int8 FRESH / DEAD_RECKONED / DROPPED (expired).
    kept:   (M,) bool, status != DROPPED.
    rows:   (K, 5) x, y, vx, vy, radius of the kept rows, in their order, each dead-reckoned
            to the tick by its age (m, m/s).
    dr_age_s: (K,) the dead-reckoning age used for each kept row (s; :func:`reckoning_age`).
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
    # Every kept sample is carried to the tick from its last velocity, fresh ones too, as UAV
    # states are: as received, a sample 47 ms old at the median tick of `up swarm-200` put a
    # 2.5 m/s obstacle 0.12 m behind where it was (docs/daemon.md).
    dr_age = reckoning_age(age[kept])
    out[:, 0:2] = dead_reckon(out[:, 0:2], out[:, 2:4], dr_age, np.ones(dr_age.shape, dtype=bool))
    return ObstacleSelection(status, kept, out, dr_age)


def target_hold_reason(age_s: float | None, target_stale_s: float) -> str:
    """Why every setpoint holds for a target of age ``age_s`` (s; None: none received); '' if usable."""
    if age_s is None:
        return "no target received yet"
    if age_s > target_stale_s:
        return f"target stale: last sample {age_s:.2f} s ago (> target_stale_s {target_stale_s:g} s)"
    return ""


class QueueLateness:
    """How long a queue on the way held each key's samples back, from the sender's own stamps alone.

    Staleness is judged on receipt (a sender's clock may be off or jump), but a sample can be
    received late: a partition that heals within the Zenoh lease keeps the sessions up, and
    the routers then deliver what they queued, seconds old, in a burst "received now"
    (measured across two network namespaces: states 4.9 s old, and a setpoint 4.7 s old,
    all judged fresh on receipt; docs/faults.md). Per key, ``d = rx - t`` (receipt on the
    receiver's clock minus the sender's stamp) is the clock offset plus the delivery delay;
    its smallest value since the key's last reset is the baseline (the fastest delivery seen)
    and a sample's lateness is ``d - baseline`` (s, >= 0). The sender's clock is never compared
    with the receiver's: an offset cancels, a clock stepped forward lowers the baseline at once,
    and a stamp that goes backwards (a clock stepped back, a restarted sender) resets it. A
    backward step smaller than the sample period cannot be told from a delay and shows as up
    to that much lateness. ``max_keys`` bounds the memory (beyond it, new keys count no lateness).
    """

    def __init__(self, max_keys: int = 100_000) -> None:
        self._base: dict[object, tuple[float, float]] = {}  # key -> (baseline d, last stamp t)
        self.max_keys = max_keys
        self.resets = 0  # stamps that went backwards

    def lateness(self, key: object, rx: float, t: float) -> float:
        """Seconds the sample of ``key`` received at ``rx`` (receiver's clock) with stamp ``t`` (sender's) is late."""
        if not (math.isfinite(rx) and math.isfinite(t)):
            return 0.0
        d = rx - t
        got = self._base.get(key)
        if got is None or t < got[1]:
            if got is not None:
                self.resets += 1
            if got is not None or len(self._base) < self.max_keys:
                self._base[key] = (d, t)
            return 0.0
        base = min(got[0], d)
        self._base[key] = (base, t)
        return d - base


def resume_hold_reason(since_gap_s: float | None, settle_s: float) -> str:
    """Why every setpoint still holds ``since_gap_s`` (s) after the target came back from stale ('' to fly).

    After a gap every input comes back within about one telemetry period, not at once; the
    ticks in between would guide the UAVs heard first as if the others were not there.
    Holding ``settle_s`` more lets the whole swarm be heard again first. None: no gap.
    """
    if since_gap_s is None or since_gap_s >= settle_s:
        return ""
    return f"inputs back after a gap: settling for {settle_s:g} s so that every UAV is heard again"


GHOST_S = 10.0  # s: how long a dropped UAV stays a neighbour at its last estimated position


def neighbour_ghosts(pos: np.ndarray, vel: np.ndarray, age_s: np.ndarray, sel: StateSelection,
                     stale_s: float, ghost_s: float = GHOST_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dropped UAVs kept as stationary neighbours: (ghost (N,) bool, positions (N, 2) m, dead-reckoning age (N,) s).

    A UAV whose state is older than 2 stale_s is not guided, but for ``ghost_s`` more it stays
    in the computation as a neighbour, frozen where its last state dead-reckoned to 2 stale_s
    puts it: a vehicle whose telemetry stopped is still in the air, and its own failsafe
    (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT: 0.5 s as the bridge sets them, else 1 s and 3 s) stops it about there. Dropping it
    let its neighbours fly into it (measured at 20 % loss: 0.10 m; docs/faults.md).
    ``sel`` is :func:`select_states`'s; the age column is the dead-reckoning age each row of
    the law uses (``sel.dr_age_s`` where usable, 2 stale_s for a ghost).
    """
    age = np.asarray(age_s, dtype=np.float64)
    usable, positions = sel.usable, sel.positions
    ghost = ~usable & np.isfinite(age) & (age <= ghost_s)
    dr_age = np.where(usable, sel.dr_age_s, 2.0 * stale_s)
    if ghost.any():
        positions = positions.copy()
        positions[ghost] = dead_reckon(pos[ghost], vel[ghost], dr_age[ghost], np.ones(int(ghost.sum()), dtype=bool))
    return ghost, positions, dr_age
