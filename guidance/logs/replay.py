"""``swarm-guidance replay LOG``: republish a run log's samples on their keys, in time.

Drift-free schedule from one monotonic start, selection by time and key expression,
payloads byte for byte with their encoding and congestion control BLOCK; every wait is
bounded. Options and timing rules are in docs/run-log.md.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import msgspec
import zenoh

from guidance.contracts.keys import Keys
from guidance.logs.runlog import LogSample, RunLog, RunLogError, read_run_log
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args, open_session

__all__ = ["ReplayItem", "plan_replay", "replay", "ReplayStats", "register", "cmd_replay", "parse_only"]

log = logging.getLogger("guidance.replay")



@dataclass(frozen=True)
class ReplayItem:
    """One put: when (s after the replay's start, at speed 1), where, and what."""

    at_s: float
    key: str
    payload: bytes
    encoding: str


@dataclass
class ReplayStats:
    put: int = 0
    max_late_s: float = 0.0  # largest delay of a put after its due time (wall clock)
    duration_s: float = 0.0
    stopped: bool = False


def parse_only(text: str | None) -> list[str] | None:
    """``"target,obstacle/*"`` -> ["target", "obstacle/*"]; None or "" means everything."""
    if not text:
        return None
    parts = [p.strip().strip("/") for p in text.split(",")]
    if any(not p for p in parts):
        raise ValueError(f"--only {text!r}: an empty key pattern")
    return parts


def plan_replay(runlog: RunLog, only: Sequence[str] | None = None, t_from: float | None = None,
                t_to: float | None = None, prefix: str | None = None) -> list[ReplayItem]:
    """The puts of a replay, in time order (stable for equal times: file order)."""
    src = runlog.prefix
    if not src:
        raise RunLogError(f"{runlog.path}: the log names no Zenoh prefix in its metadata")
    Keys(src)
    dst = prefix or src
    Keys(dst)
    samples = [s for s in runlog.samples if not s.encoding.startswith("zenoh/liveliness")]
    if not samples:
        return []
    first = min(s.log_time_s for s in samples)
    exprs = None
    if only:
        try:
            exprs = [zenoh.KeyExpr(f"{src}/{p}") for p in only]
        except zenoh.ZError as exc:
            raise ValueError(f"--only: not a key expression: {exc}") from None
    lo = -math.inf if t_from is None else t_from
    hi = math.inf if t_to is None else t_to
    chosen: list[LogSample] = []
    for s in samples:
        rel = s.log_time_s - first
        if rel < lo or rel > hi:
            continue
        if exprs is not None and not any(e.intersects(s.key) for e in exprs):
            continue
        chosen.append(s)
    chosen.sort(key=lambda s: s.log_time_s)  # stable
    if not chosen:
        return []
    base = chosen[0].log_time_s if t_from is None else first + t_from
    n = len(src)
    return [ReplayItem(s.log_time_s - base, dst + s.key[n:] if s.key.startswith(src + "/") else s.key,
                       s.payload, s.encoding) for s in chosen]


def _restamp(payload: bytes, encoding: str, now: float) -> bytes:
    if not encoding.startswith("application/json"):
        return payload
    try:
        obj = msgspec.json.decode(payload)
    except msgspec.DecodeError:
        return payload
    if isinstance(obj, dict) and "t" in obj:
        obj["t"] = now
        return msgspec.json.encode(obj)
    return payload


def replay(session: zenoh.Session, items: Sequence[ReplayItem], speed: float = 1.0,
           stop: threading.Event | None = None, restamp: bool = False,
           clock: Callable[[], float] = time.monotonic, wait_matching_s: float = 0.0) -> ReplayStats:
    """Put every item at its time divided by ``speed``; return what happened.

    ``wait_matching_s``: wait up to this long, before the first put, until some
    subscriber matches the first key (so the start of a replay is not lost on a peer
    that has not connected yet).
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"--speed {speed}: expected a positive factor")
    stop = stop or threading.Event()
    pubs: dict[tuple[str, str], zenoh.Publisher] = {}
    stats = ReplayStats()

    def publisher(key: str, encoding: str) -> zenoh.Publisher:
        p = pubs.get((key, encoding))
        if p is None:
            p = pubs[(key, encoding)] = session.declare_publisher(
                key, encoding=zenoh.Encoding(encoding) if encoding else None,
                congestion_control=zenoh.CongestionControl.BLOCK)
        return p

    try:
        if items and wait_matching_s > 0:
            p0 = publisher(items[0].key, items[0].encoding)
            deadline = clock() + wait_matching_s
            while not p0.matching_status.matching and clock() < deadline and not stop.wait(0.01):
                pass
        start = clock()
        for it in items:
            due = start + it.at_s / speed
            wait = due - clock()
            if wait > 0 and stop.wait(wait):
                stats.stopped = True
                break
            if stop.is_set():
                stats.stopped = True
                break
            payload = _restamp(it.payload, it.encoding, time.time()) if restamp else it.payload
            publisher(it.key, it.encoding).put(payload)
            late = clock() - due
            if late > stats.max_late_s:
                stats.max_late_s = late
            stats.put += 1
        stats.duration_s = clock() - start
    finally:
        for p in pubs.values():
            try:
                p.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
    return stats


# ----------------------------------------------------------------------------- command
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="republish a run log's samples on their Zenoh keys with their timing",
                       description="Republish the samples of an MCAP run log (from record, simulate or up) on their "
                                   "keys, with their original timing; select by time (--from/--to, seconds from the "
                                   "log's start) and by key (--only target,obstacle/*).")
    p.add_argument("run_log", metavar="LOG", help="an MCAP run log")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="time factor (2 = twice as fast; default 1)")
    p.add_argument("--from", dest="t_from", type=float, metavar="S", help="start at S seconds from the log's start")
    p.add_argument("--to", dest="t_to", type=float, metavar="S", help="end at S seconds from the log's start")
    p.add_argument("--only", metavar="KEYS", help="comma-separated key expressions relative to the prefix, "
                                                  "e.g. target,obstacle/* or state/*")
    p.add_argument("--prefix", metavar="P", help="republish under this prefix instead of the log's")
    p.add_argument("--restamp", action="store_true", help="set each JSON payload's t to the wall clock at the put")
    p.add_argument("--wait-matching", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber before the first put (default 0)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    name = "swarm-guidance replay"
    if not (math.isfinite(args.speed) and args.speed > 0):
        print(f"{name}: --speed {args.speed}: expected a positive factor", file=sys.stderr)
        return 2
    if args.t_from is not None and args.t_to is not None and args.t_to < args.t_from:
        print(f"{name}: --to {args.t_to} is before --from {args.t_from}", file=sys.stderr)
        return 2
    try:
        runlog = read_run_log(args.run_log)
        for problem in runlog.problems:
            log.warning("%s: %s", args.run_log, problem)
        items = plan_replay(runlog, parse_only(args.only), args.t_from, args.t_to, args.prefix)
    except (RunLogError, ValueError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    if not items:
        print(f"{name}: {args.run_log}: nothing to replay (no sample matches the selection)", file=sys.stderr)
        return 1
    with stop_on_signals(log) as stop:
        session = open_session(config_from_args(args))
        try:
            span = items[-1].at_s / args.speed
            log.info("replaying %d samples over %.2f s (speed %g)", len(items), span, args.speed)
            stats = replay(session, items, args.speed, stop, args.restamp, wait_matching_s=args.wait_matching)
        finally:
            session.close()
    log.info("replayed %d of %d samples in %.2f s (latest put %.1f ms after its time)%s", stats.put, len(items),
             stats.duration_s, stats.max_late_s * 1e3, ", stopped early" if stats.stopped else "")
    return 0
