"""Benchmark: the floor under the pipeline's latency, per-UAV keys through Zenoh with no guidance work at all.

    python -m bench.bench_floor --n 100 --bursts 200      (from the repository root)

What the shipped pipeline (``bench.bench_pipeline``) does per tick, with every part of its own
work taken out, on the same machine and loopback:

* a publisher process (this module, ``--publisher``) declares one Zenoh publisher per key,
  ``bench/floor/setpoint/{i}`` for i in 1..N, and every ``1/--hz`` s puts N payloads in a burst,
  each the bytes of a real ``wire.Setpoint`` stamped with the burst's start (``t``, Unix s):
  the daemon's publish loop without the law, the decode or the bookkeeping;
* a Zenoh router (``python -m guidance router``), as in ``up`` and the pipeline bench
  (``--peer``: none, the relay listens and the publisher connects to it directly);
* a relay process (``--relay``): a client session whose subscriber callback sends each
  payload unchanged as one UDP datagram to the receiver: the bridge's forward without
  decoding, judging or MAVLink framing;
* the receiver: this process, stamping each datagram with ``time.time()`` as it reads it.

Latency = receipt - the burst's stamp. Its median over N keys is about half a burst's
Python cost on the slower side plus the hops: the least any Python part on per-UAV keys can
do (issue 11's goal is 2 ms median at N = 100 for the whole pipeline). Every process is
started and stopped by its own PID; everything is on 127.0.0.1 on free ports.
Output: one line, and JSON with ``--json FILE`` (the commit and machine, ``bench.provenance``).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.provenance import ROOT, load_average, provenance
from guidance.runtime.processes import ChildProcess, cli_argv

KEY = "bench/floor/setpoint"


def publisher(endpoint: str, mode: str, n: int, bursts: int, hz: float) -> int:
    """``--publisher``: N keys, ``bursts`` bursts at ``hz``; each payload a real Setpoint stamped with the burst's start."""
    import zenoh

    from guidance.contracts import wire
    from guidance.runtime.zenoh_session import build_config

    cfg = build_config("client", [endpoint], []) if mode == "router" else build_config("peer", [endpoint], [])
    with zenoh.open(cfg) as session:
        pubs = [session.declare_publisher(f"{KEY}/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
                for i in range(1, n + 1)]
        time.sleep(1.0)  # the routes settle
        print("publisher ready", flush=True)
        period = 1.0 / hz
        start = time.monotonic() + period
        for k in range(bursts):
            wait = start + k * period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            t0 = time.time()
            for i, p in enumerate(pubs, start=1):
                p.put(wire.encode(wire.Setpoint(id=i, t=t0, vx=1.0, vy=-0.5, branch="tracking", input_age_s=0.05)))
        print("publisher done", flush=True)
        time.sleep(1.0)
    return 0


def relay(endpoint: str, mode: str, host: str, port: int) -> int:
    """``--relay``: every sample's payload, unchanged, as one datagram to (host, port), from the callback."""
    import zenoh

    from guidance.runtime.zenoh_session import build_config

    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = (host, port)
    stop = threading.Event()
    cfg = build_config("client", [endpoint], []) if mode == "router" else build_config("peer", [], [endpoint])
    with zenoh.open(cfg) as session:
        session.declare_subscriber(f"{KEY}/*", lambda s: out.sendto(s.payload.to_bytes(), addr))
        print("relay ready", flush=True)
        stop.wait(600.0)  # stopped by SIGTERM, from the bench, by PID
    return 0


def run(n: int, bursts: int, hz: float, peer: bool, work: Path) -> dict:
    """One measurement: the processes started, the bursts received, the processes stopped."""
    import msgspec

    from guidance.runtime.zenoh_session import free_tcp_port

    work.mkdir(parents=True, exist_ok=True)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.settimeout(5.0)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    mode = "peer" if peer else "router"
    me = [sys.executable, "-m", "bench.bench_floor"]
    procs: list[ChildProcess] = []

    def start(name: str, argv: list[str], ready: str) -> None:
        p = ChildProcess(argv, work / f"floor-{name}.log", name=name, cwd=ROOT).start()
        procs.append(p)
        p.wait_ready(ready, 60)

    stamps: list[tuple[float, bytes]] = []
    try:
        if not peer:
            start("router", cli_argv("router", "--listen", ep), "router listening")
        start("relay", me + ["--relay", ep, mode, "127.0.0.1", str(rx.getsockname()[1])], "relay ready")
        start("publisher", me + ["--publisher", ep, mode, str(n), str(bursts), str(hz)], "publisher ready")
        want = n * bursts
        while len(stamps) < want:
            try:
                data = rx.recv(2048)
            except socket.timeout:
                break  # what never came is counted below
            stamps.append((time.time(), data))
    finally:
        for p in reversed(procs):
            p.stop(10.0)
        rx.close()
    sent_t = msgspec.json.Decoder(dict)
    lat = np.array([t - sent_t.decode(d)["t"] for t, d in stamps]) * 1e3
    return {"n": n, "bursts": bursts, "hz": hz, "zenoh": mode, "received": int(lat.size), "expected": n * bursts,
            "latency_ms": {"median": float(np.median(lat)) if lat.size else None,
                           "p99": float(np.percentile(lat, 99)) if lat.size else None,
                           "max": float(lat.max()) if lat.size else None}}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--publisher":
        ep, mode, n, bursts, hz = sys.argv[2:7]
        return publisher(ep, mode, int(n), int(bursts), float(hz))
    if len(sys.argv) > 1 and sys.argv[1] == "--relay":
        ep, mode, host, port = sys.argv[2:6]
        return relay(ep, mode, host, int(port))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[100], help="keys per burst (default 100)")
    ap.add_argument("--bursts", type=int, default=200, help="bursts per measurement (default 200)")
    ap.add_argument("--hz", type=float, default=20.0, help="bursts per second (default 20: the daemon's tick)")
    ap.add_argument("--peer", action="store_true", help="also measure with no router (the relay listens)")
    ap.add_argument("--work", type=Path, default=None, help="where the logs go (default: a temporary directory)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    import tempfile

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-floor-"))
    results = []
    load_before = load_average()
    for n in args.n:
        for peer in ([False, True] if args.peer else [False]):
            r = run(n, args.bursts, args.hz, peer, work / f"{n}-{'peer' if peer else 'router'}")
            lm = r["latency_ms"]
            print(f"N={n} zenoh {r['zenoh']}: {r['received']} of {r['expected']} received; latency median "
                  f"{lm['median']:.2f} ms, p99 {lm['p99']:.2f} ms, max {lm['max']:.2f} ms", flush=True)
            results.append(r)
    if args.json:
        args.json.write_text(json.dumps({"bench": "bench_floor", **provenance(),
                                         "load_average": {"before": load_before, "after": load_average()},
                                         "results": results}, indent=1))
        print(f"results: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
