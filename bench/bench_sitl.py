"""Benchmark: the largest fleet the stand-in keeps in real time on one core.

For each vehicle count N, the stand-in (``python -m sitl.cli``, default rates) runs in its
own process (one thread: it can use one core at most; ``--pin`` also pins it to core 0 and
the client to core 1, which only helps on an otherwise idle machine); the client receives every vehicle's
telemetry on N udpin sockets (one selector) and sends 20 Hz
SET_POSITION_TARGET_LOCAL_NED velocity setpoints to every vehicle. After a warm-up the
client measures for ``--seconds``:

- RTF: the vehicles' own clock (GLOBAL_POSITION_INT time_boot_ms) advanced over the
  window divided by the wall time (the sim clock lags when the loop is overloaded);
- late telemetry: GLOBAL_POSITION_INT gaps longer than two periods (0.2 s at 10 Hz);
- received/expected GLOBAL_POSITION_INT;
- the stand-in's CPU time over the window (from /proc), per vehicle.

A count passes with RTF >= 0.99, no late telemetry (at most 0.1 % of gaps, for a shared
machine) and at least 99.5 % of the expected messages. Run::

    python bench/bench_sitl.py --counts 100,250,500,1000,1500,2000 --seconds 10
"""

from __future__ import annotations

import argparse
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.mavcodec import frame, msg_type, parse  # noqa: E402
from sitl.testing import free_udp_base  # noqa: E402

SCENARIO = """
[scenario]
name = "bench-sitl"
[run]
duration_s = 600.0
[swarm]
count = {n}
placement = {{ kind = "grid", spacing_m = 2.0 }}
[target]
kind = "linear"
start = [0.0, 0.0]
"""

GPI = 33
SPT = msg_type(84)
GPI_PERIOD = 0.1


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_count(n: int, seconds: float, warmup: float, pin: bool) -> dict:
    base = free_udp_base(n)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(SCENARIO.format(n=n))
        socks = []
        sel = selectors.DefaultSelector()
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            s.bind(("127.0.0.1", base + i))
            s.setblocking(False)
            sel.register(s, selectors.EVENT_READ, i)
            socks.append(s)
        cmd = [sys.executable, "-m", "sitl.cli", str(path), "--port-base", str(base), "--no-world", "-q",
               "--summary-every", "3600"]
        out = open(Path(tmp) / "sitl.out", "w")  # a file, not a pipe: nobody reads it while we measure
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        ncpu = os.cpu_count() or 1
        if pin and ncpu >= 2:
            os.sched_setaffinity(proc.pid, {0})
            os.sched_setaffinity(0, {1})
        try:
            return _measure(n, proc, socks, sel, seconds, warmup)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.kill(proc.pid, signal.SIGKILL)
                    proc.wait(5)
            sel.close()
            for s in socks:
                s.close()
            if pin:
                os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


def _measure(n, proc, socks, sel, seconds, warmup) -> dict:
    addr = [None] * n
    seq = [0] * n
    last_gpi = [None] * n  # (wall, time_boot_ms)
    first_gpi = [None] * n
    gaps_late = 0
    gaps = 0
    gpi_count = 0
    rx = 0
    unpack_boot = struct.Struct("<I").unpack_from
    t_start = time.monotonic()
    t_measure = t_start + warmup
    t_end = t_measure + seconds
    next_sp = t_start
    measuring = False
    cpu0 = None
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        if proc.poll() is not None:
            raise RuntimeError(f"stand-in exited with {proc.returncode}")
        if not measuring and now >= t_measure:
            measuring = True
            cpu0 = (_cpu_s(proc.pid), now)
            first_gpi = [None] * n
            gaps = gaps_late = gpi_count = rx = 0
        for key, _ in sel.select(max(0.0, min(next_sp, t_end) - now)):
            i = key.data
            s = key.fileobj
            for _ in range(64):
                try:
                    data, a = s.recvfrom(2048)
                except BlockingIOError:
                    break
                addr[i] = a
                for pkt in parse(data):
                    rx += 1
                    if pkt.msgid == GPI:
                        wall = time.monotonic()
                        boot = unpack_boot(pkt.payload)[0]
                        if measuring:
                            gpi_count += 1
                            if first_gpi[i] is None:
                                first_gpi[i] = (wall, boot)
                            elif last_gpi[i] is not None:
                                gaps += 1
                                if wall - last_gpi[i][0] > 2 * GPI_PERIOD:
                                    gaps_late += 1
                        last_gpi[i] = (wall, boot)
        now = time.monotonic()
        if now >= next_sp:  # 20 Hz velocity setpoints to every vehicle that has been heard
            next_sp += 0.05
            if next_sp < now:
                next_sp = now + 0.05
            boot_ms = int((now - t_start) * 1000) & 0xFFFFFFFF
            for i in range(n):
                if addr[i] is None:
                    continue
                payload = SPT.layout.pack(boot_ms, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                          3527, (i % 255) + 1, 1, 1)
                socks[i].sendto(frame(SPT, payload, seq[i], 255, 190), addr[i])
                seq[i] = (seq[i] + 1) & 0xFF
    cpu1 = (_cpu_s(proc.pid), time.monotonic())
    wall = cpu1[1] - cpu0[1]
    rtfs = [(last_gpi[i][1] - first_gpi[i][1]) / 1000.0 / (last_gpi[i][0] - first_gpi[i][0])
            for i in range(n) if first_gpi[i] is not None and last_gpi[i][0] > first_gpi[i][0] + 1.0]
    expected = n * wall / GPI_PERIOD
    cpu = (cpu1[0] - cpu0[0]) / wall
    return {
        "n": n,
        "rtf": min(rtfs) if rtfs else 0.0,
        "rtf_mean": sum(rtfs) / len(rtfs) if rtfs else 0.0,
        "late": gaps_late / gaps if gaps else 1.0,
        "received": gpi_count / expected if expected else 0.0,
        "cpu": cpu,
        "cpu_per_vehicle_us": cpu / n * 1e6,
        "rx_per_s": rx / wall,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--counts", default="100,250,500,1000,1500,2000")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--pin", action="store_true", help="pin the stand-in to core 0 and the client to core 1")
    args = ap.parse_args()
    print(f"{'vehicles':>8} {'RTF min':>8} {'RTF mean':>8} {'late':>7} {'received':>8} {'CPU':>6} "
          f"{'us CPU/veh/s':>12} {'client rx/s':>11}  verdict")
    best = 0
    for n in [int(x) for x in args.counts.split(",")]:
        r = run_count(n, args.seconds, args.warmup, args.pin)
        ok = r["rtf"] >= 0.99 and r["late"] <= 0.001 and r["received"] >= 0.995
        best = n if ok else best
        print(f"{n:>8} {r['rtf']:>8.4f} {r['rtf_mean']:>8.4f} {r['late'] * 100:>6.2f}% {r['received'] * 100:>7.1f}% "
              f"{r['cpu'] * 100:>5.0f}% {r['cpu_per_vehicle_us']:>12.0f} {r['rx_per_s']:>11.0f}  "
              f"{'ok' if ok else 'FAIL'}", flush=True)
    print(f"largest real-time count: {best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
