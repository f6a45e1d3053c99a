"""Swarm modes beyond the paper: the law applied so that a large swarm keeps up with a moving target.

Pure numpy/scipy: arrays in, arrays out, no I/O, no clock, no state kept between calls.
Three modes (scenario key ``[law] mode``; docs/swarm-modes.md):

* ``"paper"``: :func:`guidance.law.evaluate` itself, untouched (the default).
* ``"comoving"``: the paper's repelling branch (3.2) applied in the target's frame, each
  cluster drawn to the target as a whole. An agent with a neighbour closer than ``r`` is
  commanded the target's velocity, plus its cluster's drift (:func:`cluster_drift`: a cluster
  is a connected component of the pairs closer than ``r``; its drift is ``xi1`` times the
  vector from its centroid to the target, capped at ``DRIFT_SHARE * (v_max - |v_tar|)``),
  plus the paper's repulsion and obstacle term, through the safety layer, then saturated at
  ``v_max``. Tracking agents get the paper's command unchanged. The drift is a departure
  from issue 9's wording (target velocity plus repulsion only): without it a packed cluster
  stays where it formed in the target's frame, off the target (docs/swarm-modes.md). Every
  member of a cluster gets the same drift and a close pair is always in one cluster, so the
  relative motion of close pairs, what Theorem 2 analyses, is the paper's.
* ``"slots"``: the N points of a hexagonal lattice (spacing ``slot_spacing * r``) nearest
  the target are the slots. Agents are assigned to slots by a minimum-cost assignment
  (:func:`scipy.optimize.linear_sum_assignment`, squared distances) and each runs the paper's
  tracking law 3.1 with its slot as the target (moving with the target's velocity), obstacle
  term included. Rule 3.2 stays the safety layer: an agent with a neighbour closer than
  ``r`` gets the comoving repelling command instead, without the cluster drift (the slots
  are what draws the swarm to the target there).

The slot assignment depends only on the call's inputs (agent order included), so the
daemon's shards, ``simulate`` and ``check`` compute the same one from the same inputs. With
as many slots as agents and squared-distance costs, translating the lattice with the target
adds the same constant to every assignment's cost, so the target's motion alone never
re-assigns a slot; agents that move straight toward their slots keep them too.

Every law computation is a call to :func:`guidance.law.evaluate`; nothing of it is copied. The one
term computed here is comoving's cluster drift: the mean over a cluster of the paper's attraction
``xi1 (q_tar - q_i)`` (eq. 10's gradient), which the law does not compute for repelling agents.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree  # noqa: F401 - loaded with the rest: no tick pays for guidance.law's first tree

from guidance import lag, law

__all__ = ["CLEARANCE_FLOOR", "DRIFT_SHARE", "MODES", "SEPARATION_FLOOR", "SLOT_SPACING", "ModeResult", "REASSIGN_S",
           "SlotAssigner", "assign_slots", "cluster_drift", "evaluate", "free_slots", "keep_apart", "keep_clear",
           "lattice_offsets", "options", "packing_bound", "slot_assigner"]

MODES = ("paper", "comoving", "slots")
REASSIGN_S = 1.0  # s: by default the slot assignment is solved again at most this often ([law] slot_reassign_s)
HYSTERESIS = 0.5  # slot spacings: an agent's previous slot costs this much less (squared) in a new solve
SLOT_SPACING = 1.1  # slot spacing in units of r: a little above r, so agents at their slots have no neighbour
_NO_SATURATION = 1e300  # v_max that never saturates: the law's raw command
_TINY_R = 1e-300  # neighbour radius under which no two distinct agents are neighbours
_NO_OBSTACLES = np.zeros((0, 5))
_PAPER_PARAMS = law.LawParams()
_DENSE_MAX = 250  # agents: up to this many, one dense assignment over all of them
_SECTOR = 100  # above _DENSE_MAX: one dense assignment per angular sector of about this many agents
CLEARANCE_FLOOR = 0.25  # the safety layer's floor on an agent's obstacle clearance, in units of rho0
SEPARATION_FLOOR = 0.5  # the safety layer's floor on a pair's distance, in units of r
_APART_RATE = 1.0  # 1/s: an agent may close on a neighbour at most this times the room above the floor
_APART_PASSES = 10  # rounds of the pairwise cut, all pairs at once (an agent with several neighbours)
DRIFT_SHARE = 0.5  # mode comoving: a cluster's drift is capped at this share of the room v_max - |v_tar|


@dataclass(frozen=True)
class ModeResult:
    """One evaluation of a mode, per agent (N of them).

    setpoints: (N, 2) float64 commanded velocity (m/s).
    branch:    (N,) int8, ``law.TRACKING`` (0) or ``law.REPELLING`` (1): the branch the agent used
               (for comoving and slots, repelling means the comoving repelling command).
    slot:      (N,) int64, the slot (lattice index, :func:`free_slots`) each agent tracks (mode slots), else -1.
    slot_pos:  (N, 2) the slot positions (mode slots), else None.
    law:       the paper law's branch, neighbour counts and obstacle flags on the same inputs
               (its setpoints and saturated flags are the mode's).
    mode:      the mode evaluated.
    """

    setpoints: np.ndarray
    branch: np.ndarray
    slot: np.ndarray
    slot_pos: np.ndarray | None
    law: law.LawResult
    mode: str


def evaluate(
    positions: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacles: np.ndarray,
    params: law.LawParams = _PAPER_PARAMS,
    mode: str = "paper",
    *,
    slot_spacing: float = SLOT_SPACING,
    lag_s: float | None = None,
    accel_mps2: float | None = None,
    lag_frame: str = "ground",
    previous: np.ndarray | None = None,
    resolve: bool = True,
    checked: bool = True,
) -> ModeResult:
    """The setpoints of every agent under ``mode``; inputs as :func:`guidance.law.evaluate`.

    ``lag_s`` and ``accel_mps2`` (both or neither): the lag-aware option, :func:`guidance.lag.brake_cap`
    on the mode's commands (margins 0.5 r to the six nearest neighbours, 0.25 rho0 to obstacles;
    ``lag_frame`` "target", modes comoving and slots only: neighbours' closing speeds taken in the
    target's frame, else over the ground), then saturated at ``v_max`` again.

    ``previous`` (N,) and ``resolve``: mode slots, each agent's slot at the last tick (-1 none)
    and whether the assignment may be solved again (:class:`SlotAssigner`); None: solved afresh.
    """
    res = _evaluate_mode(positions, target_pos, target_vel, obstacles, params, mode, slot_spacing, previous, resolve,
                         checked)
    if lag_s is None and accel_mps2 is None:
        return res
    if lag_s is None or accel_mps2 is None:
        raise ValueError("lag_s and accel_mps2: give both or neither")
    q = np.asarray(positions, dtype=np.float64)
    obs = np.asarray(obstacles, dtype=np.float64).reshape(-1, 5) if obstacles is not None else _NO_OBSTACLES
    if lag_frame not in ("ground", "target") or (lag_frame == "target" and mode == "paper"):
        raise ValueError(f"lag_frame {lag_frame!r}: expected 'ground', or 'target' in modes comoving and slots")
    # Modes comoving and slots fly the formation with the target: there, optionally, neighbours are
    # judged in its frame (valid for vehicles that follow the frame alike: docs/swarm-modes.md).
    frame = np.asarray(target_vel, dtype=np.float64).reshape(2) if lag_frame == "target" else None
    u = lag.brake_cap(res.setpoints, q, obs, lag_s, accel_mps2, 0.5 * params.r, 0.25 * params.rho0, frame)
    speed = np.hypot(u[:, 0], u[:, 1])
    over = speed > params.v_max
    u[over] *= (params.v_max / speed[over])[:, None]
    u = np.where(np.isfinite(u), u, res.setpoints)
    return dataclasses.replace(res, setpoints=u, law=dataclasses.replace(res.law, setpoints=u))


def options(spec: object) -> dict[str, float | None]:
    """The keyword options of :func:`evaluate` from a scenario's ``[law]`` section (``Scenario.law``)."""
    return {"slot_spacing": spec.slot_spacing, "lag_s": spec.lag_s, "accel_mps2": spec.accel_mps2,  # type: ignore[attr-defined]
            "lag_frame": spec.lag_frame}  # type: ignore[attr-defined]


def _evaluate_mode(positions: np.ndarray, target_pos: np.ndarray, target_vel: np.ndarray, obstacles: np.ndarray,
                   params: law.LawParams, mode: str, slot_spacing: float, previous: np.ndarray | None,
                   resolve: bool, checked: bool) -> ModeResult:
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if checked:
        positions, target_pos, target_vel, obstacles = law.validate_inputs(positions, target_pos, target_vel, obstacles)
    n = positions.shape[0]
    if mode == "paper":
        res = law.evaluate(positions, target_pos, target_vel, obstacles, params, checked=False)
        return ModeResult(res.setpoints, res.branch, np.full(n, -1, dtype=np.int64), None, res, mode)
    # The law's unsaturated command: rep - push for repelling agents (eq. 18), 3.1 for the others.
    raw = law.evaluate(positions, target_pos, target_vel, obstacles,
                       dataclasses.replace(params, v_max=_NO_SATURATION), checked=False)
    repelling = raw.branch == law.REPELLING
    u = raw.setpoints.copy()
    if repelling.any():
        pairs = law.close_pairs(positions, params.r)
        u[repelling] += target_vel  # 3.2 in the target's frame
        if mode == "comoving":  # ... and each cluster drawn to the target as a whole (slots: by its slots)
            cap = DRIFT_SHARE * max(params.v_max - math.hypot(*np.asarray(target_vel, dtype=np.float64)), 0.0)
            u[repelling] += cluster_drift(positions, target_pos, pairs, params.xi1, cap)[repelling]
        safe = keep_apart(keep_clear(u, positions, obstacles, CLEARANCE_FLOOR * params.rho0), positions, params.r,
                          pairs=pairs)
        u[repelling] = safe[repelling]
    slot = np.full(n, -1, dtype=np.int64)
    slot_pos = None
    if mode == "slots" and n:
        offsets, index = free_slots(n, slot_spacing * params.r, target_pos, obstacles, params.rho0)
        prev_col = None
        if previous is not None:  # lattice indices to columns of offsets (-1: not among this tick's slots)
            where = {k: c for c, k in enumerate(index.tolist())}
            prev_col = np.fromiter((where.get(k, -1) for k in np.asarray(previous).tolist()), dtype=np.int64, count=n)
        col = assign_slots(positions - target_pos, offsets, prev_col, resolve)
        slot, slot_pos = index[col], target_pos + offsets[col]
        track = ~repelling
        if track.any():
            u[track] = _track_slots(positions[track], slot_pos[track], target_vel, obstacles, params)
    with np.errstate(over="ignore", invalid="ignore"):
        speed = np.hypot(u[:, 0], u[:, 1])
        saturated = speed > params.v_max
        if saturated.any():
            u[saturated] *= (params.v_max / speed[saturated])[:, None]  # Theorem 3, as the law saturates
    bad = ~np.all(np.isfinite(u), axis=1)
    if bad.any():  # coordinates near the float64 limit: the paper law's own far-field answer
        u[bad] = law.evaluate(positions, target_pos, target_vel, obstacles, params, checked=False).setpoints[bad]
    result = dataclasses.replace(raw, setpoints=u, saturated=saturated)
    return ModeResult(u, raw.branch, slot, slot_pos, result, mode)


def _track_slots(q: np.ndarray, slots: np.ndarray, target_vel: np.ndarray, obstacles: np.ndarray,
                 p: law.LawParams) -> np.ndarray:
    """Law 3.1 (unsaturated) for each agent with its own slot as the target, moving with the target.

    One call of the law with a target per agent, the obstacles included and no neighbours
    (``r`` below any distance): the tracking branch for every agent.
    """
    p_track = dataclasses.replace(p, v_max=_NO_SATURATION, r=_TINY_R)
    return law.evaluate(q, slots, target_vel, obstacles, p_track, checked=False).setpoints


def keep_apart(u: np.ndarray, q: np.ndarray, r: float,
               pairs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The safety layer's pairwise cut: no pair closer than r closes faster than its room allows.

    For every pair closer than ``r`` (m), with n the unit vector from i to j, the rate at which
    the pair closes, ``(u_i - u_j) . n``, is cut down to ``2 * _APART_RATE * (d - SEPARATION_FLOOR * r)``
    (negative below the floor: they must part), half on each agent. It is a relative speed, so
    the cut is the same in every frame (the target's included), and it makes room: the agent
    in front is pushed on as much as the one behind is held back, so a push travels through a
    packed group instead of pressing two agents together. Why: the obstacle push of eq. 18 is
    not bounded while a neighbour's repulsion between 0.4 r and r is weak, so an agent driven
    by an obstacle came within 0.38 r of a neighbour (swarm-200). Up to ``_APART_PASSES`` rounds,
    every pair cut at once, settle agents with several neighbours. ``pairs``: ``law.close_pairs(q, r)``
    if the caller has it already. Returns a new (N, 2) array.
    """
    i, j = law.close_pairs(q, r) if pairs is None else pairs
    out = np.array(u, dtype=np.float64, copy=True)
    if i.size == 0:
        return out
    rel = q[j] - q[i]
    d = np.hypot(rel[:, 0], rel[:, 1])
    ok = d > 0
    i, j, rel, d = i[ok], j[ok], rel[ok], d[ok]
    n = rel / d[:, None]
    limit = 2.0 * _APART_RATE * (d - SEPARATION_FLOOR * r)
    size = out.shape[0]
    for _ in range(_APART_PASSES):
        closing = ((out[i] - out[j]) * n).sum(axis=1)
        cut = np.maximum(closing - limit, 0.0)
        if not cut.any():
            break
        half = 0.5 * cut
        for c in (0, 1):  # bincount: the per-agent sums of np.add.at, several times faster
            w = half * n[:, c]
            out[:, c] += np.bincount(j, w, size) - np.bincount(i, w, size)
    return out


def cluster_drift(q: np.ndarray, target_pos: np.ndarray, pairs: tuple[np.ndarray, np.ndarray], gain: float,
                  cap: float) -> np.ndarray:
    """Mode comoving's pull on repelling agents: one velocity per cluster, toward the target, (N, 2) m/s.

    A cluster is a connected component of the graph whose edges are ``pairs`` (every pair
    closer than ``r``, :func:`guidance.law.close_pairs`), found by
    :func:`scipy.sparse.csgraph.connected_components`. Its velocity is the mean over its members
    of the paper's attraction ``gain * (q_tar - q_i)`` (law 3.1's xi1 term, eq. 10), i.e. ``gain``
    times the vector from the cluster's centroid to the target, capped at ``cap`` m/s. Every
    member of a cluster gets the same velocity and a pair closer than ``r`` is always in one
    cluster, so no close pair's relative motion changes: the cluster moves as a block.
    An agent with no neighbour is a cluster of its own (its drift is its own attraction).
    """
    q = np.asarray(q, dtype=np.float64)
    n = q.shape[0]
    i, j = pairs
    graph = coo_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    pull = np.broadcast_to(np.asarray(target_pos, dtype=np.float64), q.shape) - q
    size = np.bincount(label, minlength=count).astype(np.float64)
    drift = np.column_stack([np.bincount(label, pull[:, c], count) for c in (0, 1)]) * (gain / size)[:, None]
    speed = np.hypot(drift[:, 0], drift[:, 1])
    over = speed > cap
    drift[over] *= (cap / speed[over])[:, None]
    return drift[label]


def keep_clear(u: np.ndarray, q: np.ndarray, obstacles: np.ndarray, floor_m: float) -> np.ndarray:
    """The safety layer's obstacle cut: no agent closes on an obstacle faster than its room above ``floor_m``.

    Per (agent, obstacle) with clearance c (m), the agent's speed toward the obstacle's centre
    relative to the obstacle, ``(u - v_obs) . n``, is cut down to ``_APART_RATE * (c - floor_m)``.
    Applied before :func:`keep_apart`, which then passes a push on to the neighbours in the way.
    """
    out = np.array(u, dtype=np.float64, copy=True)
    for ob in obstacles:
        d, n, ok = lag.unit_towards(ob[None, 0:2] - q)
        own = n[:, 0] * ob[2] + n[:, 1] * ob[3]  # the obstacle's own speed along n
        out = lag.cap_along(out, n, np.where(ok, _APART_RATE * (d - ob[4] - floor_m) + own, np.inf))
    return out


@functools.lru_cache(maxsize=32)
def _lattice(n: int, spacing: float) -> np.ndarray:
    """The n points of a hexagonal lattice of the given spacing nearest its lattice point at the origin.

    Ties in distance are broken by angle, so the set and its order are deterministic.
    """
    if n <= 0:
        return np.zeros((0, 2))
    rings = math.ceil(math.sqrt(n * math.sqrt(3.0) / (2.0 * math.pi))) + 2
    i, j = np.meshgrid(np.arange(-2 * rings, 2 * rings + 1), np.arange(-2 * rings, 2 * rings + 1), indexing="ij")
    i, j = i.ravel().astype(np.float64), j.ravel().astype(np.float64)
    pts = np.column_stack([i + 0.5 * j, j * (math.sqrt(3.0) / 2.0)])  # unit spacing
    d = np.round(np.hypot(pts[:, 0], pts[:, 1]), 9)
    ang = np.round(np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * math.pi), 9)
    order = np.lexsort((ang, d))[:n]
    out = pts[order] * spacing
    out.flags.writeable = False
    return out


def lattice_offsets(n: int, spacing: float) -> np.ndarray:
    """(n, 2) read-only: the slots' offsets from the target (m), nearest first."""
    return _lattice(int(n), float(spacing))


def free_slots(n: int, spacing: float, target_pos: np.ndarray, obstacles: np.ndarray,
               band: float) -> tuple[np.ndarray, np.ndarray]:
    """The n lattice slots nearest the target whose clearance to every obstacle exceeds ``band`` (m).

    Returns their offsets from the target (n, 2) and their lattice indices (n,) (the slot
    numbers: index k is ``lattice_offsets(k + 1, spacing)[k]``, the same slot at every tick).
    A slot inside an obstacle's influence band would press its agent against the obstacle
    and its neighbours; the next lattice points outside take its place.
    """
    if obstacles.shape[0] == 0:
        return lattice_offsets(n, spacing), np.arange(n)
    extra = 0
    for _ in range(8):  # bounded: each round only adds the slots the last round found blocked
        pts = lattice_offsets(n + extra, spacing)
        at = target_pos + pts
        clear = np.hypot(at[:, None, 0] - obstacles[None, :, 0], at[:, None, 1] - obstacles[None, :, 1]) - obstacles[None, :, 4]
        free = np.flatnonzero(~(clear <= band).any(axis=1))
        if free.size >= n:
            return pts[free[:n]], free[:n]
        extra += n - free.size
    return lattice_offsets(n, spacing), np.arange(n)  # obstacles cover the whole neighbourhood: the plain lattice


def packing_bound(n: int, r: float) -> float:
    """Mean distance (m) to the centre of the n hexagonal-lattice points at spacing r nearest to it.

    The tightest gathering n agents at least r apart can make around a target (issue 9):
    6.2 m for 50 agents and 12.4 m for 200 at r = 2.5 m.
    """
    if n <= 0:
        return 0.0
    pts = lattice_offsets(n, r)
    return float(np.hypot(pts[:, 0], pts[:, 1]).mean())


def assign_slots(rel: np.ndarray, offsets: np.ndarray, previous: np.ndarray | None = None,
                 resolve: bool = True) -> np.ndarray:
    """Column of ``offsets`` per agent minimising the sum of squared distances (agents rel to the target).

    ``previous``: (N,) each agent's column at the last tick, -1 for none. With ``resolve``
    False and every agent holding a distinct previous column, that assignment is kept as it
    is (the re-assignment rate is bounded by the caller, :class:`SlotAssigner`). Else the
    assignment is solved again, each agent's previous column ``HYSTERESIS`` slot spacings
    cheaper (squared), so that it changes only for a clear gain.

    Dense :func:`linear_sum_assignment` up to ``_DENSE_MAX`` agents. Above, agents and slots
    are each sorted by bearing and cut into equal-count angular sectors of about ``_SECTOR``;
    sector k's agents are assigned to sector k's slots, densely. That is the same minimum-cost
    problem restricted to each sector (near-optimal, not optimal), at a cost linear in N.
    Deterministic for the same inputs in the same order.
    """
    n = rel.shape[0]
    if previous is not None:
        previous = np.asarray(previous, dtype=np.int64)
        held = (previous >= 0) & (previous < n)
        if not resolve and held.all() and np.unique(previous).size == n:
            return previous.copy()
        step = float(np.min(np.hypot(offsets[1:, 0] - offsets[0, 0], offsets[1:, 1] - offsets[0, 1]))) if n > 1 else 0.0
        bonus = (HYSTERESIS * step) ** 2
    else:
        held, bonus = np.zeros(n, dtype=bool), 0.0
        previous = np.full(n, -1, dtype=np.int64)
    out = np.empty(n, dtype=np.int64)
    if n <= _DENSE_MAX:
        _assign_dense(rel, offsets, np.arange(n), np.arange(n), out, previous, held, bonus)
        return out
    blocks = -(-n // _SECTOR)
    # Sectors by bearing about each set's own centroid: a translation of the target (or of the
    # whole swarm) then changes no sector, so it re-assigns no slot here either.
    ra, so = rel - rel.mean(axis=0), offsets - offsets.mean(axis=0)
    a_order = np.lexsort((np.arange(n), np.arctan2(ra[:, 1], ra[:, 0])))
    s_order = np.lexsort((np.arange(n), np.arctan2(so[:, 1], so[:, 0])))
    for a_idx, s_idx in zip(np.array_split(a_order, blocks), np.array_split(s_order, blocks)):
        _assign_dense(rel, offsets, a_idx, s_idx, out, previous, held, bonus)
    return out


class SlotAssigner:
    """The slot assignment kept across ticks by whoever runs mode "slots" (the daemon, simulate).

    Slots are lattice indices (:func:`free_slots`), so a slot is the same lattice point from
    one tick to the next. At most every ``period_s`` (s) the assignment is solved again (with
    hysteresis, :func:`assign_slots`); in between each agent keeps its slot unless the
    assignment became invalid (an agent new, gone or without a slot, a slot blocked by an
    obstacle), which forces a solve. :meth:`before` gives the two inputs :func:`evaluate` takes
    for it (``previous``, ``resolve``), which the daemon also records for ``check``; the result
    is a pure function of them and the tick's inputs.
    """

    def __init__(self, period_s: float = REASSIGN_S) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: expected a finite number of seconds > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self._slot: dict[int, int] = {}
        self._solved_at: float | None = None

    def before(self, ids: list[int] | np.ndarray, t: float) -> tuple[np.ndarray, bool]:
        """(previous slot per agent in ``ids`` order, -1 for none; whether a solve is due at ``t`` s)."""
        ids = np.asarray(ids, dtype=np.int64).tolist()
        previous = np.fromiter((self._slot.get(i, -1) for i in ids), dtype=np.int64, count=len(ids))
        due = self._solved_at is None or not (0.0 <= t - self._solved_at < self.period_s)
        return previous, due

    def after(self, ids: list[int] | np.ndarray, slot: np.ndarray, resolved: bool, t: float) -> None:
        """Keep the slots just used (``ModeResult.slot``); ``resolved``: the solve :meth:`before` said was due."""
        self._slot = dict(zip(np.asarray(ids, dtype=np.int64).tolist(), np.asarray(slot).tolist()))
        if resolved:
            self._solved_at = float(t)


def slot_assigner(spec: object) -> SlotAssigner | None:
    """The :class:`SlotAssigner` a scenario's ``[law]`` section (``Scenario.law``) asks for: in mode "slots", one
    that solves again at most every ``slot_reassign_s``; None in the other modes (no slot state)."""
    if spec.mode != "slots":  # type: ignore[attr-defined]
        return None
    return SlotAssigner(spec.slot_reassign_s)  # type: ignore[attr-defined]


def _assign_dense(rel: np.ndarray, offsets: np.ndarray, a_idx: np.ndarray, s_idx: np.ndarray,
                  out: np.ndarray, previous: np.ndarray, held: np.ndarray, bonus: float) -> None:
    d = rel[a_idx, None, :] - offsets[None, s_idx, :]
    cost = d[..., 0] ** 2 + d[..., 1] ** 2
    if bonus > 0.0:
        keep = previous[a_idx][:, None] == s_idx[None, :]
        keep &= held[a_idx][:, None]
        cost = np.where(keep, cost - bonus, cost)
    rows, cols = linear_sum_assignment(cost)
    out[a_idx[rows]] = s_idx[cols]
