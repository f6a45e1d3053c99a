"""check: the law re-run offline on recorded inputs, for simulated and live (daemon) runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from guidance import wire
from guidance.check import check_run, load_check_scenario
from guidance.daemon import GuidanceDaemon
from guidance.record import Recorder
from guidance.runlog import RunLogWriter, read_run_log
from guidance.scenario import load_scenario
from guidance.simulate import simulate, write_run_log

sys.path.insert(0, str(Path(__file__).parent))
from zenohtest import cli_argv, client, router, wait_matching  # noqa: E402


def _short(name: str, duration: float):  # noqa: ANN202
    sc = load_scenario(name)
    return msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=duration, dt_s=0.005))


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


def test_live_daemon_run_recorded_then_checked(tmp_path: Path) -> None:
    """The daemon in this process on a real router, fed live states; the recording checks clean."""
    sc = load_scenario("paper-4.2a")
    keys = wire.Keys(sc.prefix)
    out = tmp_path / "live.mcap"
    block = zenoh.CongestionControl.BLOCK
    stop = threading.Event()
    with router() as ep, client(ep) as rec_s, client(ep) as d_s, client(ep) as w_s:
        rec = Recorder(rec_s, sc.prefix, RunLogWriter(out, sc.prefix, {"source": "record", "scenario": sc.name,
                                                                         "scenario_path": sc.path,
                                                                         "scenario_toml": Path(sc.path).read_text()},
                                                      flush_s=0.5))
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
            time.sleep(0.2)
            rec.stop()
    rl = read_run_log(out)
    report = check_run(rl, load_check_scenario(rl, None))
    assert report.ticks >= 30, report.lines()
    assert report.compared >= 3 * 25, report.lines()
    assert report.differences == 0, "\n".join(report.lines())
    assert report.max_diff_mps < 1e-9
    # And it is not blind: the same recording against another gain differs at once.
    other = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, xi1=3.0))
    changed = check_run(rl, other)
    assert changed.differences > 0.5 * changed.compared  # (repelling setpoints do not depend on xi1)
