"""``swarm-guidance record``: every Zenoh sample under a prefix, into an MCAP run log.

Samples queue in a Zenoh FIFO channel, in Rust, without Python's GIL: a callback that had to
take the GIL for each sample ran at the pace the busy writer thread let it, and Zenoh then
held back the router, and with congestion control BLOCK the parts' own puts, behind it. The
writer thread drains the channel, writes and flushes every ``flush_s``; a signal drains what
is left and closes the log with its index. A sample's receive time is its Zenoh timestamp
(the router stamps every sample it routes), so a recorder that falls behind still logs when
each sample passed the router. What is recorded is in docs/run-log.md.
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import sys
import threading
import time
from pathlib import Path

import msgspec
import zenoh

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.logs.runlog import RunLogWriter, payload_type_for_key
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args, open_session

__all__ = ["Recorder", "register", "cmd_record", "LIVELINESS_PUT", "LIVELINESS_DELETE", "sender_time"]

log = logging.getLogger("guidance.record")

LIVELINESS_PUT = "zenoh/liveliness;put"
LIVELINESS_DELETE = "zenoh/liveliness;delete"


CHANNEL_SAMPLES = 4_000_000  # the channel's bound (it grows as it fills): minutes of a 200-UAV run
PASS_SAMPLES = 20_000  # per pass of the writer, so a long backlog is flushed as it goes


class _Stamp(msgspec.Struct):
    """Only the sender's time of a payload; every other field is ignored."""

    t: float | None = None


_stamp_decoder = msgspec.json.Decoder(_Stamp)


def sender_time(payload: bytes, encoding: str) -> float | None:
    """The payload's ``t`` (sender's clock, s) if it is a JSON object that has a finite one."""
    if not (encoding.startswith("application/json") or encoding.startswith("text/json")):
        return None
    try:
        t = _stamp_decoder.decode(payload).t
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return t if t is not None and math.isfinite(t) and t >= 0 else None


class Recorder:
    """Record a prefix of one open Zenoh session into a :class:`RunLogWriter`.

    session: open Zenoh session (the caller closes it, after :meth:`stop`).
    writer:  the run log; :meth:`stop` closes it.

    clock:   receive-time clock (Unix s), for samples without a Zenoh timestamp (no router on
             their path) and for liveliness tokens; with ``router_time`` False, for every sample.
    """

    def __init__(self, session: zenoh.Session, prefix: str, writer: RunLogWriter, flush_s: float = 1.0,
                 clock=time.time, router_time: bool = True) -> None:  # noqa: ANN001
        self.keys = Keys(prefix)
        self.session = session
        self.writer = writer
        self.flush_s = flush_s
        self.clock = clock
        self.router_time = router_time
        self._queue: collections.deque[tuple[str, bytes, str, float]] = collections.deque()  # liveliness tokens
        self._samples = None  # the FIFO channel's receiving end, once started
        self._handles: list[object] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._drain_loop, name="record-writer", daemon=True)
        self.received = 0
        self.written = 0
        self.max_backlog = 0
        self.error: BaseException | None = None

    def _received(self, sample: zenoh.Sample) -> tuple[str, bytes, str, float]:
        """(key, payload, encoding, receive time in Unix s) of a sample from the channel."""
        ts = sample.timestamp if self.router_time else None
        rx = ts.get_time_as_ntp64().as_secs_f64() if ts is not None else self.clock()  # HLC: Unix epoch
        return str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), rx

    # Liveliness tokens are few: a callback on the Zenoh thread, one clock read and one append.
    def _on_token(self, sample: zenoh.Sample) -> None:
        kind = LIVELINESS_PUT if sample.kind == zenoh.SampleKind.PUT else LIVELINESS_DELETE
        self._queue.append((str(sample.key_expr), b"", kind, self.clock()))

    def start(self) -> None:
        """Start the writer thread, then subscribe (so nothing waits on a missing writer)."""
        sub = self.session.declare_subscriber(self.keys.everything, zenoh.handlers.FifoChannel(CHANNEL_SAMPLES))
        self._samples = sub.handler  # still readable after undeclare: stop() drains what it holds
        self._thread.start()
        self._handles.append(sub)
        self._handles.append(self.session.liveliness().declare_subscriber(
            f"{self.keys.prefix}/alive/**", self._on_token, history=True))

    def _drain_loop(self) -> None:
        q, w = self._queue, self.writer
        last_flush = time.monotonic()
        dirty = False
        try:
            while True:
                finishing = self._done.is_set()
                batch = [q.popleft() for _ in range(len(q))]
                self._take_samples(batch)
                if len(batch) > self.max_backlog:
                    self.max_backlog = len(batch)
                for key, payload, encoding, rx in batch:
                    payload, encoding = self._as_logged(key, payload, encoding)
                    w.write(key, payload, rx, sender_time(payload, encoding), encoding)
                    self.written += 1
                    dirty = True
                now = time.monotonic()
                if dirty and now - last_flush >= self.flush_s:
                    w.flush()
                    last_flush, dirty = now, False
                if finishing and not batch and not q:  # stop() undeclared first: nothing more can come
                    return
                if not batch:
                    self._done.wait(min(0.02, self.flush_s / 4 if self.flush_s > 0 else 0.02))
        except (OSError, ValueError) as exc:  # disk full, closed file: stop and say so
            self.error = exc
            log.error("writing %s failed: %s; recording stopped", w.path, exc)

    def _take_samples(self, batch: list) -> None:
        """Append up to PASS_SAMPLES samples from the channel to ``batch``."""
        h = self._samples
        for _ in range(PASS_SAMPLES):
            try:
                sample = h.try_recv()
            except zenoh.ZError:  # undeclared (stop) and drained
                return
            if sample is None:
                return
            batch.append(self._received(sample))

    def _as_logged(self, key: str, payload: bytes, encoding: str) -> tuple[bytes, str]:
        """A batch in the binary form (msgpack) as the JSON bytes ``wire.encode`` gives, with the JSON
        encoding, so that a log reads the same whichever form was on the wire (Foxglove, check, summary).
        A binary batch that fails its checks is written as received (the log wraps a non-JSON payload)."""
        if wire.batch_form(payload) != "msgpack":  # one byte: every JSON sample stops here
            return payload, encoding
        kind = payload_type_for_key(self.keys.prefix, key)
        if kind not in (wire.StateBatch, wire.SetpointBatch):
            return payload, encoding
        try:
            return wire.batch_to_json(payload, kind), wire.encoding_of(kind)
        except wire.WireError as exc:
            log.debug("%s: binary batch kept as received (%s)", key, exc)
            return payload, encoding

    def stop(self) -> int:
        """Unsubscribe, write everything received, close the log; return the sample count."""
        for h in reversed(self._handles):
            try:
                h.undeclare()  # type: ignore[attr-defined]
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self._handles.clear()
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(timeout=60.0)
        if self.error is None:
            self.writer.close()
        return self.written

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and self.error is None


# ----------------------------------------------------------------------------- command
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record every Zenoh sample of a run into an MCAP run log",
                       description="Subscribe to {prefix}/** and write every sample (key, payload, receive time, "
                                   "sender time, encoding) to an MCAP run log, flushed every --flush-s. Stops on "
                                   "SIGINT/SIGTERM or after --duration, and closes the log cleanly.")
    p.add_argument("scenario", nargs="?", help="scenario name or file: its prefix and text go into the log "
                                               "(default: the default scenario, unless --prefix is given)")
    p.add_argument("--out", metavar="PATH", help="run log to write (default runs/<scenario>-rec-<time>.mcap)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    p.add_argument("--flush-s", type=float, default=1.0, metavar="S",
                   help="flush the log at least this often; a crash loses at most this much (default 1 s)")
    p.add_argument("--prefix", metavar="P", help="Zenoh key prefix to record (default: the scenario's)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from guidance.contracts.scenario import DEFAULT_SCENARIO, load_scenario

    if args.flush_s is not None and not (math.isfinite(args.flush_s) and args.flush_s > 0):
        print(f"swarm-guidance record: --flush-s {args.flush_s}: expected a positive interval", file=sys.stderr)
        return 2
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"swarm-guidance record: --duration {args.duration}: expected a positive time", file=sys.stderr)
        return 2
    if args.scenario:
        scenario = load_scenario(args.scenario)
    else:
        scenario = None if args.prefix else load_scenario(DEFAULT_SCENARIO)
    prefix = args.prefix or scenario.prefix  # type: ignore[union-attr]
    try:
        Keys(prefix)
    except ValueError as exc:
        print(f"swarm-guidance record: --prefix: {exc}", file=sys.stderr)
        return 2
    name = scenario.name if scenario is not None else prefix.replace("/", "-")
    out = Path(args.out or f"runs/{name}-rec-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    meta = {"source": "record", "prefix": prefix, "started_unix": repr(time.time())}
    if scenario is not None:
        meta.update(scenario=scenario.name, scenario_path=scenario.path,
                    scenario_toml=Path(scenario.path).read_text() if scenario.path else "")

    with stop_on_signals(log) as stop:
        session = open_session(config_from_args(args, scenario))
        try:
            try:
                writer = RunLogWriter(out, prefix, meta, flush_s=args.flush_s)
            except OSError as exc:
                print(f"swarm-guidance record: cannot write {out}: {exc.strerror}", file=sys.stderr)
                return 2
            rec = Recorder(session, prefix, writer, flush_s=args.flush_s)
            rec.start()
            log.info("recording %s to %s (flush every %g s)", rec.keys.everything, out, args.flush_s)
            deadline = math.inf if args.duration is None else time.monotonic() + args.duration
            # Bounded: ends on a signal, at the deadline, or when the writer fails.
            while not stop.is_set() and rec.alive:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                stop.wait(min(remaining, 0.5))
            n = rec.stop()
        finally:
            session.close()
    if rec.error is not None:
        print(f"swarm-guidance record: {out}: {rec.error}", file=sys.stderr)
        return 1
    log.info("recorded %d samples to %s (largest backlog %d)", n, out, rec.max_backlog)
    print(out)
    return 0
