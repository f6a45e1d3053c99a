"""Benchmark: the largest fleet the stand-in keeps in real time on one core.

For each vehicle count N, the stand-in (``python -m guidance sitl``, default rates) runs in its
own process, one thread. By default it is pinned to core 0 and this client to core 1
(``--no-pin`` leaves both to the scheduler), so "one core" is literal and the client's own
work is not charged to the stand-in. The client receives every vehicle's telemetry on N
udpin sockets (one epoll) and sends 20 Hz SET_POSITION_TARGET_LOCAL_NED velocity setpoints
to every vehicle. It is lean on purpose (one recv per ready socket, header-only counting,
a CRC check of each GLOBAL_POSITION_INT) and reports its own CPU, so that it is visibly not
the bottleneck. The measurement starts ``--warmup`` seconds after the stand-in says it is
ready, and lasts ``--seconds``:

- RTF: the vehicles' own clock (GLOBAL_POSITION_INT time_boot_ms) advanced over the
  window divided by the wall time (the sim clock lags when the loop is overloaded);
- late telemetry: GLOBAL_POSITION_INT gaps longer than two periods (0.2 s at 10 Hz);
- received/expected GLOBAL_POSITION_INT;
- the stand-in's CPU time over the window (from /proc), per vehicle, and the client's;
- how busy core 0 was (/proc/stat): well above the stand-in's own CPU means other
  processes were running on its core.

A count passes with RTF >= 0.99, no late telemetry (at most 0.1 % of gaps, for a shared
machine) and at least 99.5 % of the expected messages. The load average is printed before
and after: on a shared machine, a FAIL at low stand-in CPU means it was waiting for the
core, not saturated. Run::

    python -m bench.bench_sitl --counts 500,1000,1500,2000,2500 --seconds 10 --warmup 3   (from the repository root)
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import struct
import sys
import tempfile
import time
from pathlib import Path

from bench.proc import cpu_seconds
from guidance.contracts.mavcodec import crc16, frame, msg_type
from guidance.runtime.ports import free_udp_base
from guidance.runtime.processes import ChildProcess, cli_argv
from sitl.cli import READY_PREFIX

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


def _core_busy(core: int) -> tuple[float, float]:
    """(busy, total) jiffies of one core so far, from /proc/stat."""
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith(f"cpu{core} "):
            v = [int(x) for x in line.split()[1:]]
            idle = v[3] + v[4]  # idle + iowait
            return float(sum(v[:8]) - idle), float(sum(v[:8]))
    return 0.0, 0.0


def run_count(n: int, seconds: float, warmup: float, pin: bool) -> dict:
    base = free_udp_base(n)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(SCENARIO.format(n=n))
        socks = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
            s.bind(("127.0.0.1", base + i))
            s.setblocking(False)
            socks.append(s)
        argv = cli_argv("sitl", str(path), "--port-base", str(base), "--no-world", "-q", "--summary-every", "3600")
        # Its output goes to a file, not a pipe: nobody reads it while we measure.
        proc = ChildProcess(argv, Path(tmp) / "sitl.out", name="sitl").start()
        ncpu = os.cpu_count() or 1
        pinned = pin and ncpu >= 2
        if pinned:
            os.sched_setaffinity(proc.pid, {0})
            os.sched_setaffinity(0, {1})
        ep = select.epoll()
        try:
            proc.wait_ready(READY_PREFIX, 120.0)  # a loaded machine can take seconds to import
            for i, s in enumerate(socks):
                ep.register(s.fileno(), select.EPOLLIN)
            r = _measure(n, proc, socks, ep, seconds, warmup)
            r["pinned"] = pinned
            r["sitl_out"] = proc.log_text()[-2000:]
            return r
        finally:
            proc.stop(10.0)
            ep.close()
            for s in socks:
                s.close()
            if pinned:
                os.sched_setaffinity(0, set(range(ncpu)))


def _measure(n, proc, socks, ep, seconds, warmup) -> dict:
    """The client loop. Lean on purpose, so that the stand-in, not the client, is what is measured.

    Every datagram is read and every packet in it counted. A GLOBAL_POSITION_INT is
    CRC-checked and its time_boot_ms read; other packets are counted by their header only.
    One clock reading per ready socket stamps what it held.
    """
    fd_index = {s.fileno(): i for i, s in enumerate(socks)}
    recv = [s.recv for s in socks]
    send = [None] * n  # the socket's send, once connected to the vehicle's port (learned from its first packet)
    seq = [0] * n
    last_gpi = [None] * n  # (wall, time_boot_ms)
    first_gpi = [None] * n
    gaps_late = 0
    gaps = 0
    gpi_count = 0
    rx = 0
    bad = 0
    late_s = 2 * GPI_PERIOD
    unpack_boot = struct.Struct("<I").unpack_from
    crc_extra_gpi = msg_type(GPI).extra_byte
    sp_pack = SPT.layout.pack
    monotonic = time.monotonic
    t_start = monotonic()
    t_measure = t_start + warmup
    t_end = t_measure + seconds
    next_sp = t_start
    measuring = False
    cpu0 = None
    poll = ep.poll
    while True:
        now = monotonic()
        if now >= t_end:
            break
        if not proc.alive():
            raise RuntimeError(f"stand-in exited with {proc.returncode}")
        if not measuring and now >= t_measure:
            measuring = True
            cpu0 = (cpu_seconds(proc.pid), now, os.times(), _core_busy(0))
            first_gpi = [None] * n
            gaps = gaps_late = gpi_count = rx = 0
        for fd, _ in poll(max(0.0, min(next_sp, t_end) - now), 4096):
            i = fd_index[fd]
            if send[i] is None:  # the vehicle's first packet: learn its port, then talk to it alone
                sk = socks[i]
                try:
                    _, a = sk.recvfrom(2048, socket.MSG_PEEK)
                except BlockingIOError:
                    continue
                sk.connect(a)
                send[i] = sk.send
            rcv = recv[i]
            wall = monotonic()
            for _ in range(1):  # one datagram per event: epoll is level-triggered and reports the rest
                try:
                    data = rcv(2048)
                except BlockingIOError:
                    break
                except OSError:
                    continue
                off, size = 0, len(data)
                while off + 12 <= size:  # the packets in the datagram (the stand-in bundles a tick's)
                    if data[off] != 0xFD:
                        bad += 1
                        break
                    plen = data[off + 1]
                    end = off + 12 + plen
                    rx += 1
                    if data[off + 7] == GPI and not data[off + 8] and not data[off + 9]:
                        if crc16(crc_extra_gpi, crc16(data[off + 1:end - 2])) != (data[end - 2] | (data[end - 1] << 8)):
                            bad += 1
                        else:
                            boot = unpack_boot(data, off + 10)[0]
                            if measuring:
                                gpi_count += 1
                                if first_gpi[i] is None:
                                    first_gpi[i] = (wall, boot)
                                else:
                                    gaps += 1
                                    if wall - last_gpi[i][0] > late_s:
                                        gaps_late += 1
                            last_gpi[i] = (wall, boot)
                    off = end + (13 if data[off + 2] & 1 else 0)
        now = monotonic()
        if now >= next_sp:  # 20 Hz velocity setpoints to every vehicle that has been heard
            next_sp += 0.05
            if next_sp < now:
                next_sp = now + 0.05
            boot_ms = int((now - t_start) * 1000) & 0xFFFFFFFF
            for i in range(n):
                snd = send[i]
                if snd is None:
                    continue
                payload = sp_pack(boot_ms, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                  3527, (i % 255) + 1, 1, 1)
                try:
                    snd(frame(SPT, payload, seq[i], 255, 190))
                except OSError:
                    pass
                seq[i] = (seq[i] + 1) & 0xFF
    t1 = os.times()
    busy1 = _core_busy(0)
    cpu1 = (cpu_seconds(proc.pid), monotonic())
    wall = cpu1[1] - cpu0[1]
    rtfs = [(last_gpi[i][1] - first_gpi[i][1]) / 1000.0 / (last_gpi[i][0] - first_gpi[i][0])
            for i in range(n) if first_gpi[i] is not None and last_gpi[i][0] > first_gpi[i][0] + 1.0]
    expected = n * wall / GPI_PERIOD
    cpu = (cpu1[0] - cpu0[0]) / wall
    t0 = cpu0[2]
    return {
        "n": n,
        "rtf": min(rtfs) if rtfs else 0.0,
        "rtf_mean": sum(rtfs) / len(rtfs) if rtfs else 0.0,
        "late": gaps_late / gaps if gaps else 1.0,
        "received": gpi_count / expected if expected else 0.0,
        "cpu": cpu,
        "cpu_per_vehicle_us": cpu / n * 1e6,
        "client_cpu": (t1.user + t1.system - t0.user - t0.system) / wall,
        "core0_busy": (busy1[0] - cpu0[3][0]) / max(busy1[1] - cpu0[3][1], 1.0),
        "rx_per_s": rx / wall,
        "bad_crc": bad,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--counts", default="100,250,500,1000,1500,2000")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--no-pin", dest="pin", action="store_false",
                    help="do not pin the stand-in to core 0 and the client to core 1 (pinned by default)")
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores, "
          f"{'stand-in pinned to core 0, client to core 1' if args.pin else 'not pinned'}")
    print(f"{'vehicles':>8} {'RTF min':>8} {'RTF mean':>8} {'late':>7} {'received':>8} {'CPU':>6} "
          f"{'us CPU/veh/s':>12} {'client CPU':>10} {'core 0 busy':>11} {'client rx/s':>11}  verdict")
    best = 0
    for n in [int(x) for x in args.counts.split(",")]:
        r = run_count(n, args.seconds, args.warmup, args.pin)
        ok = r["rtf"] >= 0.99 and r["late"] <= 0.001 and r["received"] >= 0.995
        best = n if ok else best
        print(f"{n:>8} {r['rtf']:>8.4f} {r['rtf_mean']:>8.4f} {r['late'] * 100:>6.2f}% {r['received'] * 100:>7.1f}% "
              f"{r['cpu'] * 100:>5.0f}% {r['cpu_per_vehicle_us']:>12.0f} {r['client_cpu'] * 100:>9.0f}% "
              f"{r['core0_busy'] * 100:>10.0f}% "
              f"{r['rx_per_s']:>11.0f}  {'ok' if ok else 'FAIL'}", flush=True)
        if r["bad_crc"]:
            print(f"         {r['bad_crc']} GLOBAL_POSITION_INT packets failed the CRC check")
    load = os.getloadavg()
    print(f"largest real-time count: {best} (load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
