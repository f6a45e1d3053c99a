"""Benchmark: the bridge's CPU per vehicle and the setpoint rate seen at the vehicles.

One bridge process (pymavlink back end) flies N stand-in vehicles (the stand-in runs in
this process, as in tests/adapters/stack.py); every UAV gets a 20 Hz setpoint on Zenoh.
After all are flying, the bridge's CPU (user + system, /proc/PID/stat) and the setpoints
the stand-in counted are measured over ``--seconds``.

Usage: python bench/bench_bridge.py [--n 20 100] [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.proc import cpu_seconds  # noqa: E402
from guidance.runtime.zenoh_session import free_tcp_port, router_config  # noqa: E402
from tests.support.stack import Stack  # noqa: E402


def measure(n: int, seconds: float) -> dict:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(router_config([ep])):
        st = Stack(Path(tempfile.mkdtemp()), ep, n, extra='[bridge]\nend_action = "hold"\ntakeoff_timeout_s = 60\n')
        try:
            st.publishing.set()
            flying = st.wait_phase("flying", 120)
            bringup = time.monotonic() - st.t0
            for i in st.ids:
                st.cmd[i] = (0.3, 0.1)
            pid = st.bridge.pid
            c0, n0, t0 = cpu_seconds(pid), st.sim.stats["setpoints"], time.monotonic()
            time.sleep(seconds)
            c1, n1, t1 = cpu_seconds(pid), st.sim.stats["setpoints"], time.monotonic()
        finally:
            st.close()
        metrics = re.findall(r"metrics: (.*)", st.bridge.log_text())
    dt = t1 - t0
    return {"n": n, "all_flying": flying, "bringup_s": bringup, "cpu_pct": 100 * (c1 - c0) / dt,
            "setpoint_hz": (n1 - n0) / dt / n, "overruns": re.search(r"'overruns': (\d+)", metrics[-1]).group(1)
            if metrics else "?"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[20, 100])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    rows = [measure(n, args.seconds) for n in args.n]
    print(f"load average {os.getloadavg()[0]:.2f}")
    print("| vehicles | all flying after | bridge CPU | per vehicle | setpoints at each vehicle | tick overruns |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['n']} | {r['bringup_s']:.1f} s{'' if r['all_flying'] else ' (not all)'} | {r['cpu_pct']:.1f} % | "
              f"{r['cpu_pct'] / r['n']:.2f} % | {r['setpoint_hz']:.1f} Hz | {r['overruns']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
