"""Benchmark: the guidance daemon's ingest and tick at N UAVs with 20 Hz states.

    python -m bench.bench_daemon --n 1000 10000 --modes keys batch --seconds 10   (from the repository root)

For each (N, mode) this process opens a Zenoh router on a free loopback port and a client
session that publishes N UAV states at ``--state-hz`` (drift-free), either one key per UAV
(``state/{id}``, mode "keys") or one StateBatch (``states/bench``, mode "batch"), plus the
target. It starts ``swarm-guidance daemon`` as a real child process (client of the router,
setpoints per UAV key in mode "keys", one SetpointBatch with ``--batch`` in mode "batch"),
and a setpoint subscriber counts what comes back. After a warm-up it measures, over
``--seconds``:

* the daemon's CPU (user + system from /proc/PID/stat) as a share of one core;
* its ticks, overruns and missed ticks, tick time p50/p99 (from its metrics);
* input age at tick: how old each UAV's newest state is when the tick uses it
  (median of per-tick medians, and the maximum), against the state period;
* the rates actually achieved by the publisher and received back.

``--no-inputs`` runs the daemon without its per-tick ``TickInputs`` record (on by
default), to measure what the record costs.

``--batch-encoding json msgpack`` (mode "batch"): the form of both batches, the publisher's
StateBatch and the daemon's SetpointBatch (``--batch-encoding``): JSON (the default) or the
binary form (docs/wire-format.md); with both, each N runs once in each form, baseline and new
path in the same run. The table's ``enc`` column and the JSON's ``batch_encoding`` say which.

The payloads are encoded once; each cycle only puts the cycle's time into their ``t`` (the
daemon judges lateness from the stamps, ``freshness.QueueLateness``: a stamp that never moved
made every state look ever later, then stale, and no UAV was guided), so only the loop and Zenoh
run in the measured window.
Output: a table, and JSON with ``--json FILE``. Not a test: figures depend on the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from bench.proc import cpu_seconds
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.runtime.processes import start_daemon
from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config

SCENARIO = "paper-4.2a"


class _Ids(msgspec.Struct):
    ids: list[int]


class _IdsBin(msgspec.Struct):
    ids: memoryview


_ids_only = msgspec.json.Decoder(_Ids)
_ids_only_bin = msgspec.msgpack.Decoder(_IdsBin)


def _rows(raw: bytes) -> int:
    """How many rows a SetpointBatch has, in either form, reading its ids only."""
    if wire.batch_form(raw) == "msgpack":
        return len(_ids_only_bin.decode(raw).ids) // 8
    return len(_ids_only.decode(raw).ids)


def restamper(payload: bytes, t0: float) -> Callable[[float], bytes]:
    """A function giving ``payload`` (encoded with ``t`` = ``t0``, JSON or msgpack) with another ``t``,
    by splicing the new stamp in: no re-encoding of the columns."""
    if wire.batch_form(payload) == "msgpack":
        key, enc = b"\xa1t", msgspec.msgpack.encode
    else:
        key, enc = b'"t":', msgspec.json.encode
    head, sep, tail = payload.partition(key + enc(t0))
    if not sep:
        raise ValueError("payload: no `t` of t0 to replace")
    return lambda t: b"".join((head, key, enc(t), tail))


def run_one(n: int, mode: str, seconds: float, warmup: float, state_hz: float, tick_hz: float,
            daemon_args: list[str] | None = None, batch_encoding: str = "json") -> dict:
    keys = Keys(load_scenario(SCENARIO).prefix)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(router_config([ep]))
    net = zenoh.open(build_config("client", [ep], []))
    ids = list(range(1, n + 1))
    side = int(np.ceil(np.sqrt(n)))
    pos = 0.5 * np.stack([np.arange(n) // side, np.arange(n) % side], axis=1).astype(float)
    received = {"setpoints": 0, "batches": 0}
    metrics: list[dict] = []

    def on_sp(_s: zenoh.Sample) -> None:
        received["setpoints"] += 1

    def on_batch(s: zenoh.Sample) -> None:
        # Only the ids: a full SetpointBatch check of 10,000 rows would hold this process's GIL
        # for ~10 ms a message, and with BLOCK the router could then hold back the daemon's put.
        received["batches"] += 1
        received["setpoints"] += _rows(s.payload.to_bytes())

    subs = [net.declare_subscriber(keys.setpoint("*"), on_sp),
            net.declare_subscriber(keys.setpoint_batch("*"), on_batch),
            net.declare_subscriber(keys.metrics("guidance", "*"),
                                   lambda s: metrics.append(wire.decode(s.payload.to_bytes(), wire.Metrics).values))]
    block = zenoh.CongestionControl.BLOCK
    now = time.time()
    if mode == "keys":
        pubs = [net.declare_publisher(keys.state(i), encoding=wire.encoding_of(wire.UavState), congestion_control=block)
                for i in ids]
        payloads = [wire.encode(wire.UavState(t=now, id=i, x=float(x), y=float(y), vx=0.0, vy=0.0))
                    for i, (x, y) in zip(ids, pos.tolist())]
    else:
        pubs = [net.declare_publisher(keys.state_batch("bench"),
                                      encoding=wire.encoding_of(wire.StateBatch, batch_encoding), congestion_control=block)]
        payloads = [wire.encode_batch(wire.StateBatch(t=now, ids=ids, x=pos[:, 0].tolist(), y=pos[:, 1].tolist(),
                                                      z=[0.0] * n, vx=[0.0] * n, vy=[0.0] * n, vz=[0.0] * n),
                                      batch_encoding)]
    target = wire.encode(wire.Target(t=now, x=-5.0, y=-5.0, vx=0.5, vy=0.0))
    stamped = [restamper(raw, now) for raw in payloads]
    target_at = restamper(target, now)
    stop = threading.Event()
    published = {"states": 0, "late": 0}

    def publish() -> None:
        period = 1.0 / state_hz
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            due = start + k * period
            wait = due - time.monotonic()
            if wait > 0:
                stop.wait(wait)
            elif wait < -period:
                published["late"] += 1
            t = time.time()
            for p, at in zip(pubs, stamped):
                p.put(at(t))
            net.put(keys.target, target_at(t))
            published["states"] += n
            k += 1

    extra = ["--metrics-period", "1", "--rate", str(tick_hz)]
    if mode == "batch":
        extra += ["--batch", "--batch-encoding", batch_encoding]
    extra += daemon_args or []
    daemon = start_daemon(SCENARIO, connect=ep, extra=extra)
    pub_thread = threading.Thread(target=publish, daemon=True)
    try:
        if not daemon.wait_for_log("started", 30):
            raise RuntimeError(f"daemon did not start:\n{daemon.log_text()}")
        pub_thread.start()
        time.sleep(warmup)
        m0 = len(metrics)
        c0, w0 = cpu_seconds(daemon.pid), time.monotonic()
        r0, p0 = received["setpoints"], published["states"]
        base = metrics[-1] if metrics else {"ticks": 0, "overruns": 0, "missed_ticks": 0}
        time.sleep(seconds)
        c1, w1 = cpu_seconds(daemon.pid), time.monotonic()
        r1, p1 = received["setpoints"], published["states"]
        time.sleep(1.1)  # one more metrics report covering the end of the window
        window = metrics[m0:]
        last = window[-1] if window else {}
    finally:
        stop.set()
        pub_thread.join(timeout=5)
        code = daemon.stop(timeout_s=15)
        log_tail = daemon.log_text()[-2000:]
        daemon.cleanup()
        for s in subs:
            s.undeclare()
        net.close()
        router.close()
    wall = w1 - w0
    return {
        "n": n,
        "mode": mode,
        "batch_encoding": batch_encoding if mode == "batch" else None,
        "state_batch_bytes": len(payloads[0]) if mode == "batch" else None,
        "seconds": round(wall, 2),
        "cpu_share_of_one_core": round((c1 - c0) / wall, 3),
        "ticks": last.get("ticks", 0) - base.get("ticks", 0),
        "overruns": last.get("overruns", 0) - base.get("overruns", 0),
        "missed_ticks": last.get("missed_ticks", 0) - base.get("missed_ticks", 0),
        "tick_p50_ms": round(1e3 * float(np.median([w["tick_p50_s"] for w in window])), 2) if window else None,
        "tick_p99_ms": round(1e3 * max(w["tick_p99_s"] for w in window), 2) if window else None,
        "state_age_p50_ms": round(1e3 * float(np.median([w["state_age_p50_s"] for w in window])), 1) if window else None,
        "state_age_max_ms": round(1e3 * max(w["state_age_max_s"] for w in window), 1) if window else None,
        "state_period_ms": round(1e3 / state_hz, 1),
        "tick_hz": tick_hz,
        "states_published_per_s": round((p1 - p0) / wall),
        "publisher_late_cycles": published["late"],
        "setpoints_received_per_s": round((r1 - r0) / wall),
        "uavs_guided": last.get("uavs_guided"),
        "superseded": last.get("superseded"),
        "dropped": last.get("dropped"),
        "daemon_exit": code,
        **({} if code == 0 else {"log_tail": log_tail}),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--modes", nargs="+", choices=["keys", "batch"], default=["keys", "batch"])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--state-hz", type=float, default=20.0)
    ap.add_argument("--tick-hz", type=float, default=20.0, help="the daemon's --rate")
    ap.add_argument("--no-inputs", action="store_true",
                    help="run the daemon with --no-inputs (no per-tick TickInputs record), to measure its cost")
    ap.add_argument("--batch-encoding", nargs="+", choices=list(wire.BATCH_FORMS), default=["json"],
                    help="mode batch: the batches' form(s), json (default) and/or msgpack; each N and form runs once")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    rows = []
    for n in args.n:
        for mode in args.modes:
            for enc in (args.batch_encoding if mode == "batch" else ["json"]):
                row = run_one(n, mode, args.seconds, args.warmup, args.state_hz, args.tick_hz,
                              ["--no-inputs"] if args.no_inputs else [], batch_encoding=enc)
                row["tick_inputs"] = not args.no_inputs
                rows.append(row)
                print(json.dumps(row), flush=True)
    print()
    print(f"{'N':>6} {'mode':>5} {'enc':>7} {'CPU':>6} {'ticks':>6} {'overruns':>8} {'tick p50':>9} {'tick p99':>9} "
          f"{'age p50':>8} {'age max':>8} {'states/s':>9} {'setpts/s':>9} {'guided':>6}")
    for r in rows:
        print(f"{r['n']:>6} {r['mode']:>5} {r['batch_encoding'] or '-':>7} {100 * r['cpu_share_of_one_core']:>5.1f}% {r['ticks']:>6} {r['overruns']:>8} "
              f"{r['tick_p50_ms']:>7}ms {r['tick_p99_ms']:>7}ms {r['state_age_p50_ms']:>6}ms {r['state_age_max_ms']:>6}ms "
              f"{r['states_published_per_s']:>9} {r['setpoints_received_per_s']:>9} {r['uavs_guided']!s:>6}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
