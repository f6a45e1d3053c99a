"""``swarm-guidance check LOG``: re-run the law offline on a run's recorded inputs and compare.

Each recorded setpoint tick is recomputed either exactly, from the daemon's
:class:`wire.TickInputs` record of the samples it used, or by rebuilding its inputs from
receive times with the daemon's own rule (:mod:`guidance.daemon.freshness`). How, and what
is reported: docs/run-log.md ("swarm-guidance check").
"""

from __future__ import annotations

import argparse
import bisect
import json
import logging
import math
import sys
from dataclasses import asdict, dataclass, field
from typing import Any

import msgspec
import numpy as np

from guidance import law, modes
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Guidance, Law, Scenario, ScenarioError, load_scenario
from guidance.daemon import freshness
from guidance.logs.runlog import RunLog, RunLogError, read_run_log

__all__ = ["CheckReport", "check_run", "load_check_scenario", "register", "cmd_check"]

log = logging.getLogger("guidance.check")



@dataclass
class Difference:
    t: float  # s from the log's first sample
    tick_t: float  # the setpoint's own t
    id: int
    recorded: tuple[float, float]
    recomputed: tuple[float, float]
    recorded_branch: str
    recomputed_branch: str
    diff_mps: float


@dataclass
class CheckReport:
    log: str
    scenario: str
    tol_mps: float
    window_s: float
    ticks: int = 0
    setpoints: int = 0
    compared: int = 0
    differences: int = 0
    branch_mismatches: int = 0
    max_diff_mps: float = 0.0
    first_difference_t_s: float | None = None
    first_difference: Difference | None = None
    worst: Difference | None = None
    resolved_by_window: int = 0
    without_state: int = 0  # a setpoint for a UAV whose state the log does not have at its tick
    hold_ticks: int = 0
    exact_ticks: int = 0  # ticks recomputed from the daemon's TickInputs record
    reconstructed_ticks: int = 0  # ticks recomputed from receive times
    inputs_not_in_log: int = 0  # ticks with a record naming a sample the log lacks (reconstructed instead)
    problems: list[str] = field(default_factory=list)

    @property
    def agrees(self) -> bool:
        return self.differences == 0

    def to_json(self) -> dict:
        d = asdict(self)
        d["agrees"] = self.agrees
        return d

    def lines(self) -> list[str]:
        out = [f"check {self.log} against the law of {self.scenario}:",
               f"  {self.compared} setpoints compared in {self.ticks} ticks (tolerance {self.tol_mps:g} m/s)",
               f"  inputs: {self.exact_ticks} ticks from the daemon's record of the samples it used, "
               f"{self.reconstructed_ticks} rebuilt from receive times"]
        if self.inputs_not_in_log:
            out.append(f"  {self.inputs_not_in_log} ticks named samples the log lacks (the recorder missed them): "
                       "rebuilt from receive times")
        if self.differences:
            out.append(f"  DIFFER: {self.differences} setpoints ({self.branch_mismatches} with another branch), "
                       f"max difference {self.max_diff_mps:.6g} m/s, first at t = {self.first_difference_t_s:.3f} s")
            w = self.worst
            if w is not None:
                out.append(f"  worst: UAV {w.id} at t = {w.t:.3f} s: recorded {w.recorded[0]:.6f}, {w.recorded[1]:.6f} "
                           f"({w.recorded_branch}), recomputed {w.recomputed[0]:.6f}, {w.recomputed[1]:.6f} "
                           f"({w.recomputed_branch})")
        else:
            out.append(f"  agree: max difference {self.max_diff_mps:.3g} m/s")
        if self.resolved_by_window:
            out.append(f"  {self.resolved_by_window} agreed only with inputs {self.window_s * 1e3:g} ms to one side "
                       "of the tick (receipt-time ambiguity)")
        if self.hold_ticks:
            out.append(f"  {self.hold_ticks} ticks held (no fresh target)")
        if self.without_state:
            out.append(f"  {self.without_state} setpoints for UAVs without a usable state in the log: not compared")
        out.extend(f"  note: {p}" for p in self.problems)
        return out


class _Stream:
    """One input key's samples in log-time order: times (K,) and rows (K, C)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.rows: list[tuple[float, ...]] = []

    def freeze(self) -> None:
        order = sorted(range(len(self.t)), key=lambda i: self.t[i])
        self.t = [self.t[i] for i in order]
        self.rows = [self.rows[i] for i in order]

    def at(self, when: float) -> tuple[float, tuple[float, ...]] | None:
        """The latest (log time, row) at or before ``when``."""
        k = bisect.bisect_right(self.t, when) - 1
        return None if k < 0 else (self.t[k], self.rows[k])


class _ByStamp:
    """Samples by (name, stamp): the row a sender stamped ``t``, as :class:`wire.TickInputs` names it.

    A name and stamp seen twice with different contents (a sender that stamps two samples
    alike) is ambiguous: the one logged last at or before the record is taken, and counted.
    """

    def __init__(self) -> None:
        self.rows: dict[tuple[object, float], tuple[float, ...]] = {}
        self.clashes: dict[tuple[object, float], list[tuple[float, tuple[float, ...]]]] = {}
        self.first_log: dict[tuple[object, float], float] = {}

    def add(self, name: object, stamp: float, log_time: float, row: tuple[float, ...]) -> None:
        key = (name, stamp)
        old = self.rows.get(key)
        if old is None:
            self.rows[key] = row
            self.first_log[key] = log_time
        elif old != row:
            c = self.clashes.setdefault(key, [(self.first_log[key], old)])
            c.append((log_time, row))

    def get(self, name: object, stamp: float, before: float) -> tuple[tuple[float, ...] | None, bool]:
        """(row or None if not logged, whether it was ambiguous)."""
        key = (name, stamp)
        c = self.clashes.get(key)
        if c is None:
            return self.rows.get(key), False
        fit = [r for lt, r in sorted(c, key=lambda x: x[0]) if lt <= before]
        return (fit[-1] if fit else c[-1][1]), True


@dataclass
class _Tick:
    t: float
    log_time: float
    entries: list[tuple[int, float, float, int]]  # id, vx, vy, branch code


@dataclass
class _Collected:
    states: dict[int, _Stream]
    order: list[int]  # UAV ids in the order first heard, as the daemon's slots
    target: _Stream
    obstacles: dict[str, _Stream]
    ticks: list[_Tick]
    bad: int
    state_by_stamp: _ByStamp = field(default_factory=_ByStamp)
    target_by_stamp: _ByStamp = field(default_factory=_ByStamp)
    obstacle_by_stamp: _ByStamp = field(default_factory=_ByStamp)
    records: dict[float, tuple[float, wire.TickInputs]] = field(default_factory=dict)  # tick t -> (log time, record)
    record_clashes: int = 0


def _collect(runlog: RunLog) -> _Collected:
    keys = Keys(runlog.prefix)
    p = keys.prefix + "/"
    c = _Collected(states={}, order=[], target=_Stream(), obstacles={}, ticks=[], bad=0)
    states, order, target, obstacles = c.states, c.order, c.target, c.obstacles
    ticks: dict[float, _Tick] = {}

    def state(uid: int, lt: float, stamp: float, row: tuple[float, ...]) -> None:
        s = states.get(uid)
        if s is None:
            s = states[uid] = _Stream()
            order.append(uid)
        s.t.append(lt)
        s.rows.append(row)
        c.state_by_stamp.add(uid, stamp, lt, row)

    def tick(t: float, lt: float, entry: tuple[int, float, float, int]) -> None:
        k = ticks.get(t)
        if k is None:
            k = ticks[t] = _Tick(t, lt, [])
        k.entries.append(entry)

    for s in sorted(runlog.samples, key=lambda s: s.log_time_s):
        if not s.key.startswith(p):
            continue
        rest = s.key[len(p):]
        try:
            if rest.startswith("state/"):
                m = wire.decode(s.payload, wire.UavState)
                if rest[len("state/"):] != str(m.id):
                    raise wire.WireError("key_mismatch", rest)  # the daemon drops these
                state(m.id, s.log_time_s, m.t, (m.x, m.y, m.vx, m.vy))
            elif rest.startswith("states/"):
                b = wire.decode(s.payload, wire.StateBatch)
                if len(set(b.ids)) != len(b.ids):
                    raise wire.WireError("schema", "duplicate ids")  # the daemon drops these
                for i, uid in enumerate(b.ids):
                    state(uid, s.log_time_s, b.t, (b.x[i], b.y[i], b.vx[i], b.vy[i]))
            elif rest == "target":
                m = wire.decode(s.payload, wire.Target)
                target.t.append(s.log_time_s)
                target.rows.append((m.x, m.y, m.vx, m.vy))
                c.target_by_stamp.add("", m.t, s.log_time_s, (m.x, m.y, m.vx, m.vy))
            elif rest.startswith("obstacle/"):
                m = wire.decode(s.payload, wire.ObstacleState)
                if rest[len("obstacle/"):] != m.name:
                    raise wire.WireError("key_mismatch", rest)
                o = obstacles.setdefault(m.name, _Stream())
                o.t.append(s.log_time_s)
                o.rows.append((m.x, m.y, m.vx, m.vy, m.radius))
                c.obstacle_by_stamp.add(m.name, m.t, s.log_time_s, (m.x, m.y, m.vx, m.vy, m.radius))
            elif rest.startswith("setpoint/"):
                m = wire.decode(s.payload, wire.Setpoint)
                tick(m.t, s.log_time_s, (m.id, m.vx, m.vy, wire.BRANCH_CODES[m.branch]))
            elif rest.startswith("setpoints/"):
                b = wire.decode(s.payload, wire.SetpointBatch)
                for i, uid in enumerate(b.ids):
                    tick(b.t, s.log_time_s, (uid, b.vx[i], b.vy[i], b.branch[i]))
            elif rest.startswith("inputs/"):
                r = wire.decode(s.payload, wire.TickInputs)
                old = c.records.get(r.t)
                if old is None:
                    c.records[r.t] = (s.log_time_s, r)
                elif old[1] != r:
                    c.record_clashes += 1  # two shards with one tick time: which setpoints are whose is unknown
        except wire.WireError:
            c.bad += 1  # the daemon would have dropped it too
    for st in states.values():
        st.freeze()
    target.freeze()
    for o in obstacles.values():
        o.freeze()
    c.ticks = sorted(ticks.values(), key=lambda k: k.t)
    return c


_Inputs = tuple[list[int], np.ndarray, "tuple[float, ...] | None", np.ndarray]


def _latest(streams: dict[Any, _Stream], names: list[Any], when: float,
            width: int) -> tuple[list[Any], np.ndarray, np.ndarray]:
    """The names with a sample at or before ``when``, their log times (K,) and rows (K, width)."""
    got = [(name, streams[name].at(when)) for name in names]
    got = [(name, s) for name, s in got if s is not None]
    rx = np.array([s[0] for _, s in got], dtype=np.float64)
    rows = np.array([s[1] for _, s in got], dtype=np.float64).reshape(-1, width)
    return [name for name, _ in got], rx, rows


def _inputs_at(when: float, c: _Collected, g: Guidance) -> _Inputs:
    """What the daemon would have used at ``when``: ids, positions (L, 2), target row or None, obstacles (M, 5).

    The daemon's own rule (:mod:`guidance.daemon.freshness`) applied to the log's receive times.
    """
    uids, rx, st = _latest(c.states, c.order, when, 4)
    sel = freshness.select_states(st[:, 0:2], st[:, 2:4], when - rx, g.stale_s)
    # dropped UAVs stay stationary neighbours for a while, as in the daemon
    ghost, q, _ = freshness.neighbour_ghosts(st[:, 0:2], st[:, 2:4], when - rx, sel, g.stale_s)
    usable = sel.usable | ghost
    ids = np.asarray(uids, dtype=np.int64)[usable].tolist()
    tg = c.target.at(when)
    hold = freshness.target_hold_reason(None if tg is None else when - tg[0], g.target_stale_s)
    target_row = None if hold else tg[1]  # type: ignore[index]
    _, rx, obs = _latest(c.obstacles, sorted(c.obstacles), when, 5)
    obs_sel = freshness.select_obstacles(obs, when - rx, g.obstacle_stale_s, g.obstacle_expiry_s)
    return ids, q[usable], target_row, obs_sel.rows


def _inputs_recorded(rec: wire.TickInputs, before: float, c: _Collected) -> tuple[_Inputs | None, str, int]:
    """The samples a :class:`wire.TickInputs` names, as the daemon gave them to the law.

    Returns (inputs, '', ambiguous) or (None, what is missing, ambiguous). Positions are
    dead-reckoned exactly as the daemon did (:func:`freshness.dead_reckon`) with the recorded ages.
    """
    ids = rec.ids()
    ambiguous = 0
    st = np.empty((len(ids), 4))
    recorded_ages = rec.ages()
    if recorded_ages is not None:  # every row carried to the tick by its age (state_age_s)
        age, moved, ex = np.asarray(recorded_ages, dtype=np.float64), np.ones(len(ids), dtype=bool), {}
    else:  # a daemon from before: only the extrapolated rows were dead-reckoned
        age, moved = np.zeros(len(ids)), np.zeros(len(ids), dtype=bool)
        ex = dict(zip(rec.extrapolated, rec.extrapolated_age_s))
    get = c.state_by_stamp.get
    for k, (uid, stamp) in enumerate(zip(ids, rec.stamps())):
        row, amb = get(uid, stamp, before)
        if row is None:
            return None, f"state of UAV {uid} stamped {stamp!r}", ambiguous
        ambiguous += amb
        st[k] = row
        a = ex.get(uid)
        if a is not None:
            age[k], moved[k] = a, True
    q = freshness.dead_reckon(st[:, 0:2], st[:, 2:4], age, moved)
    target_row = None
    if rec.target_t is not None:
        target_row, amb = c.target_by_stamp.get("", rec.target_t, before)
        ambiguous += amb
        if target_row is None:
            return None, f"target sample stamped {rec.target_t!r}", ambiguous
    rows = []
    for name, stamp in zip(rec.obstacles, rec.obstacle_t):
        row, amb = c.obstacle_by_stamp.get(name, stamp, before)
        ambiguous += amb
        if row is None:
            return None, f"obstacle {name!r} stamped {stamp!r}", ambiguous
        rows.append(row)
    obs = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    obs_age = np.asarray(rec.obstacle_age_s, dtype=np.float64)
    obs[:, 0:2] = freshness.dead_reckon(obs[:, 0:2], obs[:, 2:4], obs_age, obs_age > 0)
    return (ids, q, target_row, obs), "", ambiguous


_SlotState = tuple[list[int], np.ndarray, bool]  # the law's ids, their slots, whether the tick solved again
_Expected = tuple[dict[int, tuple[float, float, int]], bool, "_SlotState | None"]


def _evaluate(inputs: _Inputs, params: law.LawParams, spec: Law, rec: wire.TickInputs | None = None,
              slots: modes.SlotAssigner | None = None, t: float = 0.0) -> _Expected:
    """The setpoints the daemon should have sent, whether it held, and (mode "slots") the slots it used.

    Mode "slots" starts from the daemon's slot state: its record ``rec`` when there is one, else
    ``slots`` (check's own :class:`modes.SlotAssigner`, fed tick by tick, at tick time ``t``), else none.
    """
    ids, q, target_row, obs = inputs
    if target_row is None:
        return {uid: (0.0, 0.0, wire.HOLD) for uid in ids}, True, None
    if not ids:
        return {}, False, None
    # The scenario's mode (guidance.modes), on the inputs in the daemon's order: the slot assignment matches.
    if rec is not None:
        previous = np.asarray(rec.slot_previous, dtype=np.int64) if rec.slot_previous else None
        resolve = rec.slot_resolve
    elif slots is not None:
        previous, resolve = slots.before(ids, t)
    else:
        previous, resolve = None, True
    res = modes.evaluate(q, np.asarray(target_row[0:2]), np.asarray(target_row[2:4]), obs, params, spec.mode,
                         previous=previous, resolve=resolve, **modes.options(spec))
    return ({uid: (float(res.setpoints[i, 0]), float(res.setpoints[i, 1]), int(res.branch[i]))
             for i, uid in enumerate(ids)}, False, (ids, res.slot, resolve))


def _recompute(when: float, params: law.LawParams, c: _Collected, g: Guidance, spec: Law,
               slots: modes.SlotAssigner | None = None, t: float = 0.0) -> _Expected:
    return _evaluate(_inputs_at(when, c, g), params, spec, slots=slots, t=t)


def check_run(runlog: RunLog, scenario: Scenario, tol: float = 1e-9, window_s: float = 0.005,
              use_records: bool = True) -> CheckReport:
    """Recompute every recorded setpoint tick of a run log; see the module doc.

    use_records: use the daemon's TickInputs records where the log has them (exact); False
    rebuilds every tick from receive times, as for a log without them.
    """
    if not runlog.prefix:
        raise RunLogError(f"{runlog.path}: the log names no Zenoh prefix in its metadata")
    report = CheckReport(log=str(runlog.path), scenario=scenario.path or scenario.name, tol_mps=tol, window_s=window_s)
    if runlog.truncated:
        report.problems.append("the log is truncated; its complete part was checked")
    c = _collect(runlog)
    if c.bad:
        report.problems.append(f"{c.bad} malformed payloads skipped (the daemon drops them too)")
    if c.record_clashes:
        report.problems.append(f"{c.record_clashes} tick times carry two different input records (two shards?): "
                               "the first one was used")
    if not c.ticks:
        raise RunLogError(f"{runlog.path}: no setpoints in this log (keys {runlog.prefix}/setpoint/* or setpoints/*): "
                          "nothing to check")
    params = scenario.law_params
    spec = scenario.law
    g = scenario.guidance
    first_log = min(s.log_time_s for s in runlog.samples)
    names = wire.BRANCH_NAMES
    missing_first = ""
    ambiguous = 0
    # Mode "slots" on ticks without a record: the daemon's slot state rebuilt tick by tick, as it kept it
    # (re-solved at most every [law] slot_reassign_s); a recorded tick's state is the daemon's own.
    slots = modes.slot_assigner(spec)
    for tk in c.ticks:
        report.ticks += 1
        exact = False
        got = c.records.get(tk.t) if use_records else None
        if got is not None:
            inputs, missing, amb = _inputs_recorded(got[1], got[0], c)
            ambiguous += amb
            if inputs is None:
                report.inputs_not_in_log += 1
                missing_first = missing_first or f"t = {tk.log_time - first_log:.3f} s: {missing}"
            else:
                exact = True
                expected, held, used = _evaluate(inputs, params, spec, got[1])
        if not exact:
            expected, held, used = _recompute(tk.t, params, c, g, spec, slots, tk.t)
        report.exact_ticks += int(exact)
        report.reconstructed_ticks += int(not exact)
        report.hold_ticks += int(held)
        alternatives: list[dict[int, tuple[float, float, int]]] | None = None
        for uid, vx, vy, br in tk.entries:
            report.setpoints += 1

            def diff(exp: dict[int, tuple[float, float, int]]) -> tuple[float, bool, tuple[float, float, int]] | None:
                e = exp.get(uid)
                if e is None:
                    return None
                return math.hypot(e[0] - vx, e[1] - vy), e[2] != br, e

            d = diff(expected)
            if not exact and (d is None or d[0] > tol or d[1]):
                if window_s > 0:
                    if alternatives is None:
                        alternatives = [_recompute(tk.t - window_s, params, c, g, spec, slots, tk.t)[0],
                                        _recompute(tk.t + window_s, params, c, g, spec, slots, tk.t)[0]]
                    for alt in alternatives:
                        a = diff(alt)
                        if a is not None and a[0] <= tol and not a[1]:
                            report.resolved_by_window += 1
                            d = a
                            break
            if d is None:
                report.without_state += 1
                continue
            report.compared += 1
            dist, branch_differs, e = d
            report.max_diff_mps = max(report.max_diff_mps, dist)
            if dist > tol or branch_differs:
                report.differences += 1
                report.branch_mismatches += int(branch_differs)
                rel = tk.log_time - first_log
                rec = Difference(rel, tk.t, uid, (vx, vy), (e[0], e[1]), names[br], names[e[2]], dist)
                if report.first_difference is None:
                    report.first_difference, report.first_difference_t_s = rec, rel
                if report.worst is None or dist > report.worst.diff_mps:
                    report.worst = rec
        if slots is not None and used is not None:
            slots.after(*used, tk.t)  # the slots this tick used are where the next one starts
    if missing_first:
        report.problems.append(f"first tick whose inputs the log lacks: {missing_first}")
    if ambiguous:
        report.problems.append(f"{ambiguous} recorded stamps named two different samples (a sender stamped them "
                               "alike); the one logged last before the tick's record was used")
    return report


def load_check_scenario(runlog: RunLog, name: str | None) -> Scenario:
    """The scenario whose law a log is checked against: ``name``, else the log's embedded one."""
    if name:
        return load_scenario(name)
    text = runlog.metadata.get("scenario_toml", "")
    if text:
        try:
            sc = msgspec.toml.decode(text.encode(), type=Scenario)
            return msgspec.structs.replace(sc, path=runlog.metadata.get("scenario_path", "") or f"{runlog.path} (embedded)")
        except (msgspec.ValidationError, msgspec.DecodeError) as exc:
            raise ScenarioError(f"{runlog.path}: the scenario embedded in the log does not load: {exc}") from None
    ref = runlog.metadata.get("scenario_path") or runlog.metadata.get("scenario")
    if not ref:
        raise ScenarioError(f"{runlog.path}: the log names no scenario; give one with --scenario")
    return load_scenario(ref)


# ----------------------------------------------------------------------------- command
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="re-run the law offline on a run's recorded inputs; report differences",
                       description="Recompute every recorded setpoint from the states, target and obstacles the "
                                   "daemon had at that tick, and report where the recomputed setpoints differ: "
                                   "count, maximum difference, first time. Exit 0 if they agree, 1 if not.")
    p.add_argument("run_log", metavar="LOG", help="an MCAP run log with inputs and setpoints (record, up, simulate)")
    p.add_argument("--scenario", help="check against this scenario's law and timeouts (default: the one in the log)")
    p.add_argument("--tol", type=float, default=1e-9, metavar="X", help="m/s; larger differences count (default 1e-9)")
    p.add_argument("--window", type=float, default=0.005, metavar="S",
                   help="receipt-time ambiguity around a tick (default 0.005 s; 0 to disable)")
    p.add_argument("--by-receive-time", action="store_true",
                   help="ignore the daemon's per-tick input records (inputs/{shard}) and rebuild every tick's "
                        "inputs from receive times, as for a log without them")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=cmd_check)


def cmd_check(args: argparse.Namespace) -> int:
    name = "swarm-guidance check"
    if not (math.isfinite(args.tol) and args.tol >= 0) or not (math.isfinite(args.window) and args.window >= 0):
        print(f"{name}: --tol and --window must be finite and >= 0", file=sys.stderr)
        return 2
    try:
        runlog = read_run_log(args.run_log)
        scenario = load_check_scenario(runlog, args.scenario)
        report = check_run(runlog, scenario, args.tol, args.window, use_records=not args.by_receive_time)
    except (RunLogError, ScenarioError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        print("\n".join(report.lines()))
    return 0 if report.agrees else 1

