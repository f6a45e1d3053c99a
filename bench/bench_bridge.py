"""Benchmark: the bridge's CPU per vehicle and the setpoint rate seen at the vehicles.

One bridge process (pymavlink back end) flies N stand-in vehicles (the stand-in is a
child process too, both started by guidance.runtime.processes); every UAV gets a 20 Hz
setpoint on Zenoh from this process, through a router on a free loopback port. After all
are flying, the bridge's CPU (user + system, /proc/PID/stat) and the setpoints the
stand-in counted (its summary lines) are measured over ``--seconds``.

Usage: python -m bench.bench_bridge [--n 20 100] [--seconds 10]   (from the repository root)
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from bench.proc import cpu_seconds
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.runtime.ports import free_udp_base
from guidance.runtime.processes import ChildProcess, cli_argv
from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config
from sitl.cli import READY_PREFIX

SCENARIO = """
[scenario]
name = "bench-bridge-{n}"
[run]
duration_s = 600.0
[swarm]
count = {n}
altitude_m = 2.5
altitude_step_m = {step}
placement = {{ kind = "grid", spacing_m = 3.0 }}
[target]
kind = "linear"
start = [0.0, 0.0]
[rates]
telemetry_hz = 10.0
setpoint_hz = 20.0
[vehicles]
port_base = {port_base}
autopilot = "px4"
[bridge]
end_action = "hold"
takeoff_timeout_s = 60
"""

SUMMARY_PERIOD_S = 0.5  # the stand-in's --summary-every: how often its setpoint count is printed


def _counts(sitl: ChildProcess) -> list[int]:
    return [int(x) for x in re.findall(r"setpoints (\d+)", sitl.log_text())]


def next_count(sitl: ChildProcess, timeout_s: float = 10.0) -> tuple[float, int]:
    """Wait for the stand-in's next summary line: (monotonic s when it was seen, setpoints it counted so far)."""
    seen = len(_counts(sitl))
    got: list[int] = []

    def new_line() -> bool:
        got[:] = _counts(sitl)
        return len(got) > seen

    if not sitl.wait_for(new_line, timeout_s, interval_s=0.01):
        raise RuntimeError("the stand-in printed no summary:\n" + sitl.tail(20))
    return time.monotonic(), got[-1]


def measure(n: int, seconds: float, work: Path) -> dict:
    port_base = free_udp_base(n)
    path = work / f"bench-bridge-{n}.toml"
    # Layers 0.5 m apart, but all within 40 m of the first: the bridge refuses a take-off above
    # bridge.max_takeoff_alt_m (50 m), which 0.5 m layers passed from 96 vehicles on.
    path.write_text(SCENARIO.format(n=n, port_base=port_base, step=min(0.5, 40.0 / max(n - 1, 1))))
    sc = load_scenario(path)
    ids, keys = sc.uav_ids(), Keys(sc.prefix)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    zenoh_args = ["--mode", "client", "--connect", ep]
    phases: dict[int, str] = {}
    cmd = {"v": (0.0, 0.0)}
    quit_ = threading.Event()

    def on_status(s: zenoh.Sample) -> None:
        st = wire.decode(s.payload.to_bytes(), wire.VehicleStatus)
        phases[st.id] = st.phase

    with zenoh.open(router_config([ep])), zenoh.open(build_config("client", [ep], [])) as session, \
            ChildProcess(cli_argv("sitl", str(path), "--port-base", str(port_base), "--no-world",
                                  "--summary-every", str(SUMMARY_PERIOD_S)), work / f"sitl-{n}.log") as sitl:
        sitl.wait_ready(READY_PREFIX, 60)
        sub = session.declare_subscriber(keys.status("*"), on_status)
        pubs = {i: session.declare_publisher(keys.setpoint(i)) for i in ids}

        def publish() -> None:
            while not quit_.wait(0.05):  # 20 Hz, like the daemon
                vx, vy = cmd["v"]
                for i, p in pubs.items():
                    p.put(wire.encode(wire.Setpoint(t=time.time(), id=i, vx=vx, vy=vy, branch="tracking")))

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        t_start = time.monotonic()
        bridge = ChildProcess(cli_argv("bridge", "-v", str(path), *zenoh_args), work / f"bridge-{n}.log").start()
        try:
            flying = bridge.wait_for(lambda: all(phases.get(i) == "flying" for i in ids), 120)
            bringup = time.monotonic() - t_start
            cmd["v"] = (0.3, 0.1)
            t0, n0 = next_count(sitl)
            c0, w0 = cpu_seconds(bridge.pid), time.monotonic()
            time.sleep(seconds)
            c1, w1 = cpu_seconds(bridge.pid), time.monotonic()
            t1, n1 = next_count(sitl)
        finally:
            bridge.stop(30)
            quit_.set()
            publisher.join(5)
            sub.undeclare()
    metrics = re.findall(r"metrics: (.*)", bridge.log_text())
    overruns = re.search(r"'overruns': (\d+)", metrics[-1]) if metrics else None
    return {"n": n, "all_flying": flying, "bringup_s": bringup, "cpu_pct": 100 * (c1 - c0) / (w1 - w0),
            "setpoint_hz": (n1 - n0) / (t1 - t0) / n, "overruns": overruns.group(1) if overruns else "?"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[20, 100])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-bridge-") as work:
        rows = [measure(n, args.seconds, Path(work)) for n in args.n]
    print(f"load average {os.getloadavg()[0]:.2f}")
    print("| vehicles | all flying after | bridge CPU | per vehicle | setpoints at each vehicle | tick overruns |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['n']} | {r['bringup_s']:.1f} s{'' if r['all_flying'] else ' (not all)'} | {r['cpu_pct']:.1f} % | "
              f"{r['cpu_pct'] / r['n']:.2f} % | {r['setpoint_hz']:.1f} Hz | {r['overruns']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
