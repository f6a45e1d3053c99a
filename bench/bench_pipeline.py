"""Benchmark: pipeline latency from the daemon's tick to SET_POSITION_TARGET_LOCAL_NED at the vehicle.

    python -m bench.bench_pipeline --n 10 100 --seconds 5 --publish keys batch   (from the repository root)
    python -m bench.bench_pipeline --n 1000 --seconds 5 --publish batch --bridges 2 [--quiet-streams]

For each N, real processes on loopback, each started and stopped by its own PID
(``guidance.runtime.processes``):

* a Zenoh router (``python -m guidance router``) on a free port;
* the stand-in (``python -m guidance sitl``) with N PX4-flavoured vehicles on free UDP ports,
  its world (target on a circle, one obstacle) on Zenoh, ``--hold-until-flying``, and
  ``--tlog``, which stamps every packet it *handles* with ``time.time()`` (in
  ``Transport._on_datagram``, right after its epoll loop read the datagram: the moment the
  simulated vehicle acts on it, which includes any wait in the stand-in's own busy loop);
* the bridge (``python -m guidance bridge``), one process for all N vehicles, or with
  ``--bridges K`` K processes, each given a contiguous slice of the vehicles
  (``--only-listed --vehicle ID=udpin:HOST:PORT ...``); ``--quiet-streams`` passes the
  bridge's flag of that name (the stand-in then stops LOCAL_POSITION_NED and ATTITUDE);
* the daemon: this module run as ``--daemon-child``, which is ``guidance.daemon.service.GuidanceDaemon``
  on its own client session, ticking at the scenario's 20 Hz exactly as
  ``swarm-guidance daemon`` does, publishing per-UAV ``setpoint/{id}`` keys or, with
  ``--publish batch``, one SetpointBatch per tick on ``setpoints/{shard}``, plus a record of every tick (its wall time ``t``, which
  is the setpoints' ``t``; ids; setpoints; ``TickResult.state_age_s``; the age of each
  UAV's state since the bridge stamped it). Recording starts on SIGUSR1 and is written on
  SIGTERM; it costs a few array copies per tick.

The bridges' own metrics give ``bridge rx->sent``: Zenoh receipt of a setpoint to its
``sendto``, per forwarded setpoint (the last 5 s metrics window; the worst bridge).

After every vehicle reports ``flying`` (bring-up time printed), the world's clock starts,
the bench waits ``--settle`` s, then measures for ``--seconds`` s: CPU of every process
(user + system from /proc/PID/stat, % of one core), and then offline:

* **Latency**: each arrival in the tlog (stamp, target system, vx, vy as float32) is
  matched to the tick that produced it: among that vehicle's ticks just before the arrival
  (the last 10), the one whose setpoint, rotated from the swarm plane to the vehicle's home
  plane as the bridge does (``guidance.contracts.frames.NedRotation``) and rounded to float32, equals
  the arrival's vx, vy (within 1e-6 m/s: exact up to the float32 rounding). Past 255
  vehicles system ids repeat, so every vehicle with that system id is a candidate; an
  arrival that two vehicles match is ambiguous and left out (counted). When consecutive
  ticks gave one vehicle the identical value (a tick with no new input), the arrival is
  given to the latest of them (the bridge forwards each fresh setpoint once; counted). A (vehicle, tick) pair's latency is its first matching arrival minus the
  tick's ``t``; later arrivals of the same value are the tick's resends. Pairs with no
  arrival are counted as not delivered (a newer setpoint replaced it first).
* **Input age at tick**: ``state_age_s`` (age of each guided UAV's newest state on the
  daemon's clock at receipt, what the daemon judges staleness by), and the age since the
  bridge stamped that state (``t`` of the UavState, set when the bridge handled the
  GLOBAL_POSITION_INT), both against the telemetry period.

With ``--secure`` each N (and each ``--publish``) is run twice in one invocation, over plain
``tcp/`` and over the secure profile (docs/security.md: ``tls/`` with mutual TLS, user/password
and the router's default-deny access control, each part its own certificate from
``guidance.runtime.security.profile.write_profile``), and the table's ``transport`` column tells
them apart: the latency cost of TLS is the difference of the two rows.

    python -m bench.bench_pipeline --n 10 100 --seconds 5 --secure

With ``--floor`` each N first runs ``bench.bench_floor`` (the same N keys through a router to a
relay that sends each payload on as one datagram, with no guidance work at all), and each
latency is also given as a ratio to that floor, measured minutes apart on the same machine.

    python -m bench.bench_pipeline --n 100 --publish keys batch --seconds 5 --floor

Goals for comparison (issue 5, not asserted): at N = 100 latency median <= 2 ms and
p99 <= 10 ms; input age <= one telemetry period + 2 ms. Not a test: the figures depend on
the machine and on whatever else runs on it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.proc import cpu_seconds
from bench.provenance import load_average, provenance
from guidance.runtime.processes import ChildProcess, cli_argv
from sitl.cli import READY_PREFIX
from sitl.config import sysid_for

ROOT = Path(__file__).resolve().parent.parent

SCENARIO = """
[scenario]
name = "bench-pipeline-{n}"
description = "pipeline benchmark: {n} UAVs on a grid track a target on a circle"
[run]
duration_s = 600.0
[swarm]
count = {n}
altitude_m = 20.0
altitude_step_m = 0.0
placement = {{ kind = "grid", spacing_m = 6.0, origin = [{o}, {o}] }}
[target]
kind = "circle"
center = [0.0, 0.0]
radius_m = 40.0
speed_mps = 3.0
[[obstacles]]
name = "crossing"
radius_m = 4.0
motion = {{ kind = "linear", start = [60.0, 25.0], velocity = [-2.0, 0.0] }}
[law]
xi1 = 0.5
xi2 = 40.0
rho0 = 4.0
q_d = 4.0
r = 2.5
v_max = 6.0
rho_min = 0.01
[rates]
guidance_hz = 20.0
telemetry_hz = 10.0
setpoint_hz = 20.0
[vehicles]
port_base = {port_base}
autopilot = "px4"
[bridge]
end_action = "hold"
connect_timeout_s = 300.0
position_timeout_s = 300.0
takeoff_timeout_s = 300.0
"""


def port_block(n: int, host: str = "127.0.0.1") -> int:
    """n consecutive free UDP ports outside the kernel's ephemeral range.

    The stand-in binds one ephemeral port per vehicle before the bridge opens its udpin
    ports; a block inside the ephemeral range can be taken from under the bridge (seen at
    N = 100: one vehicle never connected). ``guidance.runtime.ports.free_udp_base`` avoids it.
    """
    from guidance.runtime.ports import free_udp_base

    return free_udp_base(n, host)


# ----------------------------------------------------------------------------- the daemon child
def daemon_child(argv: list[str]) -> int:
    """``--daemon-child SCENARIO ENDPOINT OUT.npz PUBLISH [ZENOH_CONFIG]``: the real daemon, recording its ticks."""
    import zenoh

    from guidance.contracts.scenario import load_scenario
    from guidance.daemon.service import GuidanceDaemon
    from guidance.runtime.zenoh_session import build_config

    path, endpoint, out, publish, *config = argv
    scenario = load_scenario(path)
    stop = threading.Event()
    recording = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: recording.set())
    rec: list[tuple] = []

    class RecordingDaemon(GuidanceDaemon):
        _slot_ids: np.ndarray | None = None
        _slots: np.ndarray | None = None

        def tick_once(self, now=None, t=None):  # noqa: ANN001, ANN201
            r = super().tick_once(now, t)
            if recording.is_set() and r.ids.shape[0]:
                st = self.inputs.states
                if self._slot_ids is None or not np.array_equal(self._slot_ids, r.ids):
                    self._slot_ids = r.ids.copy()
                    self._slots = np.fromiter((st.slot[i] for i in r.ids.tolist()), dtype=np.int64, count=r.ids.shape[0])
                bridge_age = r.t - st.t[self._slots]  # tick wall time - the bridge's stamp of the state
                rec.append((r.t, time.time(), r.ids.astype(np.int32), r.setpoints.copy(), r.state_age_s.astype(np.float32),
                            bridge_age.astype(np.float32), r.input_age_s.astype(np.float32)))
            return r

    with zenoh.open(build_config("client", [endpoint], [], config[0] if config else None)) as session:
        d = RecordingDaemon(scenario, session, metrics_period_s=1.0, publish=publish)
        d.start()
        try:
            d.run(stop)
        finally:
            d.close()
    counts = np.array([len(x[2]) for x in rec], dtype=np.int64)
    cat = (lambda k, dt: np.concatenate([x[k] for x in rec]).astype(dt)) if rec else (lambda k, dt: np.zeros(0, dt))
    np.savez(out + ".tmp.npz", t=np.array([x[0] for x in rec]), t_done=np.array([x[1] for x in rec]), counts=counts,
             ids=cat(2, np.int32), sp=np.concatenate([x[3] for x in rec]) if rec else np.zeros((0, 2)),
             state_age=cat(4, np.float32), bridge_age=cat(5, np.float32), input_age=cat(6, np.float32),
             overruns=d.overruns, ticks=d.ticks, missed=d.missed_ticks)
    os.replace(out + ".tmp.npz", out)
    return 0


# ----------------------------------------------------------------------------- the tlog
_SPT = struct.Struct("<I11fHBBB")  # SET_POSITION_TARGET_LOCAL_NED payload, 53 bytes


def read_setpoints(path: str, t_lo: float, t_hi: float) -> np.ndarray:
    """(stamp s, target_system, vx, vy) of every SET_POSITION_TARGET_LOCAL_NED logged in [t_lo, t_hi]."""
    data = Path(path).read_bytes()
    lo, hi = int(t_lo * 1e6), int(t_hi * 1e6)
    out = []
    pos, end = 0, len(data) - 10
    frm = int.from_bytes
    while pos < end:
        stamp = frm(data[pos:pos + 8], "big")
        p = pos + 8
        magic = data[p]
        if magic == 0xFD:
            plen = data[p + 1]
            total = 12 + plen + (13 if data[p + 2] & 1 else 0)
            if data[p + 7] == 84 and data[p + 8] == 0 and data[p + 9] == 0 and lo <= stamp <= hi:
                payload = data[p + 10:p + 10 + plen].ljust(53, b"\0")
                f = _SPT.unpack(payload)
                out.append((stamp * 1e-6, f[13], f[4], f[5]))
        elif magic == 0xFE:
            plen = data[p + 1]
            total = 8 + plen
        else:
            raise ValueError(f"{path}: no MAVLink packet at offset {p}")
        pos = p + total
    return np.array(out, dtype=np.float64).reshape(-1, 4)


# ----------------------------------------------------------------------------- matching
def match(rec: dict, arrivals: np.ndarray, rot: np.ndarray, sysids: np.ndarray, id_base: int,
          t_lo: float, t_hi: float, window: int = 10, tol: float = 1e-6) -> dict:
    """Match each arrival to the tick that produced it; latencies of first arrivals per (vehicle, tick)."""
    counts = rec["counts"]
    tick_of = np.repeat(np.arange(counts.shape[0]), counts)
    t_flat = rec["t"][tick_of]
    ids = rec["ids"].astype(np.int64)
    idx = ids - id_base
    sp = rec["sp"]
    # expected vehicle-frame velocity, rounded as MAVLink carries it
    m = rot[idx]  # (F, 2, 2)
    exp = np.einsum("fij,fj->fi", m, sp).astype(np.float32).astype(np.float64)
    order = np.lexsort((t_flat, idx))
    idx_s, t_s, exp_s = idx[order], t_flat[order], exp[order]
    n_veh = rot.shape[0]
    starts = np.searchsorted(idx_s, np.arange(n_veh + 1))
    a_t, a_sys, a_v = arrivals[:, 0], arrivals[:, 1].astype(np.int64), arrivals[:, 2:4]
    tol_v = tol + 1e-6 * np.abs(a_v).max(axis=1)
    n_match = np.zeros(a_t.shape[0], dtype=np.int64)  # (vehicle, tick) candidates that match each arrival
    best_row = np.full(a_t.shape[0], -1, dtype=np.int64)
    repeats = np.zeros(a_t.shape[0], dtype=np.int64)
    for v in range(n_veh):
        s0, s1 = starts[v], starts[v + 1]
        if s1 == s0:
            continue
        sel = np.nonzero(a_sys == sysids[v])[0]
        if sel.shape[0] == 0:
            continue
        j = np.searchsorted(t_s[s0:s1], a_t[sel], side="right")  # this vehicle's ticks at or before the arrival
        cand = j[:, None] - 1 - np.arange(window)[None, :]  # the latest first
        ok = cand >= 0
        cand_c = np.clip(cand, 0, None)
        err = np.abs(exp_s[s0:s1][cand_c] - a_v[sel][:, None, :]).max(axis=2)
        hit = ok & (err <= tol_v[sel][:, None])
        has = hit.any(axis=1)
        n_match[sel] += has  # vehicles that match (one counts once, however many of its ticks repeat the value)
        repeats[sel] += np.maximum(hit.sum(axis=1) - 1, 0)
        k = np.argmax(hit, axis=1)  # the latest of its matching ticks
        best_row[sel[has]] = s0 + cand_c[np.nonzero(has)[0], k[has]]
    matched = n_match >= 1
    ambiguous = n_match > 1  # two vehicles (same system id past 255) carry the same value: left out
    good = n_match == 1
    rows = best_row[good]
    at = a_t[good]
    # first arrival per (vehicle, tick) row
    o = np.lexsort((at, rows))
    rows_o, at_o = rows[o], at[o]
    first = np.ones(rows_o.shape[0], dtype=bool)
    first[1:] = rows_o[1:] != rows_o[:-1]
    lat = at_o[first] - t_s[rows_o[first]]
    done_s = rec["t_done"][tick_of][order]
    lat_done = at_o[first] - done_s[rows_o[first]]
    in_win = (t_s[rows_o[first]] >= t_lo) & (t_s[rows_o[first]] <= t_hi)
    ticks_in_win = int(((t_s >= t_lo) & (t_s <= t_hi)).sum())
    delivered_rows = set(rows_o[first][in_win].tolist())
    return {
        "latency_s": lat[in_win],
        "latency_after_publish_s": lat_done[in_win],
        "pairs_in_window": ticks_in_win,
        "delivered": len(delivered_rows),
        "arrivals": int(a_t.shape[0]),
        "matched_first": int(first.sum()),
        "resends": int((~first).sum()),
        "ambiguous_arrivals": int(ambiguous.sum()),
        "arrivals_value_repeated_by_ticks": int((good & (repeats > 0)).sum()),
        "unmatched_arrivals": int((~matched).sum()),
        "arrivals_in_window": int(((a_t >= t_lo) & (a_t <= t_hi)).sum()),
        "unmatched_in_window": int((~matched & (a_t >= t_lo) & (a_t <= t_hi)).sum()),
    }


# ----------------------------------------------------------------------------- one run
def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def bridge_slices(n: int, bridges: int) -> list[range]:
    """Contiguous slices of the swarm's indices, one per bridge process, sizes differing by at most one."""
    k = max(1, min(bridges, n))
    cuts = [round(i * n / k) for i in range(k + 1)]
    return [range(cuts[i], cuts[i + 1]) for i in range(k)]


def run_one(n: int, seconds: float, settle: float, bringup_timeout: float, work: Path, publish: str = "keys",
            bridges: int = 1, quiet_streams: bool = False, secure: bool = False, batch_states: bool = False) -> dict:
    import zenoh

    from guidance.contracts import wire
    from guidance.contracts.frames import GeoOrigin, NedRotation, swarm_to_geodetic
    from guidance.contracts.keys import Keys
    from guidance.contracts.scenario import load_scenario
    from guidance.runtime.zenoh_session import build_config, free_tcp_port

    work.mkdir(parents=True, exist_ok=True)
    port_base = port_block(n)
    side = int(np.ceil(np.sqrt(n)))
    path = work / f"bench-pipeline-{n}.toml"
    path.write_text(SCENARIO.format(n=n, port_base=port_base, o=-3.0 * (side - 1)))
    sc = load_scenario(path)
    ids = sc.uav_ids()
    id_base = sc.swarm.id_base
    keys = Keys(sc.prefix)
    ep = f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_tcp_port()}"
    certs = work / "certs"
    if secure:  # every part its own identity, the router's default-deny access control (docs/security.md)
        from guidance.runtime.security.profile import write_profile

        write_profile(certs, ["daemon", "bridge", "world", "view"], prefixes=[sc.prefix])

    def identity(part: str) -> list[str]:
        return ["--zenoh-config", str(certs / f"{part}.json5")] if secure else []

    tlog = str(work / f"sitl-{n}.tlog")
    rec_path = str(work / f"daemon-{n}.npz")
    procs: list[ChildProcess] = []

    def start(name: str, argv: list[str]) -> ChildProcess:
        p = ChildProcess(argv, work / f"{name}-{n}.log", name=name, cwd=ROOT).start()
        procs.append(p)
        return p

    phases: dict[int, str] = {}
    metrics: dict[str, dict] = {}
    result: dict = {"n": n, "transport": "mtls" if secure else "tcp", "publish": publish, "bridges": len(bridge_slices(n, bridges)), "quiet_streams": quiet_streams,
                    "batch_states": batch_states}

    def on_status(s) -> None:  # noqa: ANN001
        st = wire.decode(s.payload.to_bytes(), wire.VehicleStatus)
        phases[st.id] = st.phase

    def on_metrics(s) -> None:  # noqa: ANN001
        m = wire.decode(s.payload.to_bytes(), wire.Metrics)
        metrics[m.part if m.part != "bridge" else "bridge/" + str(s.key_expr).rsplit("/", 1)[-1]] = m.values

    session = None
    subs = []
    try:
        start("router", cli_argv("router", "--listen", ep, *(["--certs", str(certs)] if secure else [])
                                 )).wait_ready("router listening", 60)
        session = zenoh.open(build_config("client", [ep], [], certs / "view.json5" if secure else None))
        subs = [session.declare_subscriber(keys.status("*"), on_status),
                session.declare_subscriber(keys.metrics("*", "*"), on_metrics)]
        zargs = ["--mode", "client", "--connect", ep]
        sitl = start("sitl", cli_argv("sitl", str(path), "--port-base", str(port_base), "--tlog", tlog,
                                      "--hold-until-flying", "--summary-every", "5", *identity("world"), *zargs))
        sitl.wait_ready(READY_PREFIX, 120)
        daemon = start("daemon", [sys.executable, "-m", "bench.bench_pipeline", "--daemon-child", str(path), ep, rec_path,
                                  publish, *([str(certs / "daemon.json5")] if secure else [])])
        t_bridge = time.monotonic()
        bridge_procs = []
        slices = bridge_slices(n, bridges)
        for b, sl in enumerate(slices):
            if len(slices) == 1:
                cmd = cli_argv("bridge", str(path))
            else:  # a slice of the fleet: its vehicles on their default URLs (udpin, port_base + index)
                cmd = cli_argv("bridge", str(path), "--only-listed")
                for i in sl:
                    cmd += ["--vehicle", f"{ids[i]}=udpin:{sc.vehicles.host}:{port_base + i}"]
            if quiet_streams:
                cmd.append("--quiet-streams")
            if batch_states:
                cmd += ["--publish-states", "batch"]
            bridge_procs.append(start("bridge" if len(slices) == 1 else f"bridge{b}", cmd + identity("bridge") + zargs))
        end = t_bridge + bringup_timeout
        last_print = 0.0
        while time.monotonic() < end:
            flying = sum(1 for u in ids if phases.get(u) == "flying")
            if flying == n:
                break
            for p in procs:
                if not p.alive():
                    raise RuntimeError(f"{p.name} exited:\n" + p.log_text()[-3000:])
            if time.monotonic() - last_print > 10:
                last_print = time.monotonic()
                counts: dict[str, int] = {}
                for u in ids:
                    counts[phases.get(u, "?")] = counts.get(phases.get(u, "?"), 0) + 1
                print(f"  N={n}: {time.monotonic() - t_bridge:5.1f} s after the bridge started: {counts}", flush=True)
            time.sleep(0.1)
        else:
            raise RuntimeError(f"N={n}: not all flying after {bringup_timeout} s: "
                               f"{sum(1 for u in ids if phases.get(u) == 'flying')} of {n}")
        result["bringup_s"] = round(time.monotonic() - t_bridge, 1)
        print(f"  N={n}: all {n} flying {result['bringup_s']} s after the bridge started", flush=True)
        time.sleep(settle)
        daemon.send_signal(signal.SIGUSR1)  # the daemon starts recording its ticks
        time.sleep(0.5)
        cpu0 = {p.name: cpu_seconds(p.pid) for p in procs}
        me0 = time.process_time()
        w0, m0 = time.time(), time.monotonic()
        time.sleep(seconds)
        w1, m1 = time.time(), time.monotonic()
        cpu1 = {p.name: cpu_seconds(p.pid) for p in procs}
        me1 = time.process_time()
        dt = m1 - m0
        result["cpu_pct"] = {k: round(100 * (cpu1[k] - cpu0[k]) / dt, 1) for k in cpu0}
        result["cpu_pct"]["bridges"] = round(sum(v for k, v in result["cpu_pct"].items() if k.startswith("bridge")), 1)
        result["cpu_pct"]["bench"] = round(100 * (me1 - me0) / dt, 1)
        result["not_flying_at_end"] = sum(1 for u in ids if phases.get(u) != "flying")
        result["bridge_metrics"] = {name: {k: m.get(k) for k in (
            "vehicles", "cpu_pct", "setpoint_hz_per_vehicle", "overruns", "tick_ms_max", "setpoints_forwarded", "setpoints_resent",
            "forward_delay_ms_p50", "forward_delay_ms_p99", "forward_delay_ms_max")}
            for name, m in sorted(metrics.items()) if name.startswith("bridge/")}
        result["daemon_metrics"] = {k: metrics.get("guidance", {}).get(k) for k in (
            "tick_p50_s", "tick_p99_s", "overruns", "missed_ticks", "uavs_live", "uavs_stale")}
        daemon.stop(30)
        if not Path(rec_path).exists():
            raise RuntimeError("the daemon wrote no record:\n" + daemon.log_text()[-3000:])
        for bp in bridge_procs:
            bp.stop(60)
        sitl_summary = [ln for ln in sitl.log_text().splitlines() if ln.startswith("sitl: ")]
        sitl.stop(30)
        result["sitl_summary"] = sitl_summary[-1] if sitl_summary else ""
    finally:
        for s in subs:
            s.undeclare()
        if session is not None:
            session.close()
        for p in reversed(procs):
            p.stop(10)

    # --- offline analysis
    rec = dict(np.load(rec_path))
    arrivals = read_setpoints(tlog, w0 - 1.0, w1 + 1.0)
    origin = GeoOrigin.from_scenario(sc)
    homes = sc.initial_positions()
    geo = np.asarray(swarm_to_geodetic(homes[:, 0], homes[:, 1], np.zeros(n), origin)).reshape(n, 3)
    lat, lon = geo[:, 0], geo[:, 1]
    rot = np.empty((n, 2, 2))
    for i in range(n):
        r = NedRotation(origin, float(lat[i]), float(lon[i]))
        rot[i] = r.m[0:2, 0:2]
    sysids = np.array([sysid_for(sc.vehicles.sysid_base, i) for i in range(n)])
    mres = match(rec, arrivals, rot, sysids, id_base, w0, w1 - 0.3)
    lat_ms = mres.pop("latency_s") * 1e3
    lat_done_ms = mres.pop("latency_after_publish_s") * 1e3
    win = (rec["t"] >= w0) & (rec["t"] <= w1)
    in_flat = np.repeat(win, rec["counts"])
    sa = rec["state_age"][in_flat].astype(np.float64) * 1e3
    ba = rec["bridge_age"][in_flat].astype(np.float64) * 1e3
    in_win_arr = (arrivals[:, 0] >= w0) & (arrivals[:, 0] <= w1)
    result.update({
        "latency_ms": {"median": pct(lat_ms, 50), "p99": pct(lat_ms, 99), "max": float(lat_ms.max()) if lat_ms.size else None,
                       "samples": int(lat_ms.size)},
        "latency_after_tick_end_ms": {"median": pct(lat_done_ms, 50), "p99": pct(lat_done_ms, 99)},
        "daemon_tick_ms": {"median": pct((rec["t_done"] - rec["t"])[win] * 1e3, 50),
                           "p99": pct((rec["t_done"] - rec["t"])[win] * 1e3, 99)},
        "match": mres,
        "delivered_pct": round(100.0 * mres["delivered"] / max(mres["pairs_in_window"], 1), 2),
        "state_age_ms": {"median": pct(sa, 50), "p99": pct(sa, 99), "max": float(sa.max()) if sa.size else None},
        "bridge_age_ms": {"median": pct(ba, 50), "p99": pct(ba, 99), "max": float(ba.max()) if ba.size else None},
        "telemetry_period_ms": 1000.0 / sc.rates.telemetry_hz,
        "setpoint_hz_at_vehicle": round(float(in_win_arr.sum()) / (w1 - w0) / n, 2),
        "daemon_ticks_in_window": int(win.sum()),
        "daemon_overruns_total": int(rec["overruns"]),
        "window_s": round(w1 - w0, 2),
    })
    return result


def table(results: list[dict]) -> str:
    head = ("N", "transport", "setpoints", "bridges", "quiet", "bring-up s", "latency med ms", "p99 ms", "from tick end med/p99 ms", "daemon tick med/p99 ms", "delivered %", "state age med/p99 ms (daemon rx)",
            "since bridge med/p99 ms", "telem period ms", "sp Hz at vehicle",
            "CPU % router/sitl/bridge(s)/daemon", "bridge rx->sent med/p99 ms")
    rows = [head]
    for r in results:
        c = r["cpu_pct"]
        bm = list(r.get("bridge_metrics", {}).values())
        p50 = [m["forward_delay_ms_p50"] for m in bm if m.get("forward_delay_ms_p50") is not None]
        p99 = [m["forward_delay_ms_p99"] for m in bm if m.get("forward_delay_ms_p99") is not None]
        fwd = f"{max(p50):.2f} / {max(p99):.2f}" if p50 and p99 else "-"
        rows.append((str(r["n"]), r.get("transport", "tcp"), r.get("publish", "keys"), str(r.get("bridges", 1)),
                     "yes" if r.get("quiet_streams") else "no", f"{r['bringup_s']:.1f}", f"{r['latency_ms']['median']:.2f}", f"{r['latency_ms']['p99']:.2f}",
                     f"{r['latency_after_tick_end_ms']['median']:.2f} / {r['latency_after_tick_end_ms']['p99']:.2f}",
                     f"{r['daemon_tick_ms']['median']:.2f} / {r['daemon_tick_ms']['p99']:.2f}",
                     f"{r['delivered_pct']:.1f}", f"{r['state_age_ms']['median']:.1f} / {r['state_age_ms']['p99']:.1f}",
                     f"{r['bridge_age_ms']['median']:.1f} / {r['bridge_age_ms']['p99']:.1f}",
                     f"{r['telemetry_period_ms']:.0f}", f"{r['setpoint_hz_at_vehicle']:.1f}",
                     f"{c['router']:.0f} / {c['sitl']:.0f} / {c['bridges']:.0f} / {c['daemon']:.0f}",
                     fwd))
    w = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = [" | ".join(x.ljust(w[i]) for i, x in enumerate(row)) for row in rows]
    lines.insert(1, "-+-".join("-" * x for x in w))
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--daemon-child":
        return daemon_child(sys.argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[10, 100, 1000], help="swarm sizes (default 10 100 1000)")
    ap.add_argument("--seconds", type=float, default=5.0, help="measured steady state per N (default 5 s)")
    ap.add_argument("--settle", type=float, default=2.0, help="wait after all flying before measuring (default 2 s)")
    ap.add_argument("--bringup-timeout", type=float, default=300.0, help="give up if not all flying by then (s)")
    ap.add_argument("--publish", choices=["keys", "batch"], nargs="+", default=["keys"],
                    help="the daemon's setpoints: per-UAV keys (setpoint/{id}) and/or one SetpointBatch per tick "
                         "(setpoints/{shard}); each value is a run per N (default keys)")
    ap.add_argument("--bridges", type=int, default=1, metavar="K",
                    help="bridge processes, each with a contiguous slice of the vehicles (--only-listed --vehicle ID=URL); "
                         "default 1")
    ap.add_argument("--quiet-streams", action="store_true",
                    help="bridges ask the stand-in to stop LOCAL_POSITION_NED and ATTITUDE (never read by the bridge)")
    ap.add_argument("--batch-states", action="store_true",
                    help="bridges publish their states as StateBatches (bridge --publish-states batch), not per UAV")
    ap.add_argument("--secure", action="store_true",
                    help="run each case twice, over tcp/ and over the secure profile (mutual TLS, user/password, "
                         "access control), to measure the cost of TLS")
    ap.add_argument("--json", metavar="FILE", help="where to write the results as JSON, with the commit and the machine "
                                                   "(default bench-pipeline-UTCSTAMP.json in the current directory)")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, tlogs, records)")
    ap.add_argument("--floor", action="store_true",
                    help="first measure, per N, the floor under it (bench.bench_floor: the same keys through the "
                         "router with no guidance work) and report the latency as a ratio to it")
    args = ap.parse_args()
    about = provenance()  # before the run: the commit measured
    work = Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    results = []
    floors: dict[int, dict] = {}
    try:
        for n in args.n:
            if args.floor:
                from bench.bench_floor import run as run_floor

                floors[n] = run_floor(n, 100, 20.0, False, work / f"{n}-floor")
                print(f"N={n} floor (bench.bench_floor, no guidance work): latency median "
                      f"{floors[n]['latency_ms']['median']:.2f} ms, p99 {floors[n]['latency_ms']['p99']:.2f} ms", flush=True)
            for publish in args.publish:
                for secure in (False, True) if args.secure else (False,):
                    name = f"{n}-{publish}" + ("-mtls" if secure else "")
                    print(f"N={n}, setpoints as {publish}, {'mtls' if secure else 'tcp'}: starting router, stand-in, "
                          f"daemon, bridge (work dir {work})", flush=True)
                    load0 = load_average()
                    r = run_one(n, args.seconds, args.settle, args.bringup_timeout, work / name, publish, args.bridges,
                                args.quiet_streams, secure, args.batch_states)
                    r["load_average"] = {"before": load0, "after": load_average()}
                    if n in floors:
                        fl = floors[n]["latency_ms"]
                        r["floor_latency_ms"] = fl
                        r["latency_over_floor"] = {q: r["latency_ms"][q] / fl[q] for q in ("median", "p99")}
                    results.append(r)
                    print(json.dumps(r, indent=None, default=float), flush=True)
                    for f in (work / name).glob("*.tlog"):
                        if not args.keep:
                            f.unlink()
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")
    print()
    print(table(results))
    for r in results:
        if "floor_latency_ms" in r:
            fl, x = r["floor_latency_ms"], r["latency_over_floor"]
            print(f"N={r['n']} {r['publish']} {r['transport']}: latency {r['latency_ms']['median']:.2f} / "
                  f"{r['latency_ms']['p99']:.2f} ms median / p99 = {x['median']:.2f}x / {x['p99']:.2f}x the floor "
                  f"({fl['median']:.2f} / {fl['p99']:.2f} ms)")
    print("goals (issue 5, not asserted): N=100 latency median <= 2 ms, p99 <= 10 ms; "
          "input age <= telemetry period + 2 ms")
    out = Path(args.json or f"bench-pipeline-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.json")
    out.write_text(json.dumps({"bench": "bench_pipeline", **about, "results": results}, indent=2, default=float))
    print(f"results: {out} (commit {about['commit']}{' + uncommitted changes' if about['dirty'] else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
