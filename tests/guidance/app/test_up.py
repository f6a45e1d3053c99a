"""The whole stack through ``up``: real processes, real Zenoh, real UDP, all on loopback."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from guidance.app.up import BATCH_FROM, LocalStack
from guidance.contracts.scenario import load_scenario
from guidance.logs.runlog import read_run_log
from guidance.offline.analysis import series_from_log, track_min_separation
from tests.support.scenarios import flown_low
from tests.support.wait import wait_until


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"  # a zombie is gone but for its parent's wait
    except FileNotFoundError:
        return False


def _up(scenario: str, out: Path, timeout: float = 240, *extra: str) -> tuple[subprocess.CompletedProcess, dict, list[int]]:
    proc = subprocess.run([sys.executable, "-m", "guidance", "up", scenario, "--json", "--out", str(out),
                           "--no-status", *extra], capture_output=True, text=True, timeout=timeout)
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", proc.stderr)]
    summary = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return proc, summary, pids


@pytest.mark.parametrize("publish", ["keys", "batch"])
def test_up_paper_4_2a_passes_and_leaves_nothing_behind(tmp_path: Path, publish: str) -> None:
    """Per-UAV keys (the default below 100 vehicles) and batches (``--publish batch``: the daemon's
    SetpointBatch, the bridge's StateBatches) fly the same run, and its log checks exactly."""
    proc, s, pids = _up(flown_low("paper-4.2a", tmp_path).path, tmp_path / "run", 240, "--publish", publish)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert s["passed"] is True and s["failure"] is None
    assert s["min_separation_m"] > 0 and s["min_clearance_m"] > 0  # no collision, never inside the obstacle
    assert s["capture_time_s"] is not None and s["capture_time_s"] < 2.0  # an agent catches the target
    assert min(s["final_distance_m"]) < 0.2  # and at the end the closest is within r of it
    assert len(pids) == 4  # record, sitl, daemon, bridge
    assert not [p for p in pids if _alive(p)]
    # Each part's CPU over the flight, % of one core: every part worked, none beyond the machine.
    cpu = s["cpu_pct"]
    assert set(cpu) == {"up", "record", "sitl", "daemon", "bridge"}, cpu
    assert all(v > 0 for v in cpu.values()) and sum(cpu.values()) <= 100 * (os.cpu_count() or 1) + 5, cpu
    for name in ("run.mcap", "plot.png", "summary.json", "bridge.log", "daemon.log", "sitl.log"):
        assert (tmp_path / "run" / name).stat().st_size > 0, name
    # Every vehicle landed in the ordered stop.
    bridge_log = (tmp_path / "run" / "bridge.log").read_text()
    assert bridge_log.count("-> landed") == 3, bridge_log[-2000:]
    # Regression by replay: the recorded live run's setpoints recomputed from its recorded
    # inputs agree to numerical precision, every tick from the daemon's own input record.
    chk = subprocess.run([sys.executable, "-m", "guidance", "-q", "check", str(tmp_path / "run" / "run.mcap"),
                          "--json"], capture_output=True, text=True, timeout=120)
    c = json.loads(chk.stdout)
    assert chk.returncode == 0 and c["agrees"] and c["differences"] == 0, c
    assert c["max_diff_mps"] <= 1e-9 and c["ticks"] > 100 and c["exact_ticks"] == c["ticks"], c
    # What went on the wire is what was asked for: per-UAV keys or batches, not both.
    keys = {x.key.split("/")[2] for x in read_run_log(tmp_path / "run" / "run.mcap").samples}
    if publish == "batch":
        assert {"states", "setpoints"} <= keys and not keys & {"state", "setpoint"}, keys
    else:
        assert {"state", "setpoint"} <= keys and not keys & {"states", "setpoints"}, keys


def test_live_swarm_20_against_offline_simulation(tmp_path: Path) -> None:
    """20 UAVs through the live stack; minimum separation compared with simulate.

    Offline is run with the stand-in's first-order lag, the daemon's 20 Hz tick and 50 ms
    of latency (the median input age measured at the daemon is 35 to 40 ms at 20 Hz
    telemetry, plus the bridge's 20 Hz resend). Tolerance: the live minimum separation must
    be at least half the offline one and within 1.25 m (half of r = 2.5 m) of it. The live
    loop is not deterministic (unsynchronised 20 Hz telemetry per vehicle, scheduling on a
    shared 2-core machine), and a minimum over a 20-body interaction is an extreme value:
    over repeated runs here it moved between about 1.0 and 1.8 m, against 1.77 m offline
    (before swarm-20 had its lag-aware cap; with it, offline gives 2.16 m).
    """
    # The offline run (5 s of one core) computes while the live stack boots, arms and climbs.
    off = subprocess.Popen([sys.executable, "-m", "guidance", "-q", "simulate", "swarm-20", "--json", "--out", "none",
                            "--kinematics", "first_order", "--control-hz", "20", "--latency-ms", "50", "--no-progress"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        proc, live, pids = _up(flown_low("swarm-20", tmp_path).path, tmp_path / "run", timeout=300)
        off_out, off_err = off.communicate(timeout=120)
    finally:
        if off.poll() is None:
            off.kill()
            off.wait()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not [p for p in pids if _alive(p)]
    assert off.returncode == 0, off_err[-2000:]
    offline = json.loads(off_out)
    assert live["passed"] is True and offline["passed"] is True
    assert live["min_separation_m"] > 0.5  # no collision: the scenario's criterion
    # ... and by the stand-in's own positions at every physics step, which up judges too
    assert live["true_min_separation_m"] > 0.5
    assert live["criteria"]["min_separation_m"]["value"] == min(live["min_separation_m"], live["true_min_separation_m"])
    assert live["min_separation_m"] >= 0.5 * offline["min_separation_m"]
    assert abs(live["min_separation_m"] - offline["min_separation_m"]) <= 1.25
    assert min(live["final_distance_m"]) < 5.0  # the target is tracked: it flew 60 m, the front UAV is with it
    # up reports the swarm's gathering as simulate does: the mean final distance over the packing bound
    from guidance.modes import packing_bound

    bound = packing_bound(live["agents"], load_scenario("swarm-20").law.r)
    assert live["packing_ratio"] == pytest.approx(live["mean_final_distance_m"] / bound)


def test_daemon_killed_mid_flight_vehicles_hover_then_resume(tmp_path: Path) -> None:
    # Long enough that the swarm re-converges after the daemon's restart, however slowly a
    # loaded machine starts it (the world's clock runs on while the vehicles hover).
    sc = flown_low("paper-4.2a", tmp_path, duration_s=24.0)
    stack = LocalStack(sc, tmp_path / "run")
    try:
        stack.start()
        v = stack.view
        assert wait_until(lambda: v.world_running, 90, 0.1), f"never flying: {v.phases}"
        assert wait_until(lambda: v.world_st > 3.0, 20, 0.1)
        daemon = stack.parts["daemon"]
        killed_st = v.world_st
        os.kill(daemon.pid, 9)  # a crash, not a controlled stop
        daemon.wait(5)
        # The daemon's liveliness token vanishes with it: the bridges hold (hover in place)
        # at once; setpoints going stale alone would give hover after stale_s.
        assert wait_until(lambda: all(p in ("hover", "failsafe") for p in v.phases.values()), 5, 0.1), v.phases
        time.sleep(0.5)  # braking
        before = dict(v.states)
        time.sleep(1.0)
        moved = {uid: ((x - before[uid][0]) ** 2 + (y - before[uid][1]) ** 2) ** 0.5 for uid, (x, y) in v.states.items()}
        assert max(moved.values()) < 0.2, moved  # hovering, although the target flies on
        stack.restart("daemon")
        assert wait_until(lambda: len(v.phases) == 3 and all(p == "flying" for p in v.phases.values()), 20, 0.1), v.phases
        resumed_st = v.world_st
        assert resumed_st <= 16.0, f"guidance resumed at t = {resumed_st:.1f} s: too late to judge the end"
        assert wait_until(lambda: v.world_started and not v.world_running, 40, 0.1)  # the scenario runs to its end
    finally:
        stack.shutdown()
    assert not stack.crashed(), {n: p.tail() for n, p in stack.parts.items()}
    assert len(v.phase_history) == 3
    for uid, history in v.phase_history.items():
        assert "link_lost" not in history and "error" not in history, (uid, history)  # no vehicle lost
        held = [i for i, p in enumerate(history) if p in ("hover", "failsafe")]
        assert held and "flying" in history[held[0]:], (uid, history)  # held, then resumed
    s = stack.summarize()
    # Capture and the final distances: the swarm caught the target again after the restart.
    failed = [k for k, c in s["criteria"].items() if not c["passed"] and k != "min_separation_m"]
    assert not failed, s
    # Separation, judged where guidance flew. Through the hold each vehicle brakes on its own,
    # blind to its neighbours (PX4's Hold on offboard loss does the same): a crash in the middle
    # of one of paper-4.2a's decimetre encounters (two agents 0.18 m apart closing at 2.9 m/s, a
    # CI run) leaves them as close as braking does, 0.025 m there. The resume must not make
    # that worse, and before the crash the law kept the scenario's margin.
    series = series_from_log(read_run_log(stack.run_log))
    limit = sc.criteria.min_separation_m
    before = track_min_separation(series.rows(series.t <= killed_st))
    at_resume = track_min_separation(series.rows(np.abs(series.t - resumed_st) <= 0.05))
    after = track_min_separation(series.rows(series.t >= resumed_st))
    assert before.value > limit, (before, s)
    assert after.value > min(limit, at_resume.value) - 0.01, (after, at_resume, s)


def test_the_bridge_quiets_the_stand_ins_unread_streams_unless_a_ground_station_may_read_them(tmp_path: Path) -> None:
    # Nothing in up reads LOCAL_POSITION_NED or ATTITUDE: with the stand-in the bridge stops them
    # (docs/up.md); a ground station on --gcs-port, or MAVSDK (no per-stream request), keeps them.
    sc = load_scenario("paper-4.2a")
    assert "--quiet-streams" in LocalStack(sc, tmp_path / "a").parts["bridge"].argv
    assert "--quiet-streams" not in LocalStack(sc, tmp_path / "b", gcs_port=14550).parts["bridge"].argv
    assert "--quiet-streams" not in LocalStack(sc, tmp_path / "c", backend="mavsdk").parts["bridge"].argv
    assert "--quiet-streams" not in LocalStack(sc, tmp_path / "d", vehicles="external").parts["bridge"].argv


def test_up_batches_setpoints_and_states_from_100_vehicles_unless_told(tmp_path: Path) -> None:
    def flags(sc, name: str, **kw) -> tuple[bool, bool]:
        st = LocalStack(sc, tmp_path / name, **kw)
        return ("--publish" in st.parts["daemon"].argv, "--publish-states" in st.parts["bridge"].argv)

    small, big = load_scenario("paper-4.2a"), load_scenario("swarm-20", count=BATCH_FROM)
    assert flags(small, "a") == (False, False)
    assert flags(load_scenario("swarm-20", count=BATCH_FROM - 1), "b") == (False, False)
    assert flags(big, "c") == (True, True)
    assert flags(big, "d", publish="keys") == (False, False)
    assert flags(small, "e", publish="batch") == (True, True)
    daemon = LocalStack(big, tmp_path / "f").parts["daemon"].argv
    assert daemon[daemon.index("--publish") + 1] == "batch"
