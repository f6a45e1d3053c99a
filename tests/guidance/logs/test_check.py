"""check: the law re-run offline on recorded inputs, for simulated and live (daemon) runs."""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.daemon.service import GuidanceDaemon
from guidance.logs.check import check_run, load_check_scenario
from guidance.logs.record import Recorder
from guidance.logs.runlog import RunLogWriter, read_run_log
from guidance.offline.simulate import simulate, write_run_log
from guidance.runtime.processes import cli_argv
from tests.support.router import client, router, wait_matching
from tests.support.wait import wait_until


def _short(name: str, duration: float):  # noqa: ANN202
    sc = load_scenario(name)
    return msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=duration, dt_s=0.005))


class _WatchedLog(RunLogWriter):
    """A run log that notes the setpoints and tick records it is given, to wait for a daemon's last tick."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.setpoints = 0
        self.last_record_t: float | None = None

    def write(self, key: str, payload: bytes, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().write(key, payload, *args, **kwargs)
        if "/setpoint/" in key:
            self.setpoints += 1
        elif "/inputs/" in key:
            self.last_record_t = wire.decode(payload, wire.TickInputs).t


def _all_recorded(log: _WatchedLog, daemon: GuidanceDaemon, timeout_s: float = 10.0) -> bool:
    """Wait (bounded) until the log holds every setpoint the stopped daemon published and its last tick's record."""
    last = daemon.last_result
    return wait_until(lambda: log.setpoints >= daemon.setpoints_published
                      and (last is None or last.ids.size == 0 or log.last_record_t == last.t), timeout_s, 0.01)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = _short("paper-4.2a", 4.0)  # includes the obstacle encounter and repelling
    return write_run_log(simulate(sc), sc, tmp_path_factory.mktemp("check") / "sim.mcap")


def test_simulated_run_checks_with_zero_differences(sim_log: Path) -> None:
    rl = read_run_log(sim_log)
    report = check_run(rl, load_check_scenario(rl, None))
    assert report.agrees and report.differences == 0
    assert report.ticks == 201 and report.compared == report.setpoints == 3 * 201
    assert report.max_diff_mps <= 1e-12  # identical inputs; the law is bitwise stable up to an ulp
    assert report.resolved_by_window == 0 and report.without_state == 0


def test_changed_gain_is_reported_with_count_max_and_first_time(sim_log: Path, tmp_path: Path) -> None:
    text = Path(load_scenario("paper-4.2a").path).read_text().replace("xi1 = 2.0", "xi1 = 2.5")
    (tmp_path / "changed.toml").write_text(text)
    p = subprocess.run(cli_argv("check", str(sim_log), "--scenario", str(tmp_path / "changed.toml"), "--json"),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    r = json.loads(p.stdout)
    assert not r["agrees"] and r["differences"] > 100
    assert r["first_difference_t_s"] == 0.0  # xi1 scales the tracking term from the start
    assert 0.05 < r["max_diff_mps"] < 4.0  # both speeds are within v_max = 2
    assert r["worst"]["diff_mps"] == r["max_diff_mps"]
    # The embedded scenario of the log agrees; the text report says so.
    p = subprocess.run(cli_argv("check", str(sim_log)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "agree" in p.stdout and "603 setpoints compared in 201 ticks" in p.stdout


def test_an_edited_setpoint_is_found(tmp_path: Path, sim_log: Path) -> None:
    rl = read_run_log(sim_log)
    out = tmp_path / "edited.mcap"
    with RunLogWriter(out, rl.prefix, rl.metadata, flush_s=0) as w:
        for s in rl.samples:
            payload = s.payload
            if s.key.endswith("/setpoint/2") and abs(s.log_time_s - 1.5) < 1e-9:
                sp = wire.decode(payload, wire.Setpoint)
                payload = wire.encode(msgspec.structs.replace(sp, vx=sp.vx + 1e-6))
            w.write(s.key, payload, s.log_time_s, s.publish_time_s, s.encoding)
    report = check_run(read_run_log(out), load_check_scenario(rl, None))
    assert report.differences == 1
    assert report.first_difference.id == 2 and report.first_difference_t_s == pytest.approx(1.5)
    assert report.max_diff_mps == pytest.approx(1e-6, rel=1e-6)


def test_check_cli_on_malformed_logs(tmp_path: Path, sim_log: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)
    nosp = tmp_path / "nosp.mcap"
    rl = read_run_log(sim_log)
    with RunLogWriter(nosp, rl.prefix, rl.metadata, flush_s=0) as w:
        for s in rl.samples:
            if "/setpoint/" not in s.key:
                w.write(s.key, s.payload, s.log_time_s, s.publish_time_s, s.encoding)
    cases = [(tmp_path / "missing.mcap", 2, "cannot open"), (nosp, 2, "no setpoints in this log")]
    for path, rc, msg in cases:
        p = subprocess.run(cli_argv("check", str(path)), capture_output=True, text=True, timeout=60)
        assert p.returncode == rc and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
    # Garbage after a valid magic: reported as damage, and then there is nothing to check.
    p = subprocess.run(cli_argv("check", str(garbage), "--scenario", "paper-4.2a"), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "swarm-guidance check" in p.stderr, p.stderr
    # A truncated log is checked as far as it goes.
    data = sim_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    p = subprocess.run(cli_argv("check", str(cut), "--json"), capture_output=True, text=True, timeout=60)
    if p.returncode == 0:
        r = json.loads(p.stdout)
        assert r["agrees"] and any("truncated" in x for x in r["problems"])
    else:  # the cut fell before the first complete chunk with setpoints
        assert p.returncode == 2 and "Traceback" not in p.stderr


def test_non_monotonic_log_times_are_sorted_not_fatal(tmp_path: Path, sim_log: Path) -> None:
    rl = read_run_log(sim_log)
    out = tmp_path / "shuffled.mcap"
    rng = np.random.default_rng(0)
    # Write whole steps in a shuffled order (a recorder's clock stepping back would do this).
    steps: dict[float, list] = {}
    for s in rl.samples:
        steps.setdefault(s.log_time_s, []).append(s)
    order = list(steps)
    rng.shuffle(order)
    with RunLogWriter(out, rl.prefix, rl.metadata, flush_s=0) as w:
        for t in order:
            for s in steps[t]:
                w.write(s.key, s.payload, s.log_time_s, s.publish_time_s, s.encoding)
    report = check_run(read_run_log(out), load_check_scenario(rl, None))
    assert report.agrees and report.compared == 603
    p = subprocess.run(cli_argv("summary", str(out), "--json"), capture_output=True, text=True, timeout=60)
    assert p.returncode in (0, 1) and "Traceback" not in p.stderr
    assert json.loads(p.stdout)["samples"] == 201


@pytest.mark.parametrize("mode", ["paper", "slots"])
def test_live_daemon_run_recorded_then_checked(tmp_path: Path, mode: str) -> None:
    """The daemon in this process on a real router, fed live states; the recording checks clean (any [law] mode)."""
    sc = load_scenario("paper-4.2a")
    toml = Path(sc.path).read_text()
    if mode != "paper":  # the mode as a scenario file would declare it, embedded in the log like any scenario
        toml = toml.replace("\n[law]\n", f'\n[law]\nmode = "{mode}"\n')
        sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, mode=mode))
    keys = Keys(sc.prefix)
    out = tmp_path / "live.mcap"
    block = zenoh.CongestionControl.BLOCK
    stop = threading.Event()
    with router() as ep, client(ep) as rec_s, client(ep) as d_s, client(ep) as w_s:
        writer = _WatchedLog(out, sc.prefix, {"source": "record", "scenario": sc.name, "scenario_path": sc.path,
                                              "scenario_toml": toml}, flush_s=0.5)
        rec = Recorder(rec_s, sc.prefix, writer)
        rec.start()
        daemon = GuidanceDaemon(sc, d_s, claim_timeout_s=0.2, metrics_period_s=10.0)
        daemon.start()
        tp = w_s.declare_publisher(keys.target, encoding=wire.encoding_of(wire.Target), congestion_control=block)
        op = w_s.declare_publisher(keys.obstacle("obstacle"), encoding=wire.encoding_of(wire.ObstacleState),
                                   congestion_control=block)
        sps = [w_s.declare_publisher(keys.state(i), encoding=wire.encoding_of(wire.UavState), congestion_control=block)
               for i in (1, 2, 3)]
        assert all(wait_matching(p) for p in [tp, op, *sps])
        dthread = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
        dthread.start()
        q = sc.initial_positions().copy()
        try:
            start = time.monotonic()
            for k in range(40):  # 2 s: world at 20 Hz, states at 10 Hz on every other step
                st = k * 0.05
                now = time.time()
                tp.put(wire.encode(wire.Target(t=now, st=st, x=-math.cos(st), y=math.sin(st), vx=math.sin(st), vy=math.cos(st))))
                op.put(wire.encode(wire.ObstacleState(t=now, st=st, name="obstacle", x=2.5 - 1.1 * st, y=1.3,
                                                      vx=-1.1, vy=0.0, radius=0.2)))
                if k % 2 == 0:
                    last = daemon.last_result
                    if last is not None and last.ids.size == 3:
                        q = q + 0.1 * last.setpoints  # follow the setpoints, roughly
                    for i, p in zip((1, 2, 3), sps):
                        p.put(wire.encode(wire.UavState(t=now, id=i, x=float(q[i - 1, 0]), y=float(q[i - 1, 1]), vx=0.0, vy=0.0)))
                delay = start + (k + 1) * 0.05 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            stop.set()
            dthread.join(timeout=10)
            daemon.close()
            recorded = _all_recorded(writer, daemon)
            rec.stop()
    assert recorded, "the recorder missed setpoints or the last tick's record"
    rl = read_run_log(out)
    embedded = load_check_scenario(rl, None)
    assert embedded.law.mode == mode
    report = check_run(rl, embedded)
    assert report.ticks >= 30, report.lines()
    assert report.exact_ticks > 0, report.lines()
    assert report.compared >= 3 * 25, report.lines()
    assert report.differences == 0, "\n".join(report.lines())
    assert report.max_diff_mps < 1e-9
    # And it is not blind: the same recording against another gain differs at once.
    other = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, xi1=3.0))
    changed = check_run(rl, other)
    assert changed.differences > 0.5 * changed.compared  # (repelling setpoints do not depend on xi1)


# ----------------------------------------------------------------------------- exact check from TickInputs
SKEW_S = 0.025  # the recorder's clock runs this far ahead of the daemon's (another host, a busy one)


def _fly_live(out: Path, seconds: float = 2.4) -> None:
    """A daemon in-process on a real router, a recorder whose receive times are skewed, live inputs.

    What makes receive times a poor guide here, on purpose:
    - the recorder stamps receipt SKEW_S late, more than check's ±5 ms window;
    - UAV 3 goes silent for 0.75 s: the daemon dead-reckons it past stale_s (0.5 s);
    - the obstacle goes silent for 0.8 s: dead-reckoned past obstacle_stale_s (0.5 s);
    - UAV 2 once sends a late sample, stamped 0.3 s before the one it follows.
    """
    sc = load_scenario("paper-4.2a")
    keys = Keys(sc.prefix)
    block = zenoh.CongestionControl.BLOCK
    stop = threading.Event()
    with router() as ep, client(ep) as rec_s, client(ep) as d_s, client(ep) as w_s:
        writer = _WatchedLog(out, sc.prefix, {"source": "record", "scenario": sc.name, "scenario_path": sc.path,
                                              "scenario_toml": Path(sc.path).read_text()}, flush_s=0.5)
        rec = Recorder(rec_s, sc.prefix, writer, clock=lambda: time.time() + SKEW_S, router_time=False)
        rec.start()
        daemon = GuidanceDaemon(sc, d_s, claim_timeout_s=0.2, metrics_period_s=10.0)
        daemon.start()
        tp = w_s.declare_publisher(keys.target, encoding=wire.encoding_of(wire.Target), congestion_control=block)
        op = w_s.declare_publisher(keys.obstacle("obstacle"), encoding=wire.encoding_of(wire.ObstacleState),
                                   congestion_control=block)
        sps = [w_s.declare_publisher(keys.state(i), encoding=wire.encoding_of(wire.UavState), congestion_control=block)
               for i in (1, 2, 3)]
        assert all(wait_matching(p) for p in [tp, op, *sps])
        dthread = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
        dthread.start()
        q = sc.initial_positions().copy()
        v = np.zeros_like(q)
        try:
            start = time.monotonic()
            steps = int(seconds / 0.05)
            for k in range(steps):  # world at 20 Hz, states at 10 Hz on every other step
                st = k * 0.05
                now = time.time()
                tp.put(wire.encode(wire.Target(t=now, st=st, x=-math.cos(st), y=math.sin(st), vx=math.sin(st),
                                               vy=math.cos(st))))
                if not 24 <= k < 40:  # 0.8 s of silence
                    op.put(wire.encode(wire.ObstacleState(t=now, st=st, name="obstacle", x=2.5 - 1.1 * st, y=1.3,
                                                          vx=-1.1, vy=0.0, radius=0.2)))
                if k % 2 == 0:
                    last = daemon.last_result
                    if last is not None and last.ids.size == 3 and not last.reason:
                        v = last.setpoints.copy()
                    q = q + 0.1 * v  # follow the setpoints, roughly
                    for i, p in zip((1, 2, 3), sps):
                        if i == 3 and 10 <= k < 26:  # 0.75 s of silence
                            continue
                        stamp = now - 0.3 if (i == 2 and k == 20) else now
                        p.put(wire.encode(wire.UavState(t=stamp, id=i, x=float(q[i - 1, 0]), y=float(q[i - 1, 1]),
                                                        vx=float(v[i - 1, 0]), vy=float(v[i - 1, 1]))))
                delay = start + (k + 1) * 0.05 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        finally:
            stop.set()
            dthread.join(timeout=10)
            daemon.close()
            recorded = _all_recorded(writer, daemon)
            rec.stop()
    assert recorded, "the recorder missed setpoints or the last tick's record"


@pytest.fixture(scope="module")
def skewed_live_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("check-live") / "skewed.mcap"
    _fly_live(out)
    return out


def _records(rl) -> list[wire.TickInputs]:  # noqa: ANN001
    return [wire.decode(s.payload, wire.TickInputs) for s in rl.samples if "/inputs/" in s.key]


def test_live_run_with_skewed_receive_times_checks_exactly(skewed_live_log: Path) -> None:
    rl = read_run_log(skewed_live_log)
    sc = load_check_scenario(rl, None)
    recs = _records(rl)
    # The run did what it was meant to: dead reckoning of a UAV and of the obstacle, a hold at the start.
    stale = [a for r in recs for u, a in zip(r.extrapolated, r.extrapolated_age_s) if a > sc.guidance.stale_s]
    assert stale and any(3 in r.extrapolated for r in recs), "UAV 3 was never stale"
    assert all(a >= 0.0 for r in recs for a in r.extrapolated_age_s)
    assert any(a > sc.guidance.obstacle_stale_s for r in recs for a in r.obstacle_age_s), "obstacle never stale"
    exact = check_run(rl, sc)
    assert exact.ticks >= 60 and exact.compared >= 3 * 50, exact.lines()
    assert exact.exact_ticks == exact.ticks and exact.reconstructed_ticks == 0, exact.lines()
    assert exact.inputs_not_in_log == 0 and exact.without_state == 0, exact.lines()
    assert exact.differences == 0, "\n".join(exact.lines())
    assert exact.max_diff_mps == 0.0  # the daemon's arithmetic on the daemon's inputs: bit for bit
    assert exact.resolved_by_window == 0 and not exact.problems, exact.lines()
    # The old reconstruction from receive times gets this run wrong: the test can tell them apart.
    old = check_run(rl, sc, use_records=False)
    assert old.reconstructed_ticks == old.ticks and old.exact_ticks == 0
    assert old.differences >= 5, "\n".join(old.lines())
    # The CLI says which way it went, both ways.
    p = subprocess.run(cli_argv("check", str(skewed_live_log), "--json"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    assert json.loads(p.stdout)["exact_ticks"] == exact.ticks
    p = subprocess.run(cli_argv("check", str(skewed_live_log), "--by-receive-time"), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1 and "DIFFER" in p.stdout, p.stdout + p.stderr


def _rewrite(src: Path, dst: Path, edit) -> int:  # noqa: ANN001
    """Copy a log, passing each (key, payload) through ``edit`` (None drops it); return how many it changed."""
    rl = read_run_log(src)
    changed = 0
    with RunLogWriter(dst, rl.prefix, rl.metadata, flush_s=0) as w:
        for s in rl.samples:
            payload = edit(s.key, s.payload)
            changed += payload != s.payload
            if payload is not None:
                w.write(s.key, payload, s.log_time_s, s.publish_time_s, s.encoding)
    return changed


def test_tampered_live_log_is_caught(skewed_live_log: Path, tmp_path: Path) -> None:
    rl = read_run_log(skewed_live_log)
    sc = load_check_scenario(rl, None)
    # The 40th setpoint of UAV 2 nudged by 1 um/s: exactly one difference, that size.
    seen = {"n": 0}

    def nudge_setpoint(key: str, payload: bytes) -> bytes:
        if key.endswith("/setpoint/2"):
            seen["n"] += 1
            if seen["n"] == 40:
                sp = wire.decode(payload, wire.Setpoint)
                return wire.encode(msgspec.structs.replace(sp, vx=sp.vx + 1e-6))
        return payload

    assert _rewrite(skewed_live_log, tmp_path / "sp.mcap", nudge_setpoint) == 1
    r = check_run(read_run_log(tmp_path / "sp.mcap"), sc)
    assert r.exact_ticks == r.ticks and r.differences == 1 and r.first_difference.id == 2, r.lines()
    assert r.max_diff_mps == pytest.approx(1e-6, rel=1e-6)
    # A state sample the daemon used, moved by 5 cm with its stamp kept: the ticks that used it differ.
    used = {(uid, t) for rec in _records(rl) for uid, t in zip(rec.ids(), rec.stamps())}
    moved = {"done": False}

    def move_state(key: str, payload: bytes) -> bytes:
        if "/state/" in key and not moved["done"]:
            s = wire.decode(payload, wire.UavState)
            if s.id == 1 and (1, s.t) in used and s.x > -1e6:
                moved["done"] = True
                return wire.encode(msgspec.structs.replace(s, x=s.x + 0.05))
        return payload

    assert _rewrite(skewed_live_log, tmp_path / "state.mcap", move_state) == 1
    r = check_run(read_run_log(tmp_path / "state.mcap"), sc)
    assert r.exact_ticks == r.ticks and r.differences >= 1, r.lines()
    # A used state sample missing from the log (a recorder that lost it): those ticks fall back, and say so.
    dropped = {"done": False}

    def drop_state(key: str, payload: bytes) -> bytes | None:
        if "/state/" in key and not dropped["done"]:
            s = wire.decode(payload, wire.UavState)
            if (s.id, s.t) in used:
                dropped["done"] = True
                return None
        return payload

    _rewrite(skewed_live_log, tmp_path / "lost.mcap", drop_state)
    r = check_run(read_run_log(tmp_path / "lost.mcap"), sc)
    assert r.inputs_not_in_log >= 1 and r.reconstructed_ticks == r.inputs_not_in_log, r.lines()
    assert any("lacks" in p for p in r.problems), r.problems
