"""Every shipped scenario: its criteria pass, and fail with avoidance off.

A criterion that lets a broken law pass is a defect: each scenario is run offline as
shipped and with obstacle avoidance off (xi2 = 1e-9), neighbour avoidance off (r = 0.005 m)
and both, and the broken variants must fail on the criterion that the broken part guards.
The lag-aware option (``[law] lag_s``) keeps a margin to neighbours and obstacles of its
own, so the broken variants run without it: "off" is all of that avoidance off.
"""

from __future__ import annotations

import functools
from pathlib import Path

import msgspec
import numpy as np
import pytest

from guidance.contracts.scenario import list_scenarios, load_scenario
from guidance.offline.analysis import (
    RunSeries,
    segment_min,
    series_from_sim,
    summarize,
    track_min_clearance,
    track_min_separation,
)
from guidance.offline.simulate import simulate

SCENARIOS = ["paper-4.1", "paper-4.2a", "paper-4.2b", "paper-4.2c", "crossing", "track-csv",
             # metre scale: multicopters, lagging vehicles, the real-autopilot scenarios, large swarms and the modes
             "swarm-20", "swarm-50", "swarm-200", "lag-3", "lag-20", "real-3", "real-10",
             "moving-100", "chase-150", "weave-120"]
_NO_LAG = {"lag_s": None, "accel_mps2": None, "lag_frame": "ground"}
OFF = {"obstacle": {"xi2": 1e-9, **_NO_LAG}, "neighbour": {"r": 0.005, **_NO_LAG},
       "both": {"xi2": 1e-9, "r": 0.005, **_NO_LAG}}
# Scenarios whose obstacle never enters the influence band, so obstacle avoidance off changes nothing.
OBSTACLE_NEVER_ENGAGES = {"paper-4.2b"}


def test_every_shipped_scenario_is_judged_here() -> None:
    assert set(list_scenarios()) == set(SCENARIOS)


@functools.cache
def run(name: str, off: str | None = None) -> dict:
    sc = load_scenario(name)
    if off is not None:
        sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, **OFF[off]))
    res = simulate(sc)
    exact = {"min_separation_m": res.min_separation_m, "min_clearance_m": res.min_clearance_m,
             "capture_time_s": res.capture_time_s}
    return summarize(series_from_sim(res), sc.criteria, sc.run.capture_radius_m, exact=exact)


def failed(summary: dict) -> set[str]:
    return {name for name, v in summary["criteria"].items() if not v["passed"]}


@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_scenario_passes_criteria_that_bite(name: str) -> None:
    sc = load_scenario(name)
    c = sc.criteria
    # Every criterion says something: separation at least 0.2 r (paper-4.2c, whose obstacle
    # presses two agents together live; the others 0.3 r), 10 times what neighbour avoidance
    # off gives; a clearance floor well above zero where there is an obstacle; every agent's
    # final distance bounded.
    assert c.min_separation_m is not None and c.min_separation_m >= 0.2 * sc.law.r - 1e-12
    assert c.max_final_distance_m is not None
    if sc.obstacles:
        assert c.min_clearance_m is not None and c.min_clearance_m >= 0.05
    s = run(name)
    assert s["passed"] is True, s["criteria"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_neighbour_avoidance_off_fails(name: str) -> None:
    s = run(name, "neighbour")
    assert s["passed"] is False
    assert "min_separation_m" in failed(s)


# Every shipped scenario with an obstacle but paper-4.2b (see the test after next); paper-4.1 has none.
@pytest.mark.parametrize("name", [n for n in SCENARIOS if n != "paper-4.1" and n not in OBSTACLE_NEVER_ENGAGES])
def test_obstacle_avoidance_off_fails(name: str) -> None:
    s = run(name, "obstacle")
    assert s["passed"] is False
    assert "min_clearance_m" in failed(s)


@pytest.mark.parametrize("name", SCENARIOS)
def test_both_avoidances_off_fail(name: str) -> None:
    s = run(name, "both")
    assert s["passed"] is False
    assert "min_separation_m" in failed(s)


def test_paper_4_2b_obstacle_never_engages_so_4_2c_exists() -> None:
    # As reconstructed, 4.2b's obstacle stays far outside rho0: the law's obstacle term is
    # zero all run, so switching it off changes nothing. That is why paper-4.2c exists.
    sc = load_scenario("paper-4.2b")
    on, off = run("paper-4.2b"), run("paper-4.2b", "obstacle")
    assert on["min_clearance_m"] > 1.4 > sc.law.rho0
    assert on["final_distance_m"] == off["final_distance_m"]
    c_on, c_off = run("paper-4.2c"), run("paper-4.2c", "obstacle")
    assert 0.0 < c_on["min_clearance_m"] < sc.law.rho0  # 4.2c's obstacle enters the band...
    assert c_off["min_clearance_m"] < -0.1  # ...and without avoidance an agent goes deep into it


# ----------------------------------------------------------------------------- exact extremes
def _series(t: np.ndarray, q: np.ndarray, obs: np.ndarray | None = None) -> RunSeries:
    k, n = q.shape[:2]
    obs = np.zeros((k, 0, 5)) if obs is None else obs
    return RunSeries(t, list(range(1, n + 1)), q, np.zeros((k, 4)), obs, [f"o{i}" for i in range(obs.shape[1])])


def test_segment_min_closed_form() -> None:
    d, s = segment_min(np.array([[-1.0, 0.1], [3.0, 4.0], [1.0, 0.0]]), np.array([[1.0, 0.1], [6.0, 8.0], [1.0, 0.0]]))
    np.testing.assert_allclose(d, [0.1, 5.0, 1.0])  # through the middle; receding (s = 0); at rest
    np.testing.assert_allclose(s, [0.5, 0.0, 0.0])


def test_separation_between_samples_is_found() -> None:
    # Two agents cross 0.1 m apart between two samples 2 m apart: the samples alone say 2 m.
    t = np.array([0.0, 1.0])
    q = np.array([[[0.0, -1.0], [0.1, 1.0]], [[0.0, 1.0], [0.1, -1.0]]])
    e = track_min_separation(_series(t, q))
    assert e is not None
    assert e.value == pytest.approx(0.1) and e.t == pytest.approx(0.5)
    assert (e.x, e.y) == pytest.approx((0.05, 0.0)) and e.uavs == (1, 2)


def test_clearance_between_samples_is_found() -> None:
    # An agent sweeps past an obstacle moving the same way at a quarter of its speed:
    # sampled clearance 1.32 m, true 0.05 m at t = 0.5.
    t = np.array([0.0, 1.0])
    q = np.array([[[0.0, -2.0]], [[0.0, 2.0]]])
    obs = np.array([[[0.25, -0.5, 0.0, 1.0, 0.2]], [[0.25, 0.5, 0.0, 1.0, 0.2]]])
    e = track_min_clearance(_series(t, q, obs))
    assert e is not None
    assert e.value == pytest.approx(0.05) and e.t == pytest.approx(0.5)
    assert e.uavs == (1,) and e.obstacle == "o0"


def test_unknown_ends_count_the_known_sample() -> None:
    t = np.array([0.0, 1.0, 2.0])
    q = np.array([[[np.nan, np.nan], [5.0, 0.0]], [[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]])
    e = track_min_separation(_series(t, q))
    assert e is not None and e.value == pytest.approx(1.0) and e.t == pytest.approx(1.0)


@pytest.mark.parametrize("n", [30, 120])
def test_large_swarm_path_equals_brute_force(n: int) -> None:
    # Dense blocks up to 48 agents, KD-tree candidates above: both equal every pair on every interval.
    rng = np.random.default_rng(n)
    k = 40
    q = np.cumsum(rng.normal(0.0, 0.3, size=(k, n, 2)), axis=0) + rng.uniform(-10, 10, size=(1, n, 2))
    q[5:7, 3] = np.nan  # a gap in one agent's track
    t = np.arange(k) * 0.1
    i, j = np.triu_indices(n, k=1)
    d = q[:, i] - q[:, j]
    brute, _ = segment_min(d[:-1], d[1:])
    e = track_min_separation(_series(t, q))
    assert e is not None
    assert e.value == pytest.approx(float(np.nanmin(brute)), abs=1e-12)
    obs = np.broadcast_to(np.array([0.0, 0.0, 0.0, 0.0, 1.0]), (k, 1, 5)).copy()
    obs[:, 0, 0] = np.linspace(-5, 5, k)
    c = track_min_clearance(_series(t, q, obs))
    dd = q - obs[:, :, 0:2]
    bc, _ = segment_min(dd[:-1], dd[1:])
    assert c is not None and c.value == pytest.approx(float(np.nanmin(bc)) - 1.0, abs=1e-12)


def test_packing_ratio_is_mean_final_distance_over_the_packing_bound() -> None:
    # Two agents 2.5 m apart, the target between them: the tightest gathering at r = 2.5 m.
    t = np.array([0.0, 1.0])
    q = np.array([[[0.0, -5.0], [0.0, 5.0]], [[0.0, -1.25], [0.0, 1.25]]])
    series = _series(t, q)
    assert summarize(series, r=2.5)["packing_ratio"] == pytest.approx(1.0)
    series.positions[-1] *= 3.0  # three times as far out
    assert summarize(series, r=2.5)["packing_ratio"] == pytest.approx(3.0)
    assert summarize(series)["packing_ratio"] is None  # without the law's r


def test_log_positions_are_interpolated_between_their_own_samples(tmp_path: Path) -> None:
    # A UAV sampled half-way between the target's samples: at each target sample its position
    # is the interpolation of its two neighbouring samples, not the older one held; the
    # near miss between samples is found on the track.
    from guidance.contracts import wire
    from guidance.contracts.keys import Keys
    from guidance.logs.runlog import RunLogWriter, read_run_log
    from guidance.offline.analysis import series_from_log

    keys = Keys("swarm/interp")
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, keys.prefix, {"source": "test"}, flush_s=0) as w:
        for k in range(11):
            t = 0.1 * k
            w.write_payload(keys.target, wire.Target(t=t, st=t, x=0.0, y=0.0, vx=0.0, vy=0.0), t)
            ts = t + 0.05  # UAV 1 moves east at 1 m/s along y = 0; UAV 2 sits at (0.03, 0.5)
            w.write_payload(keys.state(1), wire.UavState(t=ts, id=1, x=0.0, y=ts, vx=0.0, vy=1.0, mode="SIM",
                                                         armed=True), ts)
            w.write_payload(keys.state(2), wire.UavState(t=ts, id=2, x=0.03, y=0.5, vx=0.0, vy=0.0, mode="SIM",
                                                         armed=True), ts)
    series = series_from_log(read_run_log(path))
    k = int(np.argmin(np.abs(series.t - 0.3)))
    assert series.positions[k, 0, 1] == pytest.approx(0.3, abs=1e-9)  # held would say 0.25
    assert np.isnan(series.positions[0, 0]).all()  # before its first sample: unknown
    e = track_min_separation(series)
    assert e is not None and e.value == pytest.approx(0.03, abs=1e-9) and e.t == pytest.approx(0.5, abs=1e-9)


def test_log_samples_a_queue_held_back_are_placed_at_their_stamps(tmp_path: Path) -> None:
    """A bridge whose loop stalled 0.7 s publishes what it then reads, stamped when it arrived: the
    recorder receives it late, and placed at its receipt a UAV flying east at 3 m/s would sit 2.1 m
    behind itself (the near miss live: 0.62 m judged where the stand-in flew 1.19 m)."""
    from guidance.contracts import wire
    from guidance.contracts.keys import Keys
    from guidance.logs.runlog import RunLogWriter, read_run_log
    from guidance.offline.analysis import series_from_log

    keys = Keys("swarm/queue")
    path = tmp_path / "run.mcap"
    with RunLogWriter(path, keys.prefix, {"source": "test"}, flush_s=0) as w:
        for k in range(31):
            t = 0.05 * k
            w.write_payload(keys.target, wire.Target(t=t, st=t, x=0.0, y=0.0, vx=0.0, vy=0.0), t + 0.004)
        for k in range(31):
            ts = 0.05 * k + 0.001  # arrival at the bridge
            rx = ts + 0.003 if not 10 <= k < 24 else 1.2 + 0.001 * (k - 10)  # 0.5 to 1.2 s: held, then a burst
            w.write_payload(keys.state_batch("bridge-1"), wire.StateBatch(
                t=ts, ids=[1], x=[3.0 * ts], y=[0.0], z=[0.0], vx=[3.0], vy=[0.0], vz=[0.0]), rx)
    series = series_from_log(read_run_log(path))
    truth = 3.0 * (series.t + 0.001)  # each state arrives 1 ms after the target sample of the same receipt
    inside = (series.t > 0.06) & (series.t < 1.45)
    np.testing.assert_allclose(series.positions[inside, 0, 0], truth[inside], atol=1e-6)


def test_the_stand_ins_closest_approach_is_judged_with_the_logs() -> None:
    from guidance.contracts.scenario import Criteria
    from guidance.offline.analysis import check_criteria, with_true_separation

    c = Criteria(min_separation_m=1.0)
    base = {"min_separation_m": 1.14, "min_clearance_m": None, "final_distance_m": [3.0], "capture_time_s": 1.0}
    base["criteria"], base["passed"] = check_criteria(base, c)
    assert base["passed"] is True
    got = with_true_separation(base, {"distance_m": 0.98, "pair": [15, 135], "at_sim_s": 33.6}, c)
    assert got["passed"] is False and got["criteria"]["min_separation_m"]["value"] == 0.98
    assert got["min_separation_m"] == 1.14 and got["true_min_separation_m"] == 0.98  # both reported
    assert got["true_min_separation_at"] == {"value_m": 0.98, "uavs": [15, 135], "sitl_t_s": 33.6}
    ok = with_true_separation(base, {"distance_m": 1.3, "pair": [1, 2], "at_sim_s": 5.0}, c)
    assert ok["passed"] is True and ok["criteria"]["min_separation_m"]["value"] == 1.14  # the log's, smaller
    assert with_true_separation(base, None, c) is base

@pytest.mark.parametrize("n", [30, 120])  # dense blocks; KD-tree candidates (above 48 agents)
def test_closest_approach_at_a_lone_sample_between_nans_is_found(n: int) -> None:
    # Agent 4 is heard once only, 0.05 m from agent 5 (unknown, NaN, before and after): no
    # interval has both its ends known, and each counts its known end.
    rng = np.random.default_rng(3)
    k = 30
    q = np.cumsum(rng.normal(0.0, 0.05, size=(k, n, 2)), axis=0) + (np.arange(n)[:, None] * 5.0)[None]
    q[19, 3] = q[19, 4] + [0.05, 0.0]
    q[20:, 3] = q[:19, 3] = np.nan
    e = track_min_separation(_series(np.arange(k) * 0.1, q))
    assert e is not None and e.uavs == (4, 5)
    i, j = np.triu_indices(n, k=1)
    d = q[:, i] - q[:, j]
    brute, _ = segment_min(d[:-1], d[1:])
    want = min(float(np.nanmin(brute)), float(np.nanmin(np.hypot(d[..., 0], d[..., 1]))))
    assert want <= 0.05 + 1e-12
    assert e.value == pytest.approx(want, abs=1e-12)
