"""The guidance daemon's service: live Zenoh inputs in, the law at a fixed rate, setpoints out.

One tick reads top to bottom: drain the inputs (:mod:`guidance.daemon.ingest`), judge
their age (:mod:`guidance.daemon.freshness`), run the law (:func:`guidance.modes.evaluate`: the
scenario's ``[law] mode``, by default :func:`guidance.law.evaluate` itself) over every
usable UAV, publish the shard's setpoints and one ``TickInputs`` record for ``check``.
It keeps nothing a restart would need; the choices are in docs/daemon.md.
"""

from __future__ import annotations

import logging
import math
import os
import random
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import msgspec
import numpy as np
import zenoh

from guidance import law, modes
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Scenario
from guidance.daemon import freshness
from guidance.daemon.ingest import Inputs
from guidance.daemon.shards import ClaimConflict, ShardClaim, claim_key, format_uav_spec, overlap
from guidance.daemon.transitions import Transitions

__all__ = ["GuidanceDaemon", "TickResult"]

log = logging.getLogger("guidance.daemon")

HOLD = wire.HOLD
_NEW_PUBLISHERS_PER_TICK = 50  # declaring a publisher costs ~1 ms: spread them over ticks


# ----------------------------------------------------------------------------- the tick
@dataclass
class TickResult:
    """What one tick computed for the shard's UAVs (K of them).

    ids:         (K,) UAV ids that got a setpoint, ascending.
    setpoints:   (K, 2) commanded velocity (m/s, swarm frame).
    branch:      (K,) int8: 0 tracking, 1 repelling, 2 hold.
    input_age_s: (K,) age at the tick of the oldest input used for that UAV (s).
    reason:      why the setpoints are "hold" ('' when the law ran).
    t:           the tick's wall time (Unix s), the setpoints' ``t``.
    now:         the tick's time on the receiver's clock (s).
    positions:   (L, 2) the positions the law was given, for ``law_ids`` (all usable UAVs).
    law_ids:     (L,) ids of the UAVs in the computation.
    target:      (4,) x, y, vx, vy given to the law (None on hold).
    obstacles:   (M, 5) rows given to the law.
    """

    ids: np.ndarray
    setpoints: np.ndarray
    branch: np.ndarray
    input_age_s: np.ndarray
    reason: str
    t: float
    now: float
    positions: np.ndarray
    law_ids: np.ndarray
    target: np.ndarray | None
    obstacles: np.ndarray
    extrapolated_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    slot: np.ndarray | None = None  # (K,) mode "slots": each UAV's slot (guidance.modes), else None
    slot_previous: np.ndarray | None = None  # (L,) mode "slots": the assigner's previous slots, law order
    slot_resolve: bool = True  # mode "slots": whether the assignment was due to be solved again
    state_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) age of each UAV's own state
    # which samples the law was given (wire.TickInputs): stamps are the samples' own t
    law_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (L,) stamp of each law UAV's state
    law_extrapolated: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (L,)
    law_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (L,) dead-reckoning age used (0 if fresh)
    target_t: float | None = None  # stamp of the target sample used (None on hold)
    obstacle_names: list[str] = field(default_factory=list)  # (M,) in the rows' order
    obstacle_t: list[float] = field(default_factory=list)  # (M,) stamps
    obstacle_age_s: list[float] = field(default_factory=list)  # (M,) dead-reckoning age used, 0 if none


class GuidanceDaemon:
    """The daemon's work on one open Zenoh session, usable in-process.

    scenario: law gains, ``[guidance]`` timeouts, ``[rates]`` and the key prefix.
    session:  an open ``zenoh.Session``; the caller owns it (closes it).
    uav_ids:  the shard's UAVs; None means every UAV heard of (the shard "all").
    shard:    the shard's name (liveliness ``{prefix}/alive/guidance/{shard}``); defaults
              to "all" or the spec of ``uav_ids``.
    publish:  "keys" (``setpoint/{id}``), "batch" (``setpoints/{shard}``) or "both".
    clock:    receiver's clock (s) for receipt and staleness; wall_clock stamps ``t``.
    claim_timeout_s: how long :meth:`start` waits for other shards to answer.
    publish_inputs: put a :class:`wire.TickInputs` per tick on ``inputs/{shard}`` (for ``check``).
    batch_encoding: the form of the SetpointBatch ("json", the default, or "msgpack", the binary form;
              docs/wire-format.md). State batches are read in either form, whichever arrives.

    Call :meth:`start` (declares everything, refuses a duplicate claim by raising
    :class:`ClaimConflict`), then :meth:`tick_once` or :meth:`run`, then :meth:`close`.
    """

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        uav_ids: Iterable[int] | None = None,
        shard: str | None = None,
        publish: str = "keys",
        rate_hz: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        metrics_period_s: float = 1.0,
        claim_timeout_s: float = 1.0,
        publish_inputs: bool = True,
        batch_encoding: str = "json",
    ) -> None:
        if publish not in ("keys", "batch", "both"):
            raise ValueError(f"publish: expected 'keys', 'batch' or 'both', got {publish!r}")
        if batch_encoding not in wire.BATCH_FORMS:
            raise ValueError(f"batch_encoding: expected one of {', '.join(wire.BATCH_FORMS)}, got {batch_encoding!r}")
        self.batch_encoding = batch_encoding
        self.scenario = scenario
        self.session = session
        self.keys = Keys(scenario.prefix)
        self.uav_ids: set[int] | None = None if uav_ids is None else set(int(i) for i in uav_ids)
        if self.uav_ids is not None and not self.uav_ids:
            raise ValueError("uav_ids: an empty shard guides nothing")
        self.spec = "all" if self.uav_ids is None else format_uav_spec(self.uav_ids)
        self.shard = shard or (self.spec if len(self.spec) <= 64 else f"shard-{min(self.uav_ids)}-{max(self.uav_ids)}")  # type: ignore[arg-type]
        Keys(f"{scenario.prefix}/{self.shard}")  # rejects wildcards in a shard name
        if "/" in self.shard:
            raise ValueError(f"shard {self.shard!r}: one key chunk, no '/'")
        self.publish = publish
        self.publish_inputs = publish_inputs
        self.period = 1.0 / float(rate_hz or scenario.rates.guidance_hz)
        self.clock = clock
        self.wall_clock = wall_clock
        self.metrics_period_s = metrics_period_s
        self.claim_timeout_s = claim_timeout_s
        g = scenario.guidance
        self.stale_s = g.stale_s
        self.target_stale_s = g.target_stale_s
        self.obstacle_stale_s = g.obstacle_stale_s
        self.obstacle_expiry_s = g.obstacle_expiry_s
        self.params = scenario.law_params
        self.mode, self.mode_options = scenario.law.mode, modes.options(scenario.law)  # guidance.modes
        self.slots = modes.slot_assigner(scenario.law)  # mode "slots": slot state across ticks, else None

        self.inputs = Inputs(self.keys, clock)
        self.claim = ShardClaim(shard=self.shard, uavs=self.spec, started=wall_clock(),
                                nonce=random.getrandbits(62), pid=os.getpid())
        self.alive_uavs: set[str] = set()  # last key chunks of present alive/uav tokens
        self._handles: list[object] = []
        self._publishers: dict[int, zenoh.Publisher] = {}
        self._batch_pub: zenoh.Publisher | None = None
        self._metrics_pub: zenoh.Publisher | None = None
        self._inputs_pub: zenoh.Publisher | None = None
        self._own_array: np.ndarray | None = None  # the shard's ids, sorted, built once
        self._started = False
        self._closed = False

        # what the last tick saw, to log transitions once
        self._transitions = Transitions(self.stale_s, self.obstacle_expiry_s, self.alive_uavs, self._liveliness_text)
        # The world's clock (latest WorldStatus and its receipt time), if a world publishes one.
        self._world: tuple[float, wire.WorldStatus] | None = None
        # After the target was stale (a gap), hold stale_s more once it is back (freshness.resume_hold_reason).
        self._target_gap = False
        self._back_since: float | None = None
        # counters
        self.ticks = 0
        self.overruns = 0
        self.missed_ticks = 0
        self.branch_counts: Counter[str] = Counter()
        self.setpoints_published = 0
        self._tick_times: deque[float] = deque(maxlen=4096)
        self._window_tick_times: list[float] = []
        self._window_state_age: list[tuple[float, float]] = []
        self._last_metrics = -math.inf
        self.last_result: TickResult | None = None
        self.last_counts = {"live": 0, "stale": 0, "dropped": 0, "own": 0}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Check the claim, then declare subscribers, token, queryable and publishers."""
        if self._started:
            return
        s, k = self.session, self.keys
        # The claim queryable goes first, so that a shard starting at the same moment sees us.
        self._handles.append(s.declare_queryable(claim_key(k, self.shard), self._on_claim_query))
        self._check_claims()
        lv = s.liveliness()
        # A callback, not the default 256-slot FIFO: more than 256 tokens would hang it.
        self._handles.append(lv.declare_subscriber(k.alive_uav("*"), self._on_uav_liveliness, history=True))
        self._handles.append(s.declare_subscriber(k.state("*"), self.inputs.on_state))
        self._handles.append(s.declare_subscriber(k.state_batch("*"), self.inputs.on_batch))
        self._handles.append(s.declare_subscriber(k.target, self.inputs.on_target))
        self._handles.append(s.declare_subscriber(k.obstacle("*"), self.inputs.on_obstacle))
        self._handles.append(s.declare_subscriber(k.world, self._on_world))
        block = zenoh.CongestionControl.BLOCK  # DROP, the default, loses samples silently
        if self.publish in ("batch", "both"):
            self._batch_pub = s.declare_publisher(
                k.setpoint_batch(self.shard), encoding=wire.encoding_of(wire.SetpointBatch, self.batch_encoding),
                congestion_control=block)
        if self.uav_ids is not None and self.publish in ("keys", "both"):
            for uav in sorted(self.uav_ids):
                self._publisher(uav)
        if self.publish_inputs:
            self._inputs_pub = s.declare_publisher(
                k.tick_inputs(self.shard), encoding=wire.encoding_of(wire.TickInputs), congestion_control=block)
        self._metrics_pub = s.declare_publisher(k.metrics("guidance", self.shard), encoding=wire.encoding_of(wire.Metrics))
        self._handles.append(lv.declare_token(k.alive_guidance(self.shard)))
        self._started = True
        log.info("guidance shard %r started: UAVs %s, %.1f Hz, publishing %s%s under %s",
                 self.shard, self.spec, 1.0 / self.period, self.publish,
                 f" ({self.batch_encoding} batches)" if self._batch_pub is not None else "", k.prefix)

    def close(self) -> None:
        """Undeclare everything this daemon declared (the session stays open)."""
        if self._closed:
            return
        self._closed = True
        for h in reversed(self._handles):
            _undeclare(h)
        for p in list(self._publishers.values()) + [self._batch_pub, self._metrics_pub, self._inputs_pub]:
            if p is not None:
                _undeclare(p)
        self._handles.clear()
        self._publishers.clear()

    def __enter__(self) -> "GuidanceDaemon":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ claims
    def _on_world(self, sample: zenoh.Sample) -> None:
        """Keep the world's latest clock (a few tens of small messages a second: decoded here)."""
        try:
            status = wire.decode(sample.payload.to_bytes(), wire.WorldStatus)
        except wire.WireError as exc:
            self.inputs.dropped[exc.reason] += 1
            return
        self._world = (self.clock(), status)

    def _world_hold(self, now: float) -> str:
        """Why the world's clock says to hold ('' to fly): held before its start, or over."""
        if self._world is None:
            return ""
        rx, status = self._world
        if status.running or now - rx > self.target_stale_s:
            return ""
        if status.st <= 0.0:
            # The world holds the target at t = 0 until every UAV flies: a UAV that is up
            # early must not chase it meanwhile, or the live run starts ahead of simulate.
            return "scenario clock not started (the world holds t = 0 until every UAV flies)"
        return f"scenario over (the world stopped at t = {status.st:g} s)"

    def _on_claim_query(self, query: zenoh.Query) -> None:
        query.reply(claim_key(self.keys, self.shard), msgspec.json.encode(self.claim), encoding="application/json")

    def other_claims(self, timeout_s: float | None = None) -> list[ShardClaim]:
        """The claims of every other shard that answers within ``timeout_s``."""
        out = []
        # target ALL: the default (BEST_MATCHING) may ask only the nearest queryable, which for a shard
        # of the same name is our own, and a conflict by name would go unseen. Consolidation NONE: the
        # default keeps one reply per key, and two shards of one name reply on the same key.
        replies = self.session.get(claim_key(self.keys, "*"), target=zenoh.QueryTarget.ALL,
                                   consolidation=zenoh.ConsolidationMode.NONE,
                                   timeout=timeout_s or self.claim_timeout_s)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                c = msgspec.json.decode(reply.ok.payload.to_bytes(), type=ShardClaim)
            except msgspec.MsgspecError:
                log.warning("ignored a malformed shard claim on %s", reply.ok.key_expr)
                continue
            if c.nonce != self.claim.nonce:
                out.append(c)
        return out

    def _check_claims(self) -> None:
        for other in self.other_claims():
            shared = "the shard name" if other.shard == self.shard else overlap(self.uav_ids, other.uavs)
            if not shared:
                continue
            # The later start refuses; the earlier one keeps guiding.
            if (other.started, other.nonce) < (self.claim.started, self.claim.nonce):
                raise ClaimConflict(
                    f"shard {self.shard!r} (UAVs {self.spec}) overlaps shard {other.shard!r} (UAVs {other.uavs}, "
                    f"pid {other.pid}, running since {time.strftime('%H:%M:%S', time.localtime(other.started))}) "
                    f"on {shared}; two daemons must not guide the same UAV. Stop that one, or pick disjoint --uavs.")
            log.warning("shard %r (UAVs %s) started just after this one and overlaps it on %s; it will refuse",
                        other.shard, other.uavs, shared)

    # ------------------------------------------------------------------ liveliness
    def _on_uav_liveliness(self, sample: zenoh.Sample) -> None:
        uav = self.keys.last_chunk(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive_uavs.add(uav)
        else:
            self.alive_uavs.discard(uav)

    def _liveliness_text(self, uav: int) -> str:
        if str(uav) in self.alive_uavs:
            return f"its link token {self.keys.alive_uav(uav)} is still present (link up, telemetry stopped?)"
        return f"its link token {self.keys.alive_uav(uav)} is absent (link or bridge gone)"

    # ------------------------------------------------------------------ one tick
    def _publisher(self, uav: int) -> zenoh.Publisher:
        p = self._publishers.get(uav)
        if p is None:
            p = self._publishers[uav] = self.session.declare_publisher(
                self.keys.setpoint(uav), encoding=wire.encoding_of(wire.Setpoint),
                congestion_control=zenoh.CongestionControl.BLOCK)
        return p

    def compute(self, now: float | None = None, t: float | None = None) -> TickResult:
        """Drain the inputs and compute the shard's setpoints at ``now`` (receiver's clock)."""
        now = self.clock() if now is None else now
        t = self.wall_clock() if t is None else t
        self.inputs.drain()
        st = self.inputs.states

        # --- UAV states: dead-reckoned q + v*age to the tick; stale ones counted; then dropped
        age = now - st.rx
        sel = freshness.select_states(st.pos, st.vel, age, self.stale_s)
        fresh, extrap, usable, q = sel.fresh, sel.dead_reckoned, sel.usable, sel.positions
        self._transitions.states(st.ids, age, extrap, usable)

        # A dropped UAV stays a neighbour, not guided, where it probably is (freshness.neighbour_ghosts).
        ghost, q, dr_age = freshness.neighbour_ghosts(st.pos, st.vel, age, sel, self.stale_s)
        in_law = usable | ghost
        law_ids = st.ids[in_law]
        q_law = q[in_law]
        age_law = age[in_law]
        if self.uav_ids is None:
            own = np.ones(law_ids.shape[0], dtype=bool)
        else:
            if self._own_array is None:
                self._own_array = np.sort(np.fromiter(self.uav_ids, dtype=np.int64, count=len(self.uav_ids)))
            own = np.isin(law_ids, self._own_array)
        if ghost.any():
            own &= ~ghost[in_law]
        self.last_counts = {"live": int(np.count_nonzero(fresh)), "stale": int(np.count_nonzero(extrap)),
                            "dropped": int(np.count_nonzero(~usable)), "own": int(np.count_nonzero(own))}

        # --- obstacles: fresh as received; stale dead-reckoned; removed after the expiry
        obs_rows, obs_age, obs_names, obs_t, obs_dr = self._obstacles(now)

        # --- target: fresh as received; stale or absent means hold
        tgt = self.inputs.target
        reason = freshness.target_hold_reason(None if tgt is None else now - tgt.rx, self.target_stale_s)
        if not reason:
            reason = self._world_hold(now) or self._settling(now)
        elif tgt is not None:
            self._target_gap, self._back_since = True, None
        own_ids = law_ids[own]
        if own_ids.shape[0] < 2 or bool((own_ids[1:] > own_ids[:-1]).all()):
            order = slice(None)  # already ascending (the usual case: slots follow the ids): no sort, no copy
        else:
            order = np.argsort(own_ids, kind="stable")
        ids_out = own_ids[order]
        own_age = age_law[own][order]
        k = ids_out.shape[0]
        slot_own, previous, resolve = None, None, True
        if reason or k == 0:
            self._transitions.hold(reason)
            setpoints = np.zeros((k, 2))
            branch = np.full(k, HOLD if reason else law.TRACKING, dtype=np.int8)
            input_age = own_age
            target_row = None
        else:
            self._transitions.hold("")
            target_row = np.array([tgt.payload.x, tgt.payload.y, tgt.payload.vx, tgt.payload.vy])
            # The mode sees every usable UAV, not only the shard's: shards given the same inputs agree.
            previous, resolve = self.slots.before(law_ids, t) if self.slots else (None, True)
            res = modes.evaluate(q_law, target_row[0:2], target_row[2:4], obs_rows, self.params, self.mode,
                                 previous=previous, resolve=resolve, **self.mode_options)
            if self.slots:
                self.slots.after(law_ids, res.slot, resolve, t)
                slot_own = res.slot[own][order]
            setpoints = res.setpoints[own][order]
            branch = res.branch[own][order]
            # oldest input the UAV's own setpoint used: its state, the target, the obstacles
            oldest_world = max([now - tgt.rx, *obs_age])
            input_age = np.maximum(own_age, oldest_world)
        return TickResult(ids=ids_out, setpoints=setpoints, branch=branch,
                          input_age_s=np.minimum(input_age, wire.MAX_SPEED_MPS), reason=reason, t=t, now=now,
                          positions=q_law, law_ids=law_ids, target=target_row, obstacles=obs_rows,
                          extrapolated_ids=st.ids[extrap], state_age_s=own_age,
                          law_t=st.t[in_law], law_extrapolated=(extrap | ghost)[in_law], law_age_s=dr_age[in_law],
                          target_t=None if target_row is None else tgt.payload.t,
                          obstacle_names=obs_names, obstacle_t=obs_t, obstacle_age_s=obs_dr,
                          slot=slot_own, slot_previous=previous, slot_resolve=resolve)

    def _settling(self, now: float) -> str:
        """The hold reason while the inputs settle after a gap in the target ('' once settled, or with no gap)."""
        if self._target_gap:
            self._target_gap, self._back_since = False, now
        if self._back_since is None:
            return ""
        reason = freshness.resume_hold_reason(now - self._back_since, self.stale_s)
        if not reason:
            self._back_since = None
        return reason

    def _obstacles(self, now: float) -> tuple[np.ndarray, list[float], list[str], list[float], list[float]]:
        """The obstacle rows (M, 5) the law gets at ``now``, with their ages, names, stamps and dead-reckoning ages."""
        latest = list(self.inputs.obstacles.items())
        ages = np.array([now - o.rx for _, o in latest], dtype=np.float64)
        rows = np.array([(o.payload.x, o.payload.y, o.payload.vx, o.payload.vy, o.payload.radius) for _, o in latest],
                        dtype=np.float64).reshape(-1, 5)
        sel = freshness.select_obstacles(rows, ages, self.obstacle_stale_s, self.obstacle_expiry_s)
        names, stamps = [], []
        for (name, o), kept, a in zip(latest, sel.kept.tolist(), ages.tolist()):
            if not kept:
                self.inputs.forget_obstacle(name)
                self._transitions.obstacle_expired(name, a)
                continue
            self._transitions.obstacle_heard(name)
            names.append(name)
            stamps.append(o.payload.t)
        return sel.rows, ages[sel.kept].tolist(), names, stamps, sel.dr_age_s.tolist()

    def publish_result(self, r: TickResult) -> None:
        """Put the tick's setpoints on the per-UAV keys and/or the shard's batch key."""
        if self.publish in ("keys", "both"):
            # the bytes of wire.encode(Setpoint(...)) per UAV, with the checks done once in numpy
            payloads = wire.encode_setpoints(r.t, r.ids, r.setpoints[:, 0], r.setpoints[:, 1], r.branch, r.input_age_s,
                                             r.reason, r.slot)
            pubs, budget = self._publishers, _NEW_PUBLISHERS_PER_TICK
            for uav, sp in zip(r.ids.tolist(), payloads):
                p = pubs.get(uav)
                if p is None and budget > 0:
                    budget -= 1
                    p = self._publisher(uav)
                if p is not None:
                    p.put(sp)
                else:  # not declared yet (shard "all", a UAV just heard): a plain put this tick
                    self.session.put(self.keys.setpoint(uav), sp, encoding=wire.encoding_of(wire.Setpoint),
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        if self._batch_pub is not None:
            # the bytes of wire.encode(SetpointBatch(...)) (or its binary form), with its checks done in numpy
            self._batch_pub.put(wire.encode_setpoint_batch(r.t, r.ids, r.setpoints[:, 0], r.setpoints[:, 1],
                                                           r.branch, r.input_age_s, r.slot, form=self.batch_encoding))
        self.setpoints_published += r.ids.shape[0]
        if self._inputs_pub is not None and r.ids.shape[0]:
            self._inputs_pub.put(wire.encode(self.tick_inputs(r)))

    def tick_inputs(self, r: TickResult) -> wire.TickInputs:
        """The :class:`wire.TickInputs` record of a tick: which samples, by stamp, the law was given, and the
        dead-reckoning age of each (one number per run of one stamp and one age: a batch is one run)."""
        ids, stamps, ages = r.law_ids, r.law_t, r.law_age_s
        n = ids.shape[0]
        if n:
            cut = np.flatnonzero(np.diff(ids) != 1) + 1  # runs of consecutive ids
            starts = np.concatenate(([0], cut))
            id_runs = np.column_stack((ids[starts], np.diff(np.concatenate((starts, [n]))))).ravel().tolist()
            cut = np.flatnonzero((stamps[1:] != stamps[:-1]) | (ages[1:] != ages[:-1])) + 1  # one stamp, one age
            starts = np.concatenate(([0], cut))
            state_t = stamps[starts].tolist()
            state_n = np.diff(np.concatenate((starts, [n]))).tolist()
            state_age_s = ages[starts].tolist()
        else:
            id_runs, state_t, state_n, state_age_s = [], [], [], []
        ex = r.law_extrapolated
        return wire.TickInputs(
            t=r.t, shard=self.shard, id_runs=id_runs, state_t=state_t, state_n=state_n, state_age_s=state_age_s,
            extrapolated=ids[ex].tolist(), extrapolated_age_s=r.law_age_s[ex].tolist(),
            target_t=r.target_t, reason=r.reason, obstacles=list(r.obstacle_names),
            obstacle_t=list(r.obstacle_t), obstacle_age_s=list(r.obstacle_age_s),
            slot_previous=[] if r.slot_previous is None else r.slot_previous.tolist(), slot_resolve=r.slot_resolve)

    def tick_once(self, now: float | None = None, t: float | None = None) -> TickResult:
        """One tick: compute at ``now`` (default: the clock), publish, count; return what it did."""
        t0 = time.perf_counter()
        r = self.compute(now, t)
        self.publish_result(r)
        dt = time.perf_counter() - t0
        self.ticks += 1
        self._tick_times.append(dt)
        self._window_tick_times.append(dt)
        if r.ids.shape[0]:
            # age of each guided UAV's own newest state when this tick used it
            ages = r.state_age_s
            self._window_state_age.append((float(np.median(ages)), float(ages.max())))
        codes = np.bincount(r.branch.astype(np.int64), minlength=3)
        for name, c in zip(wire.BRANCH_NAMES, codes.tolist()):
            self.branch_counts[name] += c
        self.last_result = r
        return r

    # ------------------------------------------------------------------ the loop
    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Tick at the fixed rate until ``stop`` is set (or ``duration_s`` passes).

        Drift-free: tick k is due at start + k * period, whatever the previous ticks took.
        A tick that ends after the next one was due is an overrun; the slots it covered are
        skipped (counted in ``missed_ticks``), never run in a burst.
        """
        start = self.clock()
        k = 0
        end = math.inf if duration_s is None else start + duration_s
        # slots in the run: an overrun of the last tick does not count slots after the end as missed
        slots = math.inf if duration_s is None else math.ceil(duration_s / self.period - 1e-9)
        while not stop.is_set():
            due = start + k * self.period
            if due >= end:
                break
            wait = due - self.clock()
            if wait > 0 and stop.wait(wait):
                break
            self.tick_once()
            k += 1
            done = self.clock()
            if done > start + k * self.period:
                self.overruns += 1
                behind = max(k, min(int((done - start) / self.period) + 1, slots))
                self.missed_ticks += behind - k
                k = behind
            if done - self._last_metrics >= self.metrics_period_s:
                self.publish_metrics(done)

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> dict[str, object]:
        """Counters and the tick-time percentiles since the last report (s)."""
        window = np.asarray(self._window_tick_times or list(self._tick_times) or [0.0])
        ages = np.asarray(self._window_state_age or [(0.0, 0.0)])
        inp = self.inputs
        counters = inp.counters()
        c = self.last_counts
        return {
            "shard": self.shard,
            "uavs": self.spec,
            "ticks": self.ticks,
            "tick_p50_s": float(np.percentile(window, 50)),
            "tick_p99_s": float(np.percentile(window, 99)),
            "tick_max_s": float(window.max()),
            "state_age_p50_s": float(np.median(ages[:, 0])),  # median over ticks of the per-tick median
            "state_age_max_s": float(ages[:, 1].max()),
            "overruns": self.overruns,
            "missed_ticks": self.missed_ticks,
            "received": counters["received"],
            "dropped": counters["dropped"],
            "superseded": counters["superseded"],
            "late": counters["late"],
            "late_max_s": counters["late_max_s"],
            "uavs_live": c["live"],
            "uavs_stale": c["stale"],
            "uavs_dropped": c["dropped"],
            "uavs_guided": c["own"],
            "branches": dict(self.branch_counts),
            "setpoints_published": self.setpoints_published,
            "obstacles": len(inp.obstacles),
            "hold_reason": self._transitions.hold_reason,
        }

    def publish_metrics(self, now: float | None = None) -> dict[str, object]:
        values = self.metrics()
        self._window_tick_times = []
        self._window_state_age = []
        self._last_metrics = self.clock() if now is None else now
        if self._metrics_pub is not None:
            self._metrics_pub.put(wire.encode(wire.Metrics(t=self.wall_clock(), part="guidance", values=values)))  # type: ignore[arg-type]
        log.info("tick p50 %.2f ms p99 %.2f ms, overruns %d | UAVs live %d stale %d dropped %d guided %d | "
                 "received %s dropped %s superseded %d | branches %s",
                 values["tick_p50_s"] * 1e3, values["tick_p99_s"] * 1e3, values["overruns"], values["uavs_live"],
                 values["uavs_stale"], values["uavs_dropped"], values["uavs_guided"], values["received"],
                 values["dropped"], values["superseded"], values["branches"])
        return values


def _undeclare(handle: object) -> None:
    undeclare = getattr(handle, "undeclare", None)
    if undeclare is None:
        return
    try:
        undeclare()
    except zenoh.ZError as exc:  # already gone with a closed session
        log.debug("undeclare: %s", exc)
