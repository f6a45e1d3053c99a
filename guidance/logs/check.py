"""``swarm-guidance check LOG``: re-run the law offline on a run's recorded inputs.

``swarm-guidance check LOG [--scenario S] [--tol X] [--window S] [--by-receive-time] [--json]``

Every recorded setpoint tick is recomputed from what the daemon had at that moment, and
the recomputed setpoints are compared with the recorded ones. A tick is identified by
the setpoint payload's ``t`` (the daemon's tick time; for ``simulate`` logs the scenario
time, equal to the log time).

**Exact, from the daemon's own record.** A daemon puts a :class:`wire.TickInputs` per
tick on ``{prefix}/inputs/{shard}``: the UAVs in the law (in its row order), the stamp
(the sample's own ``t``) of each state, target and obstacle sample it used, and the ages
it dead-reckoned with. When the log has that record for a tick, the tick's inputs are
those very samples, found in the log by key and stamp, dead-reckoned with the recorded
ages, in the recorded order: the recomputation is the daemon's arithmetic on the daemon's
inputs, so a correct run agrees to the last bit (counted in ``exact_ticks``). Only the
law's gains come from the scenario then; the selection and the timeouts are the daemon's.
A tick whose record names a sample the log lacks (the recorder missed it) falls back to
the reconstruction below (``inputs_not_in_log``).

**Reconstructed, from receive times** (logs without records: ``simulate``, a daemon run
with ``--no-inputs``, older logs; or ``--by-receive-time``). Its inputs are, as in the
daemon (``guidance/daemon.py``):

- every UAV's latest state received at or before the tick (log time <= t); a state older
  than ``stale_s`` is dead-reckoned, q + v age, and one older than 2 ``stale_s`` dropped;
- the latest target; none, or one older than ``target_stale_s``, means every setpoint
  is "hold" at zero velocity;
- every obstacle's latest sample; older than ``obstacle_stale_s`` it is dead-reckoned,
  older than ``obstacle_expiry_s`` it is left out;

with the law's gains and these timeouts from the scenario (``--scenario``, else the one
embedded in the log). Ages are measured on the recorder's receive times, which differ
from the daemon's (by a few ms on one busy host; by the clock offset across hosts). So a
sample received within
``--window`` (default 5 ms) of a tick may have reached the daemon on the other side of
it: a setpoint that disagrees is recomputed with the inputs as of t - window and
t + window too, and agrees if one of them reproduces it (counted as ``resolved_by_window``).
``simulate`` logs stamp inputs and setpoints with the same time, so there the first
choice is exact and the window never matters.

Reported: setpoints compared, differences (|recomputed - recorded| > tol, or a different
branch), the largest difference, and the first time one occurred.
"""

from __future__ import annotations

import argparse
import bisect
import json
import logging
import math
import sys
from dataclasses import asdict, dataclass, field

import msgspec
import numpy as np

from guidance import law
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Guidance, Scenario, ScenarioError, load_scenario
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


def _inputs_at(when: float, c: _Collected, g: Guidance) -> _Inputs:
    """What the daemon would have used at ``when``: ids, positions (L, 2), target row or None, obstacles (M, 5)."""
    states, order, target, obstacles = c.states, c.order, c.target, c.obstacles
    ids, q = [], []
    for uid in order:
        got = states[uid].at(when)
        if got is None:
            continue
        rx, (x, y, vx, vy) = got
        age = when - rx
        if age <= g.stale_s:
            ids.append(uid)
            q.append((x, y))
        elif age <= 2.0 * g.stale_s:
            ids.append(uid)
            q.append((x + vx * age, y + vy * age))  # dead reckoning, as the daemon does
    tg = target.at(when)
    target_row = None if tg is None or when - tg[0] > g.target_stale_s else tg[1]
    rows = []
    for name in sorted(obstacles):
        got = obstacles[name].at(when)
        if got is None:
            continue
        rx, (x, y, vx, vy, r) = got
        age = when - rx
        if age > g.obstacle_expiry_s:
            continue
        if age > g.obstacle_stale_s:
            x, y = x + vx * age, y + vy * age
        rows.append((x, y, vx, vy, r))
    return ids, np.asarray(q, dtype=np.float64).reshape(-1, 2), target_row, np.asarray(rows, dtype=np.float64).reshape(-1, 5)


def _inputs_recorded(rec: wire.TickInputs, before: float, c: _Collected) -> tuple[_Inputs | None, str, int]:
    """The samples a :class:`wire.TickInputs` names, as the daemon gave them to the law.

    Returns (inputs, '', ambiguous) or (None, what is missing, ambiguous). Positions are
    dead-reckoned exactly as the daemon did: x + vx * age with the recorded age.
    """
    ids = rec.ids()
    ambiguous = 0
    q = np.empty((len(ids), 2))
    ex = dict(zip(rec.extrapolated, rec.extrapolated_age_s))
    get = c.state_by_stamp.get
    for k, (uid, stamp) in enumerate(zip(ids, rec.stamps())):
        row, amb = get(uid, stamp, before)
        if row is None:
            return None, f"state of UAV {uid} stamped {stamp!r}", ambiguous
        ambiguous += amb
        x, y, vx, vy = row
        age = ex.get(uid)
        if age is not None:
            x, y = x + vx * age, y + vy * age
        q[k] = (x, y)
    target_row = None
    if rec.target_t is not None:
        target_row, amb = c.target_by_stamp.get("", rec.target_t, before)
        ambiguous += amb
        if target_row is None:
            return None, f"target sample stamped {rec.target_t!r}", ambiguous
    rows = []
    for name, stamp, age in zip(rec.obstacles, rec.obstacle_t, rec.obstacle_age_s):
        row, amb = c.obstacle_by_stamp.get(name, stamp, before)
        ambiguous += amb
        if row is None:
            return None, f"obstacle {name!r} stamped {stamp!r}", ambiguous
        x, y, vx, vy, r = row
        if age > 0:
            x, y = x + vx * age, y + vy * age
        rows.append((x, y, vx, vy, r))
    return (ids, q, target_row, np.asarray(rows, dtype=np.float64).reshape(-1, 5)), "", ambiguous


def _evaluate(inputs: _Inputs, params: law.LawParams) -> tuple[dict[int, tuple[float, float, int]], bool]:
    ids, q, target_row, obs = inputs
    if target_row is None:
        return {uid: (0.0, 0.0, wire.HOLD) for uid in ids}, True
    if not ids:
        return {}, False
    res = law.evaluate(q, np.asarray(target_row[0:2]), np.asarray(target_row[2:4]), obs, params)
    return {uid: (float(res.setpoints[i, 0]), float(res.setpoints[i, 1]), int(res.branch[i]))
            for i, uid in enumerate(ids)}, False


def _recompute(when: float, params: law.LawParams, c: _Collected,
               g: Guidance) -> tuple[dict[int, tuple[float, float, int]], bool]:
    return _evaluate(_inputs_at(when, c, g), params)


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
    g = scenario.guidance
    first_log = min(s.log_time_s for s in runlog.samples)
    names = wire.BRANCH_NAMES
    missing_first = ""
    ambiguous = 0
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
                expected, held = _evaluate(inputs, params)
        if not exact:
            expected, held = _recompute(tk.t, params, c, g)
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
                        alternatives = [_recompute(tk.t - window_s, params, c, g)[0],
                                        _recompute(tk.t + window_s, params, c, g)[0]]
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

