"""Fault campaign: inject each fault into a live swarm run and report what it did.

    python -m bench.fault_campaign                          # every fault, swarm-20, JSON + markdown table
    python -m bench.fault_campaign --faults partition,record-kill --out /tmp/faults

Per fault: vehicles lost (0 expected), the minimum separation during the fault (from the
fault's start to ``--after-s`` after its end, on the recorded tracks), the time to recover
(first instant after the fault's end when every vehicle is ``flying`` again and setpoints
reach the bridge side's log), and the samples lost in the log over the fault window
(state and setpoint samples against their rates). Writes ``faults.json`` naming the commit
and the machine, and prints the table. Every run is on loopback, or inside two network
namespaces the campaign makes and removes itself (``partition``).

The faults, their injection and the expected outcome are in docs/faults.md. The tests
(tests/guidance/app/test_faults_*.py and friends) run the same injections, shorter.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import Scenario
from guidance.offline.analysis import RunSeries, series_from_log, track_min_separation
from guidance.runtime.processes import ChildProcess, poll_until
from sitl.closest import closest_from_log

__all__ = ["NetnsPair", "netns_unavailable", "ProcessStack", "FaultFigures", "fault_figures", "phase_timeline",
           "kill_restart", "fly"]


# ----------------------------------------------------------------------------- two hosts in network namespaces
def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


def netns_unavailable() -> str | None:
    """Why two network namespaces cannot be made here (None: they can): needs root (CAP_NET_ADMIN), ``ip``, ``tc``."""
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"no `{tool}` command (iproute2) on this machine"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN); the suite is not running as root"
    probe = f"sgprobe{uuid.uuid4().hex[:6]}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` refused: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


class NetnsPair:
    """Two "hosts": network namespaces A and B joined by one veth link (10.77.x.1 in A, .2 in B).

    Only the namespaces' own addresses are used; :meth:`remove` deletes both (and the link).
    :meth:`cut` makes the link lose every packet in both directions (a zero-length ``pfifo`` on both ends:
    what a partition in the network between two hosts looks like to them, no link-down
    signal, TCP sessions stay up until their lease runs out); :meth:`heal` removes it.
    """

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.a, self.b = f"sgA{tag}", f"sgB{tag}"
        self.dev_a, self.dev_b = f"va{tag}", f"vb{tag}"
        octet = int(tag[:2], 16)
        self.addr_a, self.addr_b = f"10.77.{octet}.1", f"10.77.{octet}.2"
        self.made = False

    def create(self) -> "NetnsPair":
        _ip("netns", "add", self.a)
        self.made = True
        _ip("netns", "add", self.b)
        _ip("link", "add", self.dev_a, "type", "veth", "peer", "name", self.dev_b)
        _ip("link", "set", self.dev_a, "netns", self.a)
        _ip("link", "set", self.dev_b, "netns", self.b)
        for ns, dev, addr in ((self.a, self.dev_a, self.addr_a), (self.b, self.dev_b, self.addr_b)):
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        return self

    def argv(self, ns: str, argv: list[str]) -> list[str]:
        """``argv`` run inside ``ns`` (``ip netns exec`` execs it: the child's PID is the command's own)."""
        return ["ip", "netns", "exec", ns, *argv]

    def cut(self) -> None:
        for ns, dev in ((self.a, self.dev_a), (self.b, self.dev_b)):
            # A zero-length FIFO drops every packet sent (netem is not in every kernel: it is not in this one).
            subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "pfifo", "limit", "0"],
                           check=True, capture_output=True, timeout=10)

    def heal(self) -> None:
        for ns, dev in ((self.a, self.dev_a), (self.b, self.dev_b)):
            subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root"],
                           check=False, capture_output=True, timeout=10)

    def remove(self) -> None:
        if self.made:
            for ns in (self.a, self.b):
                _ip("netns", "del", ns, check=False)
            self.made = False

    def __enter__(self) -> "NetnsPair":
        return self.create()

    def __exit__(self, *exc: object) -> None:
        self.remove()


class ProcessStack:
    """Every part a process of its own, each a client of its host's router (``swarm-guidance router``).

    With ``net`` (a :class:`NetnsPair`), two hosts: A runs a router, the stand-in (and world), the
    bridge and the recorder; B runs a router connected to A's, and the daemon; each part is a
    client of its own host's router on 127.0.0.1:7447 inside its namespace. Without ``net``, one
    host on loopback: one standalone router on a free port, every part its client.
    ``start()`` brings it up (the world's clock is held until every vehicle flies);
    ``stop()`` stops it in order (the bridge first: it lands the vehicles).
    """

    def __init__(self, sc: Scenario, out: Path, net: NetnsPair | None = None,
                 extra: dict[str, list[str]] | None = None) -> None:
        from guidance.runtime.ports import free_tcp_port, free_udp_base

        self.net, self.sc, self.out = net, sc, out
        out.mkdir(parents=True, exist_ok=True)
        self.run_log = out / "run.mcap"
        port = 7447 if net is not None else free_tcp_port()
        udp = 14540 if net is not None else free_udp_base(sc.count)
        self.endpoint = f"tcp/127.0.0.1:{port}"
        local = ["--mode", "client", "--connect", self.endpoint]
        py = [sys.executable, "-m", "guidance"]
        scen, count = str(sc.path), ["--count", str(sc.count)]
        vehicles = []
        for k, uid in enumerate(sc.uav_ids()):
            vehicles += ["--vehicle", f"{uid}=udpin:127.0.0.1:{udp + k}"]
        a, b = (net.a, net.b) if net is not None else (None, None)
        routers = {"router-a": (a, [*py, "router", "--listen", self.endpoint])}
        if net is not None:
            routers["router-a"][1].extend(["--listen", f"tcp/{net.addr_a}:{port}"])
            routers["router-b"] = (b, [*py, "router", "--listen", self.endpoint, "--connect", f"tcp/{net.addr_a}:{port}"])
        argvs = {
            **routers,
            "record": (a, [*py, "-q", "record", scen, "--out", str(self.run_log), *local]),
            "sitl": (a, [*py, "sitl", scen, *count, "--port-base", str(udp), "--hold-until-flying", *local]),
            "daemon": (b, [*py, "daemon", scen, *count, *local]),
            "bridge": (a, [*py, "bridge", scen, *count, "--only-listed", *vehicles, *local]),
        }
        for name, more in (extra or {}).items():
            argvs[name][1].extend(more)
        self.routers = list(routers)
        self.parts = {n: ChildProcess(argv if ns is None else net.argv(ns, argv), out / f"{n}.log", name=n)
                      for n, (ns, argv) in argvs.items()}

    def start(self) -> None:
        for name in self.routers:
            self.parts[name].start().wait_ready("router listening", 20.0)
        self.parts["record"].start()
        time.sleep(0.5)  # the recorder subscribes before anything is published
        for name in ("sitl", "daemon", "bridge"):
            self.parts[name].start()

    def restart(self, name: str) -> None:
        """Start a part again with the same arguments (its log goes to NAME-restart.log)."""
        old = self.parts[name]
        if old.returncode is None:
            raise RuntimeError(f"{name} is still running")
        self.parts[name] = ChildProcess(old.argv, old.log_path.with_name(f"{name}-restart.log"), name=name).start()

    def world_started(self) -> bool:
        return "world clock started" in self.parts["sitl"].log_text()

    def wait_world_started(self, timeout_s: float) -> float:
        """Wait until every vehicle flies and the world's clock runs; the Unix time it was seen."""
        if not poll_until(self.world_started, timeout_s, 0.1, give_up=self.crashed):
            raise RuntimeError(f"the world never started (exited: {self.crashed()}):\n{self.parts['bridge'].tail(20)}")
        return time.time()

    def crashed(self) -> list[str]:
        return [n for n, p in self.parts.items() if p.returncode is not None]

    def stop(self) -> dict[str, int | None]:
        rcs = {}
        for name, timeout in (("bridge", 60.0), ("daemon", 10.0), ("sitl", 10.0), ("record", 10.0),
                              *((r, 10.0) for r in reversed(self.routers))):
            rcs[name] = self.parts[name].stop(timeout)
        return rcs


# ----------------------------------------------------------------------------- figures from a run log
@dataclass
class FaultFigures:
    """What one fault did, from the run log (times in s of the scenario clock unless noted)."""

    fault: str
    vehicles_lost: int
    min_separation_m: float | None
    min_separation_at_s: float | None
    recover_s: float | None  # from the fault's end to every vehicle flying on fresh setpoints again
    samples_lost: dict = field(default_factory=dict)  # kind -> {"expected", "got", "lost"}
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def phase_timeline(samples, prefix: str) -> dict[int, list[tuple[float, str, str]]]:
    """Each UAV's lifecycle phases in a log: (receive time Unix s, phase, detail), changes only."""
    p = f"{prefix}/status/"
    out: dict[int, list[tuple[float, str, str]]] = {}
    for s in samples:
        if not s.key.startswith(p):
            continue
        try:
            m = wire.decode(s.payload, wire.VehicleStatus)
        except wire.WireError:
            continue
        rows = out.setdefault(m.id, [])
        if not rows or rows[-1][1] != m.phase:
            rows.append((s.log_time_s, m.phase, m.detail))
    return out


LOST_PHASES = ("link_lost", "error", "landed")
UNSAMPLED_S = 0.5  # s: a row between two state samples of a UAV further apart than this has no known position


def _unknown_where_unsampled(series: RunSeries, unix_of: np.ndarray, samples, prefix: str) -> None:
    """Positions set to NaN (in place) inside gaps of a UAV's state samples longer than UNSAMPLED_S: across a gap
    (a dead bridge) the aligned track is a straight line between the samples around it, not a measurement."""
    times: dict[int, list[float]] = {}
    p = f"{prefix}/state/"
    for smp in samples:
        if smp.key.startswith(p):
            times.setdefault(int(smp.key[len(p):]), []).append(smp.log_time_s)
    for j, uid in enumerate(series.ids):
        t = np.sort(np.asarray(times.get(uid, []), dtype=np.float64))
        if t.size == 0:
            series.positions[:, j, :] = np.nan
            continue
        k = np.clip(np.searchsorted(t, unix_of), 1, max(t.size - 1, 1))
        bracket = t[np.minimum(k, t.size - 1)] - t[k - 1]  # the samples around each row, and how far apart
        outside = (unix_of < t[0] - UNSAMPLED_S) | (unix_of > t[-1] + UNSAMPLED_S)
        series.positions[(bracket > UNSAMPLED_S) | outside, j, :] = np.nan


def fault_figures(fault: str, run_log: Path, sc: Scenario, fault_start_unix: float, fault_end_unix: float,
                  after_s: float = 10.0, kinds: dict[str, float] | None = None) -> FaultFigures:
    """The figures of one fault from the run log: the window is [fault start, fault end + ``after_s``] (Unix s)."""
    from guidance.logs.runlog import read_run_log

    log = read_run_log(run_log)
    series = series_from_log(log)
    keys = Keys(sc.prefix)
    # The series is aligned on target samples; their receive times give each row's Unix time.
    tg_rx = np.array(sorted(s.log_time_s for s in log.samples if s.key == keys.target))
    st = np.array(sorted((s.log_time_s, wire.decode(s.payload, wire.Target).st or 0.0)
                         for s in log.samples if s.key == keys.target))
    unix_of = np.interp(series.t, st[:, 1], st[:, 0]) if st.size and tg_rx.size else np.zeros_like(series.t)
    hi = fault_end_unix + after_s
    _unknown_where_unsampled(series, unix_of, log.samples, sc.prefix)
    win = series.rows((unix_of >= fault_start_unix) & (unix_of <= hi))
    ext = track_min_separation(win) if win.t.size else None
    timeline = phase_timeline(log.samples, sc.prefix)
    # Lost: in error, or landed, or link_lost without ever flying (or stopping in order) again afterwards.
    lost, episodes = [], 0
    for uid, rows in timeline.items():
        for k, (t, ph, _) in enumerate(rows):
            if not fault_start_unix <= t <= hi or ph not in LOST_PHASES:
                continue
            episodes += ph == "link_lost"
            if ph != "link_lost" or not any(p in ("flying", "stopping") for _, p, _ in rows[k + 1:]):
                lost.append(uid)
                break
    statuses = []
    for smp in log.samples:
        if smp.key.startswith(f"{sc.prefix}/status/"):
            try:
                m = wire.decode(smp.payload, wire.VehicleStatus)
            except wire.WireError:
                continue
            statuses.append((smp.log_time_s, m.id, m.phase))
    recover = _recover_time(sorted(statuses), sc.uav_ids(), fault_end_unix, hi + 30.0)
    rates = kinds or {"state": sc.rates.telemetry_hz, "setpoint": sc.rates.guidance_hz}
    lost_samples = {}
    for kind, hz in rates.items():
        p = f"{sc.prefix}/{kind}/"
        times: dict[str, list[float]] = {}
        for s in log.samples:
            if s.key.startswith(p) and fault_start_unix <= s.log_time_s <= hi:
                times.setdefault(s.key, []).append(s.log_time_s)
        got = sum(len(v) for v in times.values())
        expected = int(round((hi - fault_start_unix) * hz * sc.count))
        gaps = [max(np.diff([fault_start_unix, *v, hi])) for v in times.values()]
        lost_samples[kind] = {"expected": expected, "got": got, "lost": max(0, expected - got),
                              "max_gap_s": round(float(max(gaps)), 3) if gaps else round(hi - fault_start_unix, 3)}
    fig = FaultFigures(fault, len(lost), None if ext is None else round(ext.value, 3),
                       None if ext is None else round(ext.t, 2), recover, lost_samples)
    if log.truncated:
        fig.notes.append(f"log damaged: {log.problems[-1]}")
    fig.extra.update(lost_uavs=sorted(lost), link_lost_episodes=episodes, window_unix=[fault_start_unix, fault_end_unix, hi])
    return fig


def _recover_time(statuses: list[tuple[float, int, str]], ids: list[int], after_unix: float, until_unix: float,
                  fresh_s: float = 2.5) -> float | None:
    """Seconds from ``after_unix`` until every UAV reports ``flying`` in a status at most ``fresh_s`` old (the bridge
    sends one per vehicle at 1 Hz and on change: a dead bridge's last "flying" goes stale); None if not by
    ``until_unix``. ``statuses``: (receive time, UAV id, phase) of every status sample, in time order."""
    latest: dict[int, tuple[float, str]] = {}
    for t, uid, ph in statuses:
        latest[uid] = (t, ph)
        if t < after_unix:
            continue
        if t > until_unix:
            break
        if all(i in latest and latest[i][1] == "flying" and t - latest[i][0] <= fresh_s for i in ids):
            return round(t - after_unix, 3)
    return None


# ----------------------------------------------------------------------------- the faults
@dataclass
class Plan:
    """One campaign run: the scenario (a copy with its duration), where output goes, when to inject (s of
    the scenario clock) and the bring-up bound (s)."""

    sc: Scenario
    out: Path
    at_s: float = 8.0
    bringup_s: float = 120.0


def _wait_st(view, st: float, timeout_s: float) -> None:
    if not poll_until(lambda: view.world_st >= st, timeout_s, 0.05):
        raise RuntimeError(f"the scenario clock never reached {st} s (at {view.world_st})")


def _local_run(name: str, plan: Plan, inject, extra: dict[str, list[str]] | None = None,
               probe: bool = False, keep: tuple[str, ...] = (), without: tuple[str, ...] = (),
               started=None) -> FaultFigures:
    """A run through ``up``'s LocalStack: ``inject(stack)`` at ``plan.at_s`` returns (start, end) Unix times and
    any extra figures. ``probe``: a second recorder (``probe.mcap``) measures, for faults of the recorder itself.
    ``keep``: parts whose exit is the fault's expected outcome (the others must keep running). ``without``: parts
    not started as children; ``started(stack)`` runs once the stack is up (to start a replacement in-process)."""
    from guidance.app.up import LocalStack

    stack = LocalStack(plan.sc, plan.out)
    for part in without:
        stack.parts.pop(part)
    for part, more in (extra or {}).items():
        stack.parts[part].argv.extend(more)
    probe_proc = None
    log_path = stack.run_log
    if probe:
        log_path = plan.out / "probe.mcap"
        probe_proc = ChildProcess([sys.executable, "-m", "guidance", "-q", "record", str(plan.sc.path), "--out",
                                   str(log_path), "--mode", "client", "--connect", stack.endpoint],
                                  plan.out / "probe.log", name="probe")
    more: dict = {}
    try:
        stack.start()
        if started is not None:
            started(stack)
        if probe_proc is not None:
            probe_proc.start()
        v = stack.view
        if not poll_until(lambda: v.world_running, plan.bringup_s, 0.1, give_up=stack.crashed):
            raise RuntimeError(f"{name}: not all flying: {v.phases} (exited: {stack.crashed()})")
        _wait_st(v, plan.at_s, 60.0)
        start, end, more = inject(stack)
        poll_until(lambda: v.world_started and not v.world_running, plan.sc.run.duration_s + 60.0, 0.2,
                   give_up=lambda: bool(set(stack.crashed()) - set(keep)))
        more["exited"] = [n for n in stack.crashed() if n not in keep]
    finally:
        stack.shutdown()
        if probe_proc is not None:
            probe_proc.stop(10.0)
    fig = fault_figures(name, log_path, plan.sc, start, end)
    fig.extra.update(more)
    # The stand-in's own positions over the whole flight: the truth, where the logged tracks are
    # telemetry (late by up to the link's jitter, differently per vehicle).
    fig.extra["true_closest"] = closest_from_log(plan.out / "sitl.log")
    return fig


def kill_restart(stack, name: str, down_s: float) -> tuple[float, float]:
    """SIGKILL the part ``name`` of a LocalStack or ProcessStack by its PID, start it again ``down_s`` (s) later;
    (killed, restarted) Unix times (a router: once it listens again)."""
    part = stack.parts[name]
    start = time.time()
    os.kill(part.pid, signal.SIGKILL)
    part.wait(5.0)
    time.sleep(down_s)
    stack.restart(name)
    if name.startswith("router"):
        stack.parts[name].wait_ready("router listening", 20.0)
    return start, time.time()


def fly(run: ProcessStack, at_s: float, inject, bringup_s: float = 120.0) -> tuple[float, float, list[str], dict]:
    """Start ``run``, call ``inject(run)`` -> (start, end) Unix times at ``at_s`` of the scenario clock, fly to the
    scenario's end, stop in order; (start, end, parts that exited on their own, exit codes)."""
    try:
        run.start()
        t0 = run.wait_world_started(bringup_s)
        time.sleep(max(0.0, at_s - (time.time() - t0)))
        start, end = inject(run)
        time.sleep(max(0.0, run.sc.run.duration_s - (time.time() - t0)) + 1.0)
        exited = run.crashed()
    finally:
        rcs = run.stop()
    return start, end, exited, rcs


def fault_daemon_kill(plan: Plan, down_s: float = 3.0) -> FaultFigures:
    def inject(stack):
        return (*kill_restart(stack, "daemon", down_s), {})
    return _local_run("daemon SIGKILL, restart after 3 s", plan, inject)


def fault_bridge_kill(plan: Plan, down_s: float = 2.0) -> FaultFigures:
    def inject(stack):
        start, end = kill_restart(stack, "bridge", down_s)  # meanwhile the vehicles' own failsafe (COM_OF_LOSS_T)
        new = stack.parts["bridge"]
        n = plan.sc.count
        poll_until(lambda: new.log_text().count("already airborne") >= n, 30.0, 0.2)
        text = new.log_text()
        return start, end, {"adopted_in_air": text.count("already airborne"), "takeoffs": text.count("-> taking_off")}
    return _local_run("bridge SIGKILL, restart", plan, inject)


def fault_router_up(plan: Plan, down_s: float = 2.0) -> FaultFigures:
    def inject(stack):
        start = time.time()
        stack.restart_router(down_s)
        return start, time.time(), {}
    return _local_run("router restart (in up)", plan, inject)


def fault_link(plan: Plan, loss: float = 0.2, jitter_ms: float = 200.0) -> FaultFigures:
    holder: dict = {}

    def inject(stack):  # the fault runs the whole flight: judged from the injection point to the end
        holder["start"] = time.time()
        poll_until(lambda: not stack.view.world_running, plan.sc.run.duration_s + 30.0, 0.2)
        return holder["start"], time.time() - 10.0, {}
    args = ["--loss-up", str(loss), "--loss-down", str(loss), "--jitter-ms", str(jitter_ms), "--fault-seed", "7"]
    return _local_run(f"stand-in link: {loss:.0%} loss, {jitter_ms:g} ms jitter", plan, inject, extra={"sitl": args})


def without_lag_cap(sc: Scenario) -> Scenario:
    """``sc`` (a copy in its own file) with the lag-aware cap taken out of ``[law]`` (the paper's law alone),
    written into the file and loaded again."""
    from guidance.contracts.scenario import load_scenario

    path = Path(sc.path)
    text, n = re.subn(r"(?m)^(lag_s|accel_mps2)\s*=.*\n", "", path.read_text())
    if n != 2:
        raise ValueError(f"{path}: expected [law] lag_s and accel_mps2 to take out")
    path.write_text(text)
    return load_scenario(str(path), count=sc.count)


def fault_link_paper_law(plan: Plan) -> FaultFigures:
    """The link fault with the paper's law alone, no lag-aware cap: what the cap is for (docs/faults.md)."""
    plan = Plan(without_lag_cap(plan.sc), plan.out, plan.at_s, plan.bringup_s)
    fig = fault_link(plan)
    fig.fault += ", the paper's law alone (no lag-aware cap)"
    return fig


def fault_record_kill(plan: Plan, flush_s: float = 1.0) -> FaultFigures:
    from guidance.logs.runlog import read_run_log

    def inject(stack):
        rec = stack.parts["record"]
        start = time.time()
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(5.0)
        killed = time.time()
        log = read_run_log(stack.run_log)  # the killed recorder's log: readable, cut at its last flush
        last = max((s.log_time_s for s in log.samples), default=math.nan)
        return start, killed, {"killed_log_samples": len(log.samples), "killed_log_truncated": log.truncated,
                               "lost_tail_s": round(killed - last, 3), "flush_s": flush_s}
    return _local_run("record SIGKILL", plan, inject, extra={"record": ["--flush-s", str(flush_s)]}, probe=True,
                      keep=("record",))


def fault_disk_full(plan: Plan, size: str = "256k") -> FaultFigures:
    """The recorder writes into a tmpfs of ``size`` mounted in a mount namespace of its own (``unshare -m``):
    the kernel's real ENOSPC, which RLIMIT_FSIZE would not give (that is SIGXFSZ, then EFBIG)."""
    full_dir = plan.out / "full"
    full_dir.mkdir(parents=True, exist_ok=True)
    holder: dict = {}

    def inject(stack):
        cmd = (f"mount -t tmpfs -o size={size} sgfull {full_dir} && exec {sys.executable} -m guidance -q record "
               f"{plan.sc.path} --out {full_dir}/run.mcap --mode client --connect {stack.endpoint}")
        rec = holder["rec"] = ChildProcess(["unshare", "-m", "--propagation", "private", "sh", "-c", cmd],
                                           plan.out / "record-full.log", name="record-full").start()
        start = time.time()
        rc = rec.wait(60.0)
        end = time.time()
        text = rec.log_text().strip().splitlines()
        return start, end, {"record_exit": rc, "record_error": text[-1] if text else ""}
    try:
        return _local_run(f"disk full for record ({size} tmpfs)", plan, inject)
    finally:
        if "rec" in holder:
            holder["rec"].stop(5.0)


def fault_clock_jump(plan: Plan, jump_s: float = 3600.0, hold_s: float = 6.0) -> FaultFigures:
    """The daemon's wall clock (its setpoints' ``t``) jumps ``jump_s`` ahead, then back after ``hold_s``: the daemon
    runs in this process (its wall clock injected), a client of up's router like the child it replaces."""
    import threading

    from guidance.daemon.service import GuidanceDaemon
    from guidance.runtime.zenoh_session import build_config, open_session

    offset = [0.0]
    holder: dict = {}

    def inject(stack):
        start = time.time()
        offset[0] = jump_s
        time.sleep(hold_s)
        offset[0] = 0.0
        return start, time.time(), {"jump_s": jump_s}

    def started(stack) -> None:
        sess = holder["session"] = open_session(build_config("client", [stack.endpoint], []))
        d = holder["daemon"] = GuidanceDaemon(plan.sc, sess, wall_clock=lambda: time.time() + offset[0])
        d.start()
        stop = holder["stop"] = threading.Event()
        holder["thread"] = threading.Thread(target=d.run, args=(stop,), daemon=True)
        holder["thread"].start()
    try:
        return _local_run(f"clock jump: daemon wall clock +{jump_s:g} s, then back", plan, inject,
                          without=("daemon",), started=started)
    finally:
        if "stop" in holder:
            holder["stop"].set()
            holder["thread"].join(5.0)
        if "daemon" in holder:
            holder["daemon"].close()
        if "session" in holder:
            holder["session"].close()


def _process_run(name: str, plan: Plan, net: NetnsPair | None, inject) -> FaultFigures:
    run = ProcessStack(plan.sc, plan.out, net)
    start, end, exited, rcs = fly(run, plan.at_s, inject, plan.bringup_s)
    fig = fault_figures(name, run.run_log, plan.sc, start, end)
    fig.extra.update(exited=exited, exit_codes=rcs)
    return fig


def fault_router_standalone(plan: Plan, down_s: float = 2.0) -> FaultFigures:
    return _process_run("router restart (standalone router)", plan, None,
                        lambda run: kill_restart(run, "router-a", down_s))


def fault_partition(plan: Plan, cut_s: float = 4.0) -> FaultFigures:
    reason = netns_unavailable()
    if reason:
        raise RuntimeError(f"partition: {reason}")

    def inject(run):
        start = time.time()
        run.net.cut()
        time.sleep(cut_s)
        run.net.heal()
        return start, time.time()
    with NetnsPair() as net:
        return _process_run(f"network partition between two hosts, {cut_s:g} s", plan, net, inject)


FAULTS = {
    "daemon-kill": fault_daemon_kill,
    "bridge-kill": fault_bridge_kill,
    "router-up": fault_router_up,
    "router-standalone": fault_router_standalone,
    "link": fault_link,
    "link-paper-law": fault_link_paper_law,
    "record-kill": fault_record_kill,
    "disk-full": fault_disk_full,
    "clock-jump": fault_clock_jump,
    "partition": fault_partition,
}


def table(rows: list[dict]) -> str:
    """The campaign's markdown table (README)."""
    out = ["| fault | vehicles lost | min separation during the fault (logged tracks; the stand-in's truth) "
           "| time to recover | samples lost in the log |",
           "|---|---:|---:|---:|---|"]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['fault']} | - | - | - | not run: {r['error']} |")
            continue
        sep = "-" if r["min_separation_m"] is None else f"{r['min_separation_m']:.2f} m"
        truth = (r.get("extra") or {}).get("true_closest")
        if truth:
            sep += f" (true, whole flight: {truth['distance_m']:.2f} m)"
        rec = "not recovered" if r["recover_s"] is None else f"{r['recover_s']:.1f} s"
        lost = "; ".join(f"{k} {v['lost']} of {v['expected']} (gap {v['max_gap_s']:.2f} s)"
                         for k, v in r["samples_lost"].items())
        out.append(f"| {r['fault']} | {r['vehicles_lost']} | {sep} | {rec} | {lost} |")
    return "\n".join(out)


def main() -> None:
    from bench.soak import commit, machine, scenario_copy

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="swarm-20")
    p.add_argument("--faults", default=",".join(FAULTS), help=f"comma-separated, from {', '.join(FAULTS)}")
    p.add_argument("--duration", type=float, default=30.0, help="scenario seconds flown per fault (default 30)")
    p.add_argument("--at", type=float, default=8.0, help="inject at this scenario time (s)")
    p.add_argument("--out", default=f"/tmp/faults/campaign-{time.strftime('%Y%m%d-%H%M%S')}")
    args = p.parse_args()
    names = [f.strip() for f in args.faults.split(",") if f.strip()]
    unknown = [n for n in names if n not in FAULTS]
    if unknown:
        p.error(f"unknown faults {unknown}; expected some of {', '.join(FAULTS)}")
    out = Path(args.out)
    result = {"bench": "fault_campaign", "commit": commit(), "machine": machine(), "scenario": args.scenario,
              "duration_s": args.duration, "inject_at_s": args.at, "faults": []}
    for name in names:
        plan = Plan(scenario_copy(args.scenario, out / name, duration_s=args.duration), out / name / "run", args.at)
        print(f"--- {name}", flush=True)
        try:
            fig = FAULTS[name](plan)
            row = {"name": name, **fig.__dict__}
        except (RuntimeError, OSError, ValueError) as exc:
            row = {"name": name, "fault": name, "error": str(exc)[:300]}
        result["faults"].append(row)
        print(json.dumps(row), flush=True)
        (out / "faults.json").write_text(json.dumps(result, indent=1))
    result["machine_after"] = machine()
    (out / "faults.json").write_text(json.dumps(result, indent=1))
    print(table(result["faults"]))
    print(f"result: {out / 'faults.json'}")


if __name__ == "__main__":
    main()
