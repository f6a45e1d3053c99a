"""Offline simulation: the paper's outcomes, the scale scenarios, the CLI and its run log."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from guidance.contracts.scenario import load_scenario
from guidance.law import evaluate
from guidance.logs.runlog import read_run_log
from guidance.offline.analysis import series_from_log, series_from_sim, summarize
from guidance.offline.simulate import BATCH_ABOVE, simulate, step_kinematics, write_run_log

SUMMARY_KEYS = {"min_separation_m", "min_clearance_m", "final_distance_m", "capture_time_s", "passed"}


@pytest.fixture(scope="module")
def paper_runs() -> dict:
    return {name: simulate(load_scenario(name)) for name in ("paper-4.1", "paper-4.2a", "paper-4.2b")}


def test_paper_no_collisions(paper_runs: dict) -> None:
    for name, run in paper_runs.items():
        assert run.min_separation_m > 0.15, name  # never at zero distance; in fact near r
        if run.obstacles.shape[1]:
            assert run.min_clearance_m > 0.0, name  # never inside an obstacle


def test_paper_4_1_one_agent_catches_the_target_others_close(paper_runs: dict) -> None:
    run = paper_runs["paper-4.1"]
    final = np.hypot(*(run.positions[-1] - run.target[-1, :2]).T)
    order = np.argsort(final)
    assert final[order[0]] < 0.01  # one agent ends at the target
    assert np.all(final[order[1:]] < 0.3)  # the other two follow close by (near r = 0.2)
    assert np.all(final[order[1:]] > 0.15)  # ...kept out by the behaviour rule
    assert order[0] == 1  # the paper: "the 2nd agent catches up with the target"


def test_paper_4_2a_obstacle_passes_within_influence_without_contact(paper_runs: dict) -> None:
    run = paper_runs["paper-4.2a"]
    assert 0.0 < run.min_clearance_m < 0.3  # inside rho0, never touching


def test_paper_4_2b_obstacle_stays_far(paper_runs: dict) -> None:
    assert paper_runs["paper-4.2b"].min_clearance_m > 0.3


def test_logged_setpoints_are_the_law_at_the_logged_state(paper_runs: dict) -> None:
    run = paper_runs["paper-4.2a"]
    sc = load_scenario("paper-4.2a")
    for k in (0, 37, len(run.t) - 1):
        res = evaluate(run.positions[k], run.target[k, :2], run.target[k, 2:], run.obstacles[k], sc.law_params)
        np.testing.assert_allclose(run.setpoints[k], res.setpoints, atol=1e-12)


def test_deterministic() -> None:
    sc = load_scenario("crossing")
    a, b = simulate(sc), simulate(sc)
    np.testing.assert_array_equal(a.positions, b.positions)


def test_crossing_obstacle_really_crosses_and_is_avoided() -> None:
    sc = load_scenario("crossing")
    run = simulate(sc)
    assert 0.0 < run.min_clearance_m < sc.law.rho0  # it came within the influence band
    s = summarize(series_from_sim(run), sc.criteria, sc.run.capture_radius_m,
                  exact={"min_separation_m": run.min_separation_m, "min_clearance_m": run.min_clearance_m})
    assert s["passed"] is True


@pytest.mark.parametrize(("name", "n"), [("swarm-50", 50), ("swarm-200", 200)])
def test_scale_scenarios_complete_with_checked_summary(name: str, n: int, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "simulate", name, "--json", "--no-progress",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert SUMMARY_KEYS <= set(s)
    assert len(s["final_distance_m"]) == n and all(d >= 0 for d in s["final_distance_m"])
    assert s["min_separation_m"] > 0.5  # no collision at drone scale
    assert s["min_clearance_m"] > 0.0
    assert s["capture_time_s"] is not None and s["capture_time_s"] < 10.0
    assert s["passed"] is True
    runlog = read_run_log(out)
    assert not runlog.truncated and runlog.metadata["source"] == "simulate"
    per_sample = 2 * n if n <= BATCH_ABOVE else 2  # state + setpoint per UAV, or one batch of each
    assert len(runlog.samples) == s["samples"] * (1 + 2 + per_sample)  # + the target and 2 obstacles
    series = series_from_log(runlog)
    assert series.positions.shape == (s["samples"], n, 2) and np.isfinite(series.positions).all()


def test_first_order_kinematics_respects_limits() -> None:
    k = load_scenario("swarm-50").kinematics
    k = msgspec.structs.replace(k, model="first_order", tau_s=0.5, accel_max_mps2=2.0, speed_max_mps=3.0)
    v = np.zeros((2, 2))
    u = np.array([[10.0, 0.0], [0.1, 0.0]])
    dt = 0.01
    v1 = step_kinematics(v, u, dt, k)
    assert np.hypot(*v1[0]) == pytest.approx(2.0 * dt)  # acceleration-limited
    np.testing.assert_allclose(v1[1], [0.1 * dt / 0.5, 0.0])  # first-order response
    for _ in range(2000):
        v = step_kinematics(v, u, dt, k)
    assert np.hypot(*v[0]) == pytest.approx(3.0)  # speed-limited
    np.testing.assert_allclose(v[1], [0.1, 0.0], atol=1e-9)


def test_json_summary_keys_and_exit_codes(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "simulate", "paper-4.1", "--json", "--out",
                           "none"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    s = json.loads(proc.stdout)
    assert SUMMARY_KEYS <= set(s)
    assert s["min_clearance_m"] is None  # no obstacles
    assert len(s["final_distance_m"]) == 3 and s["passed"] is True
    # A scenario without criteria reports passed = null; one whose criteria fail exits 1.
    text = load_scenario("paper-4.1").path
    src = Path(text).read_text()
    no_criteria = tmp_path / "nocrit.toml"
    no_criteria.write_text(src.split("[criteria]")[0].replace("duration_s = 8.0", "duration_s = 0.5"))
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "simulate", str(no_criteria), "--json",
                           "--out", "none"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and json.loads(proc.stdout)["passed"] is None
    failing = tmp_path / "fail.toml"
    failing.write_text(src.replace("duration_s = 8.0", "duration_s = 0.5"))  # too short to catch the target
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "simulate", str(failing), "--json", "--out",
                           "none"], capture_output=True, text=True, timeout=120)
    s = json.loads(proc.stdout)
    assert proc.returncode == 1 and s["passed"] is False and s["capture_time_s"] is None
    assert s["criteria"]["closest_final_distance_m"]["passed"] is False


def test_run_log_round_trip_gives_the_same_summary(tmp_path: Path) -> None:
    sc = load_scenario("paper-4.2a")
    run = simulate(sc)
    path = write_run_log(run, sc, tmp_path / "r.mcap")
    series = series_from_log(read_run_log(path))
    np.testing.assert_allclose(series.t, run.t)
    np.testing.assert_allclose(series.positions, run.positions)
    np.testing.assert_allclose(series.obstacles, run.obstacles)
    np.testing.assert_allclose(series.setpoints, run.setpoints)
    a = summarize(series_from_sim(run), sc.criteria)
    b = summarize(series, sc.criteria)
    assert a == b


def test_plot_and_summary_commands(tmp_path: Path) -> None:
    log_path = tmp_path / "c.mcap"
    png = tmp_path / "c.png"
    subprocess.run([sys.executable, "-m", "guidance", "-q", "simulate", "crossing", "--out", str(log_path),
                    "--no-progress"], check=True, capture_output=True, timeout=120)
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "plot", str(log_path), "--out", str(png)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "summary", str(log_path), "--json"],
                          capture_output=True, text=True, timeout=120)
    s = json.loads(proc.stdout)
    assert proc.returncode == 0 and s["passed"] is True and len(s["final_distance_m"]) == 3  # crossing: 3 agents


def test_plot_of_a_non_log_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    proc = subprocess.run([sys.executable, "-m", "guidance", "plot", str(bad)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode != 0 and "not an MCAP run log" in proc.stderr and "Traceback" not in proc.stderr
