"""Swarm modes (guidance.modes): paper mode untouched, determinism, the modes' own rules, goal metrics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np
import pytest

from guidance import law, modes
from guidance.contracts.scenario import load_scenario
from guidance.logs.check import check_run
from guidance.logs.runlog import read_run_log
from guidance.offline.simulate import simulate, write_run_log

P = law.LawParams(xi1=0.5, xi2=40.0, rho0=4.0, q_d=4.0, r=2.5, v_max=6.0, rho_min=0.01)


def _state(n: int, seed: int = 0, box: float = 20.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-box / 2, box / 2, size=(n, 2))
    obs = np.array([[2.0, 1.0, -1.0, 0.5, 2.0], [-6.0, -4.0, 0.0, 1.5, 3.0]])
    return q, np.array([1.0, -2.0]), np.array([2.0, 1.0]), obs


def test_packing_bound_matches_the_issue_numbers() -> None:
    assert round(modes.packing_bound(50, 2.5), 1) == 6.2
    assert round(modes.packing_bound(200, 2.5), 1) == 12.4
    assert modes.packing_bound(1, 2.5) == 0.0
    assert modes.packing_bound(7, 1.0) == pytest.approx(6 / 7)  # centre plus the first ring
    pts = modes.lattice_offsets(200, 2.75)
    d = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    assert d[~np.eye(200, dtype=bool)].min() == pytest.approx(2.75)


def test_paper_mode_is_the_law_itself() -> None:
    q, tp, tv, obs = _state(80)
    got = modes.evaluate(q, tp, tv, obs, P, "paper")
    ref = law.evaluate(q, tp, tv, obs, P)
    np.testing.assert_array_equal(got.setpoints, ref.setpoints)
    np.testing.assert_array_equal(got.branch, ref.branch)
    assert (got.slot == -1).all()


def test_unknown_mode_is_refused() -> None:
    q, tp, tv, obs = _state(3)
    with pytest.raises(ValueError, match="mode"):
        modes.evaluate(q, tp, tv, obs, P, "swarmy")


@pytest.mark.parametrize("mode", ["comoving", "slots"])
@pytest.mark.parametrize("n", [40, 600])  # one dense assignment; angular sectors
def test_modes_are_deterministic(mode: str, n: int) -> None:
    q, tp, tv, obs = _state(n, seed=n, box=3.0 * np.sqrt(n))
    a = modes.evaluate(q, tp, tv, obs, P, mode)
    b = modes.evaluate(q.copy(), tp.copy(), tv.copy(), obs.copy(), P, mode)
    np.testing.assert_array_equal(a.setpoints, b.setpoints)
    np.testing.assert_array_equal(a.slot, b.slot)
    assert np.hypot(*a.setpoints.T).max() <= P.v_max * (1 + 1e-12)
    if mode == "slots":
        assert np.unique(a.slot).size == n  # one agent per slot (lattice indices; obstacles block some)


def test_comoving_is_the_target_velocity_plus_the_cluster_drift_plus_the_paper_repulsion() -> None:
    q, tp, tv, obs = _state(60, seed=3, box=12.0)
    got = modes.evaluate(q, tp, tv, obs, P, "comoving")
    paper = law.evaluate(q, tp, tv, obs, P)
    raw = law.evaluate(q, tp, tv, obs, dataclasses.replace(P, v_max=1e300))
    rep = paper.branch == law.REPELLING
    assert rep.any() and (~rep).any()
    np.testing.assert_array_equal(got.setpoints[~rep], paper.setpoints[~rep])  # tracking: the paper's command
    u = raw.setpoints.copy()
    cap = modes.DRIFT_SHARE * (P.v_max - np.hypot(*tv))
    drift = modes.cluster_drift(q, tp, law.close_pairs(q, P.r), P.xi1, cap)
    assert np.hypot(*drift[rep].T).max() > 0.1  # the clusters are off the target: the drift has work to do
    u[rep] += tv + drift[rep]  # 3.2 in the target's frame, each cluster drawn to the target, then the safety layer
    u = modes.keep_apart(modes.keep_clear(u, q, obs, modes.CLEARANCE_FLOOR * P.rho0), q, P.r)
    want = u[rep]
    speed = np.hypot(*want.T)
    want = np.where((speed > P.v_max)[:, None], want * (P.v_max / speed)[:, None], want)
    np.testing.assert_allclose(got.setpoints[rep], want, rtol=0, atol=1e-12)



def _components(n: int, i: np.ndarray, j: np.ndarray) -> list[set[int]]:
    """Connected components of the pair graph, by a plain flood fill (independent of scipy's)."""
    nbrs: dict[int, set[int]] = {k: set() for k in range(n)}
    for a, b in zip(i.tolist(), j.tolist()):
        nbrs[a].add(b)
        nbrs[b].add(a)
    seen: set[int] = set()
    out = []
    for k in range(n):
        if k in seen:
            continue
        comp, todo = set(), [k]
        while todo:
            a = todo.pop()
            if a not in comp:
                comp.add(a)
                todo.extend(nbrs[a] - comp)
        seen |= comp
        out.append(comp)
    return out


def test_cluster_drift_is_one_capped_pull_per_cluster_toward_the_target() -> None:
    rng = np.random.default_rng(11)
    q = np.concatenate([rng.uniform(-6, 6, (40, 2)), rng.uniform(20, 26, (25, 2)), [[-40.0, 5.0]]])
    tp = np.array([3.0, -1.0])
    pairs = law.close_pairs(q, P.r)
    comps = _components(q.shape[0], *pairs)
    assert len(comps) >= 3 and max(len(c) for c in comps) >= 10
    for cap in (1e9, 1.5):
        got = modes.cluster_drift(q, tp, pairs, P.xi1, cap)
        for comp in comps:
            idx = sorted(comp)
            want = P.xi1 * (tp - q[idx].mean(axis=0))  # the mean of the members' attraction xi1 (q_tar - q_i)
            if np.hypot(*want) > cap:
                want *= cap / np.hypot(*want)
            np.testing.assert_allclose(got[idx], np.broadcast_to(want, (len(idx), 2)), rtol=0, atol=1e-12)
    assert np.hypot(*got.T).max() == pytest.approx(1.5)  # the far ones are capped
    # A pair closer than r is always in one cluster: the drift never changes a close pair's relative motion.
    i, j = pairs
    np.testing.assert_array_equal(got[i], got[j])


def test_comoving_adds_a_common_motion_per_cluster_so_close_pairs_move_as_in_the_paper(monkeypatch) -> None:
    """Without obstacles or saturation, comoving minus the issue's wording (no drift) is the drift itself:
    the safety layer cuts relative speeds of close pairs only, which the drift does not change."""
    q, tp, tv, _ = _state(70, seed=4, box=14.0)
    free = dataclasses.replace(P, v_max=1e6)
    with_drift = modes.evaluate(q, tp, tv, np.zeros((0, 5)), free, "comoving")
    monkeypatch.setattr(modes, "DRIFT_SHARE", 0.0)
    without = modes.evaluate(q, tp, tv, np.zeros((0, 5)), free, "comoving")
    rep = with_drift.branch == law.REPELLING
    assert rep.sum() > 20
    drift = modes.cluster_drift(q, tp, law.close_pairs(q, P.r), P.xi1, 0.5 * (free.v_max - np.hypot(*tv)))
    np.testing.assert_allclose(with_drift.setpoints[rep] - without.setpoints[rep], drift[rep], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(with_drift.setpoints[~rep], without.setpoints[~rep])
    assert np.hypot(*drift[rep].T).min() > 0.05

def test_keep_apart_bounds_every_close_pair_closing_rate_in_any_frame() -> None:
    rng = np.random.default_rng(7)
    q = rng.uniform(-6.0, 6.0, (80, 2))
    u = rng.normal(0.0, 4.0, (80, 2))
    got = modes.keep_apart(u, q, P.r)
    i, j = law.close_pairs(q, P.r)
    assert i.size > 20
    n = q[j] - q[i]
    d = np.hypot(*n.T)
    n /= d[:, None]
    closing = ((got[i] - got[j]) * n).sum(axis=1)
    limit = 2.0 * (d - modes.SEPARATION_FLOOR * P.r)  # _APART_RATE = 1/s
    before = ((u[i] - u[j]) * n).sum(axis=1)
    assert (before > limit + 0.1).sum() > 5  # the cut had work to do
    assert (closing <= limit + 0.05).mean() > 0.9  # a few rounds settle nearly every pair...
    assert (closing - limit).max() < 0.5 * (before - limit).max()  # ...and the worst one by more than half
    # A relative speed: the same cut in every frame.
    np.testing.assert_allclose(modes.keep_apart(u + [3.0, -2.0], q, P.r), got + [3.0, -2.0], atol=1e-12)
    far = q * 10.0  # nobody closer than r: untouched
    np.testing.assert_array_equal(modes.keep_apart(u, far * 10.0, P.r), u)


def test_an_obstacle_pressing_an_agent_into_a_neighbour_moves_the_neighbour_on() -> None:
    # Agent 0 sits 1 m off an obstacle coming at 2 m/s; agent 1 is 1.6 m beyond it, in the way.
    obs = np.array([[0.0, 0.0, 2.0, 0.0, 3.0]])
    q = np.array([[4.0, 0.0], [5.6, 0.0]])
    res = modes.evaluate(q, np.array([30.0, 0.0]), np.zeros(2), obs, P, "comoving")
    assert (res.branch == law.REPELLING).all()
    u = res.setpoints
    assert u[0, 0] >= 2.0 - 1e-9  # not caught by the obstacle (it backs off at least as fast)...
    assert u[0, 0] - u[1, 0] <= 2.0 * (1.6 - modes.SEPARATION_FLOOR * P.r) + 1e-9  # ...nor driven into agent 1
    assert u[1, 0] > 0.0  # agent 1 makes room


def test_slots_track_each_agent_to_its_slot_with_the_paper_law() -> None:
    offsets = modes.lattice_offsets(19, 1.1 * P.r)
    tp, tv = np.array([5.0, -3.0]), np.array([1.0, 0.5])
    rng = np.random.default_rng(1)
    order = rng.permutation(19)
    q = tp + offsets[order] + rng.normal(0.0, 0.05, (19, 2))  # each agent near a slot, no neighbour within r
    res = modes.evaluate(q, tp, tv, np.zeros((0, 5)), P, "slots")
    np.testing.assert_array_equal(res.slot, order)
    assert (res.branch == law.TRACKING).all()
    for i in range(19):  # law 3.1 with the slot as the target
        one = law.evaluate(q[i:i + 1], tp + offsets[order[i]], tv, None, P)
        np.testing.assert_allclose(res.setpoints[i], one.setpoints[0], rtol=0, atol=1e-12)
    # An agent inside an obstacle's band gets law 3.1 toward its slot with that obstacle.
    obs = np.array([[q[4, 0] + 3.0, q[4, 1], 0.0, 0.0, 1.0]])
    res = modes.evaluate(q, tp, tv, obs, P, "slots")
    one = law.evaluate(q[4:5], res.slot_pos[4], tv, obs, P)
    assert one.obstacle_active[0]
    np.testing.assert_allclose(res.setpoints[4], one.setpoints[0], rtol=0, atol=1e-12)
    # ... and no slot is left inside the obstacle's influence band: the lattice's next points replace them.
    clearance = np.hypot(*(res.slot_pos - obs[0, :2]).T) - obs[0, 4]
    assert clearance.min() > P.rho0 and np.unique(res.slot).size == 19
    assert res.slot.max() >= 19  # blocked lattice points were replaced by farther ones
    # A slot assignment ignores the target's motion: the same swarm shifted with the target keeps its slots.
    shifted = modes.evaluate(q + 37.5, tp + 37.5, tv, np.zeros((0, 5)), P, "slots")
    np.testing.assert_array_equal(shifted.slot, order)


@pytest.fixture(scope="module")
def moving_small():
    """swarm-50 cut to 20 UAVs and 40 s: a target on a circle, two crossing obstacles; the modes alone
    (without the lag-aware option swarm-50 declares for the stand-in's lagging vehicles)."""
    sc = load_scenario("swarm-50", count=20)
    return msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=40.0),
                                   law=msgspec.structs.replace(sc.law, lag_s=None, accel_mps2=None))


def _goal(sc, mode: str) -> tuple[float, float, float]:
    sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, mode=mode))
    r = simulate(sc)
    d = np.hypot(*(r.positions[-1] - r.target[-1, :2]).T)
    return float(d.mean()) / modes.packing_bound(sc.count, sc.law.r), r.min_separation_m / sc.law.r, r.min_clearance_m


def test_paper_mode_trails_a_moving_target(moving_small) -> None:
    ratio, _, _ = _goal(moving_small, "paper")
    assert ratio > 1.5  # the issue's finding, so the goal below is not met by any law


@pytest.mark.parametrize("mode", ["comoving", "slots"])
def test_modes_meet_the_goal_on_a_moving_target(moving_small, mode: str) -> None:
    ratio, sep, clear = _goal(moving_small, mode)
    assert ratio <= 1.5
    assert sep >= 0.4
    assert clear > 0.0



@pytest.fixture(scope="module")
def turning_small():
    """moving-100 cut to 30 UAVs and 40 s: the swarm starts behind a target on a zigzag (a turn at 27 s), an
    obstacle crosses the route; the comoving cluster forms behind the target."""
    sc = load_scenario("moving-100", count=30)
    return msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=40.0))


def test_comoving_keeps_up_with_a_turning_target(turning_small, monkeypatch) -> None:
    ratio, sep, clear = _goal(turning_small, "comoving")
    assert ratio <= 1.5 and sep >= 0.4 and clear > 0.0
    # The issue's wording alone (target velocity plus repulsion, no cluster drift): the packed cluster stays
    # where it formed, behind the target, and the goal is missed.
    monkeypatch.setattr(modes, "DRIFT_SHARE", 0.0)
    ratio_issue, _, _ = _goal(turning_small, "comoving")
    assert ratio_issue > 1.5

def test_slots_with_the_lag_option_keep_up_with_a_moving_target(turning_small) -> None:
    """The option for the loop's latency (chase-150's, lag_frame "target"): the formation still packs round
    the moving target, because neighbours are judged in the target's frame."""
    def with_cap(frame: str):
        law_ = msgspec.structs.replace(turning_small.law, mode="slots", lag_s=0.35, accel_mps2=30.0, lag_frame=frame)
        return msgspec.structs.replace(turning_small, law=law_)

    ratio, sep, clear = _goal(with_cap("target"), "slots")
    assert ratio <= 1.5 and sep >= 0.4 and clear > 0.0
    # Judged over the ground (the default), an agent may not follow its neighbour ahead at the target's speed.
    ratio_ground, _, _ = _goal(with_cap("ground"), "slots")
    assert ratio_ground > ratio + 0.1


@pytest.mark.parametrize(("mode", "lag"), [("comoving", False), ("slots", False), ("paper", True), ("slots", True)])
def test_a_simulated_run_in_a_mode_checks_clean(mode: str, lag: bool, tmp_path: Path) -> None:
    src = Path(load_scenario("paper-4.2a").path).read_text()
    assert "\n[law]\n" in src
    path = tmp_path / f"paper-4.2a-{mode}.toml"
    extra = "lag_s = 0.3\naccel_mps2 = 2.0\n" if lag else ""  # paper scale: decimetres
    path.write_text(src.replace("\n[law]\n", f'\n[law]\nmode = "{mode}"\n{extra}'))
    sc = load_scenario(str(path))
    sc = msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=4.0, dt_s=0.005))
    result = simulate(sc)
    assert lag or (result.branch == law.REPELLING).any()  # the repelling rule is exercised (with lag: not needed)
    log = write_run_log(result, sc, tmp_path / "run.mcap")
    runlog = read_run_log(log)
    from guidance.logs.check import load_check_scenario
    embedded = load_check_scenario(runlog, None)
    assert embedded.law.mode == mode and (embedded.law.lag_s is not None) == lag
    report = check_run(runlog, embedded)
    assert report.compared > 0 and report.agrees, report.lines()
    # Against the paper's law alone the same log differs: check really uses the mode and the option.
    paper = msgspec.structs.replace(embedded, law=msgspec.structs.replace(embedded.law, mode="paper", lag_s=None,
                                                                          accel_mps2=None))
    assert not check_run(runlog, paper).agrees


def test_scenario_law_mode_is_validated(tmp_path: Path) -> None:
    from guidance.contracts.scenario import ScenarioError

    src = Path(load_scenario("paper-4.2a").path).read_text()
    assert load_scenario("paper-4.2a").law.mode == "paper"  # the default
    for bad in ('mode = "flock"', "slot_spacing = 0.5", 'lag_frame = "target"',  # mode paper: no target frame
                'mode = "slots"\nlag_frame = "target"',  # without the lag-aware option
                'mode = "slots"\nlag_s = 0.3\naccel_mps2 = 2.0\nlag_frame = "body"'):
        path = tmp_path / "bad.toml"
        path.write_text(src.replace("\n[law]\n", f"\n[law]\n{bad}\n"))
        with pytest.raises(ScenarioError, match="law"):
            load_scenario(str(path))
    # The mode keys are not law gains: LawParams gets only its own fields.
    path = tmp_path / "ok.toml"
    path.write_text(src.replace("\n[law]\n", '\n[law]\nmode = "slots"\nslot_spacing = 1.3\n'))
    sc = load_scenario(str(path))
    assert (sc.law.mode, sc.law.slot_spacing) == ("slots", 1.3)
    assert sc.law_params == load_scenario("paper-4.2a").law_params


# ----------------------------------------------------------------------------- lag-aware option (guidance.lag)
def test_safe_speed_stops_within_the_room() -> None:
    from guidance import lag

    room = np.array([0.0, 0.5, 2.0, 10.0])
    v = lag.safe_speed(room, 1.15, 2.5)
    np.testing.assert_allclose(v * 1.15 + v**2 / (2 * 2.5), room, rtol=1e-12, atol=1e-12)
    assert lag.safe_speed(np.array([-1.0]), 1.0, 2.5)[0] == 0.0


def test_brake_cap_cuts_only_the_closing_component() -> None:
    from guidance import lag

    q = np.array([[0.0, 0.0], [2.0, 0.0], [40.0, 40.0]])
    u = np.array([[3.0, 1.0], [0.5, 2.0], [1.0, 1.0]])
    got = lag.brake_cap(u, q, np.zeros((0, 5)), 1.15, 2.5, 1.25, 1.0)
    limit = lag.safe_speed(np.array([(2.0 - 1.25) / 2]), 1.15, 2.5)[0]
    np.testing.assert_allclose(got[0], [limit, 1.0])  # closing at 3 m/s toward agent 1: cut; across: kept
    np.testing.assert_allclose(got[1], u[1])  # moving away from agent 0 (and slower than the limit): kept
    np.testing.assert_allclose(got[2], u[2])  # far from everyone
    # An obstacle coming at the agent: it must back away at least as fast as the room shrinks.
    obs = np.array([[3.0, 0.0, -2.0, 0.0, 1.0]])
    got = lag.brake_cap(np.array([[0.0, 0.0]]), np.array([[0.0, 0.0]]), obs, 1.15, 2.5, 1.25, 1.0)
    assert got[0, 0] == pytest.approx(lag.safe_speed(np.array([1.0]), 1.15, 2.5)[0] - 2.0)


def test_brake_cap_passes_a_push_on_through_a_row() -> None:
    """An obstacle forces agent 0 toward agent 1 beyond its half: 1 makes way, and then 2 for 1."""
    from guidance import lag

    q = np.array([[0.0, 0.0], [2.0, 0.0], [3.5, 0.0]])
    obs = np.array([[-3.0, 0.0, 2.0, 0.0, 1.0]])  # coming at the row at 2 m/s
    got = lag.brake_cap(np.zeros((3, 2)), q, obs, 1.15, 2.5, 1.25, 1.0)
    half, half_12 = lag.safe_speed(np.array([(2.0 - 1.25) / 2, (1.5 - 1.25) / 2]), 1.15, 2.5)
    forced = 2.0 - lag.safe_speed(np.array([2.0 - 1.0]), 1.15, 2.5)[0]  # what the obstacle demands of agent 0
    assert forced > half  # pressed: agent 0 must close on agent 1 faster than its half of the gap
    assert got[0, 0] == pytest.approx(forced)
    # each pair closes at most at two halves: what both stop within, and what agent 1 alone would have broken
    assert got[0, 0] - got[1, 0] == pytest.approx(2 * half)
    assert got[1, 0] - got[2, 0] == pytest.approx(2 * half_12)
    assert got[2, 0] > 0  # agent 2, two away from the obstacle, makes way for agent 1 in turn
    np.testing.assert_allclose(got[:, 1], 0.0)
    # nothing pressed, nothing pushed: the row at rest with the obstacle far away stays at rest
    far = obs.copy()
    far[0, 0] = -40.0
    np.testing.assert_allclose(lag.brake_cap(np.zeros((3, 2)), q, far, 1.15, 2.5, 1.25, 1.0), 0.0)



def test_brake_cap_judges_neighbours_in_the_frame_it_is_given() -> None:
    """Two agents in column, 2.5 m apart, both flying at the target's 3 m/s: in the target's frame neither closes."""
    from guidance import lag

    q = np.array([[0.0, 0.0], [2.5, 0.0]])
    u = np.array([[3.0, 0.0], [3.0, 0.0]])
    half = lag.safe_speed(np.array([(2.5 - 1.25) / 2]), 0.35, 30.0)[0]
    assert half < 3.0  # judged over the ground, the trailing agent may not follow its neighbour at 3 m/s
    ground = lag.brake_cap(u, q, np.zeros((0, 5)), 0.35, 30.0, 1.25, 1.0)
    assert ground[0, 0] == pytest.approx(half)
    frame = np.array([3.0, 0.0])
    np.testing.assert_allclose(lag.brake_cap(u, q, np.zeros((0, 5)), 0.35, 30.0, 1.25, 1.0, frame), u)
    # Relative to the frame the bound is the same as at rest: the trailing agent closes at most by its half.
    fast = np.array([[9.0, 0.0], [3.0, 0.0]])
    got = lag.brake_cap(fast, q, np.zeros((0, 5)), 0.35, 30.0, 1.25, 1.0, frame)
    assert got[0, 0] - frame[0] == pytest.approx(half) and got[1, 0] == 3.0
    # A frame of zero is the default, bit for bit.
    np.testing.assert_array_equal(lag.brake_cap(fast, q, np.zeros((0, 5)), 0.35, 30.0, 1.25, 1.0, np.zeros(2)),
                                  lag.brake_cap(fast, q, np.zeros((0, 5)), 0.35, 30.0, 1.25, 1.0))

def _lag3(**law_changes):
    sc = load_scenario("lag-3")
    sc = msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=30.0))
    return msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, **law_changes))


def test_lag_aware_option_keeps_a_lagging_swarm_apart() -> None:
    """lag-3: ArduCopter's 1.0 s lag, 2.5 m/s^2, 150 ms latency, v_max 4 m/s, a crossing obstacle."""
    on = simulate(_lag3())
    assert on.min_separation_m >= 0.4 * 2.5 and on.min_clearance_m > 0.5
    assert on.capture_time_s is not None and on.capture_time_s < 20.0
    off = simulate(_lag3(lag_s=None, accel_mps2=None))  # the paper's law alone: too close
    assert off.min_separation_m < 0.4 * 2.5


def test_lag_keys_go_together(tmp_path: Path) -> None:
    from guidance.contracts.scenario import ScenarioError

    src = Path(load_scenario("lag-3").path).read_text()
    path = tmp_path / "half.toml"
    path.write_text(src.replace("accel_mps2 = 2.5\n\n", "\n"))
    with pytest.raises(ScenarioError, match="lag_s"):
        load_scenario(str(path))


@pytest.mark.parametrize(("off", "fails"), [(None, None), ({"lag_s": None, "accel_mps2": None}, "min_separation_m"),
                                            ({"r": 0.005}, "min_separation_m"), ({"xi2": 1e-9}, "min_clearance_m")])
def test_lag3_criteria_pass_as_shipped_and_bite(off, fails) -> None:
    from guidance.offline.analysis import series_from_sim, summarize

    sc = load_scenario("lag-3")
    if off:
        sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, **off))
    res = simulate(sc)
    exact = {"min_separation_m": res.min_separation_m, "min_clearance_m": res.min_clearance_m,
             "capture_time_s": res.capture_time_s}
    s = summarize(series_from_sim(res), sc.criteria, sc.run.capture_radius_m, exact=exact)
    if fails is None:
        assert s["passed"] is True, s["criteria"]
    else:
        assert s["passed"] is False and not s["criteria"][fails]["passed"], s["criteria"]


def test_slot_assigner_keeps_slots_between_solves_and_solves_at_a_bounded_rate() -> None:
    q, tp, tv, obs = _state(30, seed=5, box=15.0)
    ids = list(range(101, 131))
    a = modes.SlotAssigner(period_s=1.0)
    prev, due = a.before(ids, 0.0)
    assert due and (prev == -1).all()
    first = modes.evaluate(q, tp, tv, obs, P, "slots", previous=prev, resolve=due)
    a.after(ids, first.slot, due, 0.0)
    # 0.5 s later the agents have swapped places: within the period nobody changes slot...
    swapped = q[::-1].copy()
    prev, due = a.before(ids, 0.5)
    assert not due
    np.testing.assert_array_equal(prev, first.slot)
    held = modes.evaluate(swapped, tp, tv, obs, P, "slots", previous=prev, resolve=due)
    np.testing.assert_array_equal(held.slot, first.slot)
    a.after(ids, held.slot, due, 0.5)
    # ...once it is over, the assignment is solved again and follows them.
    prev, due = a.before(ids, 1.0)
    assert due
    solved = modes.evaluate(swapped, tp, tv, obs, P, "slots", previous=prev, resolve=due)
    fresh = modes.evaluate(swapped, tp, tv, obs, P, "slots").slot
    assert (solved.slot != first.slot).sum() > 20 and (solved.slot == fresh).mean() > 0.8  # hysteresis keeps a few
    # Deterministic in (inputs, previous, resolve): what check recomputes from the daemon's record.
    again = modes.evaluate(swapped.copy(), tp, tv, obs, P, "slots", previous=prev.copy(), resolve=due)
    np.testing.assert_array_equal(again.setpoints, solved.setpoints)
    # A new agent (no previous slot) forces a solve even inside the period.
    prev = prev.copy()
    prev[3] = -1
    forced = modes.evaluate(swapped, tp, tv, obs, P, "slots", previous=prev, resolve=False)
    assert np.unique(forced.slot).size == 30


@pytest.mark.parametrize("bad", ["slot_reassign_s = 0", "slot_reassign_s = -0.5", 'slot_reassign_s = "1s"',
                                 "slot_reassign_s = inf"])
def test_slot_reassign_s_is_a_law_key_and_a_bad_value_is_refused(tmp_path: Path, bad: str) -> None:
    from guidance.contracts.scenario import ScenarioError

    src = Path(load_scenario("paper-4.2a").path).read_text()
    assert load_scenario("paper-4.2a").law.slot_reassign_s == modes.REASSIGN_S == 1.0  # the default
    path = tmp_path / "bad.toml"
    path.write_text(src.replace("\n[law]\n", f'\n[law]\nmode = "slots"\n{bad}\n'))
    with pytest.raises(ScenarioError) as got:
        load_scenario(str(path))
    assert str(got.value).startswith(f"{path}: law.slot_reassign_s: ")
    assert any(w in str(got.value) for w in ("> 0", "Expected `float`", "finite")), got.value
    path.write_text(src.replace("\n[law]\n", '\n[law]\nmode = "slots"\nslot_reassign_s = 0.25\n'))
    sc = load_scenario(str(path))
    assert sc.law.slot_reassign_s == 0.25 and sc.law_params == load_scenario("paper-4.2a").law_params
    assert modes.slot_assigner(sc.law).period_s == 0.25
    assert modes.slot_assigner(msgspec.structs.replace(sc.law, mode="comoving")) is None
    with pytest.raises(ValueError, match="period_s"):
        modes.SlotAssigner(0.0)


def test_check_reproduces_a_simulated_slots_run_with_its_own_reassignment_period(tmp_path: Path) -> None:
    """check rebuilds the slot state of a log without tick records (a simulated one) with the scenario's
    slot_reassign_s, read from the scenario embedded in the log: exact with it, not with another period."""
    from guidance.logs.check import load_check_scenario

    src = Path(load_scenario("moving-100").path).read_text()
    assert 'mode = "slots"' in src and "slot_reassign_s" not in src
    reports = {}
    for period in (0.25, 1.0):
        path = tmp_path / f"moving-{period}.toml"
        path.write_text(src.replace('mode = "slots"', f'mode = "slots"\nslot_reassign_s = {period}'))
        sc = load_scenario(str(path), count=30)
        sc = msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=20.0))
        rl = read_run_log(write_run_log(simulate(sc), sc, tmp_path / f"run-{period}.mcap"))
        embedded = load_check_scenario(rl, None)
        assert embedded.law.slot_reassign_s == period
        other = msgspec.structs.replace(embedded, law=msgspec.structs.replace(embedded.law,
                                                                              slot_reassign_s=1.25 - period))
        reports[period] = (check_run(rl, embedded), check_run(rl, other))
    for period, (own, other) in reports.items():
        assert own.compared == 30 * 201 and own.agrees and own.differences == 0, (period, own.lines())
        assert other.differences > 0, (period, other.lines())  # the period reaches check: another one differs


def test_hysteresis_keeps_a_slot_against_a_marginal_gain() -> None:
    offsets = modes.lattice_offsets(2, 2.75)  # the centre and one neighbour 2.75 m east
    rel = np.array([[1.45, 0.0], [1.30, 0.0]])  # agent 0 slightly nearer the east slot...
    fresh = modes.assign_slots(rel, offsets)
    assert fresh.tolist() == [1, 0]
    kept = modes.assign_slots(rel, offsets, previous=np.array([0, 1]), resolve=True)
    assert kept.tolist() == [0, 1]  # ...but not by enough to move both agents
    far = np.array([[2.7, 0.0], [0.1, 0.0]])
    assert modes.assign_slots(far, offsets, previous=np.array([0, 1]), resolve=True).tolist() == [1, 0]


@pytest.mark.parametrize(("tau", "option"), [(1.0, True), (1.0, False)])
def test_lag20_holds_a_lagging_swarm_with_the_option_and_fails_without(tau: float, option: bool) -> None:
    """lag-20: 20 copters, 1.0 s lag, 2.5 m/s^2, 150 ms latency, a 3 m/s crossing obstacle (docs/swarm-modes.md)."""
    from guidance.offline.analysis import series_from_sim, summarize

    sc = load_scenario("lag-20")
    sc = msgspec.structs.replace(sc, run=msgspec.structs.replace(sc.run, duration_s=22.0))  # past the crossing (t = 15 s)
    if not option:
        sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, lag_s=None, accel_mps2=None))
    res = simulate(sc)
    exact = {"min_separation_m": res.min_separation_m, "min_clearance_m": res.min_clearance_m,
             "capture_time_s": res.capture_time_s}
    s = summarize(series_from_sim(res), sc.criteria, sc.run.capture_radius_m, exact=exact)
    if option:
        assert s["passed"] is True, s["criteria"]
        assert res.min_separation_m >= 0.4 * sc.law.r and res.min_clearance_m > 0.0
    else:  # the paper's law alone: collisions and obstacle contact
        assert not s["criteria"]["min_separation_m"]["passed"] and not s["criteria"]["min_clearance_m"]["passed"]


def test_a_moving_target_reassigns_no_slot_in_the_sector_split_either():
    """Above the dense limit the agents and slots are split into angular sectors; the sectors are taken about
    each set's own centroid, so a target that moves while the agents stay put re-assigns no slot (the bearing
    from the target itself would change with it)."""
    from guidance.modes import assign_slots, lattice_offsets

    rng = np.random.default_rng(1)
    agents = rng.uniform(-40.0, 40.0, (400, 2))
    offsets = lattice_offsets(400, 2.75)
    before = assign_slots(agents - np.array([0.0, 0.0]), offsets)
    after = assign_slots(agents - np.array([0.5, 0.3]), offsets)
    assert sorted(before.tolist()) == list(range(400))
    assert np.array_equal(before, after)


def test_the_law_takes_a_target_per_agent() -> None:
    q, tp, tv, obs = _state(25, seed=9)
    targets = tp + np.random.default_rng(2).normal(0.0, 5.0, (25, 2))
    vels = np.random.default_rng(3).normal(0.0, 1.0, (25, 2))
    p = dataclasses.replace(P, r=1e-300)  # no neighbours: law 3.1 for every agent
    got = law.evaluate(q, targets, vels, obs, p)
    for i in range(25):
        one = law.evaluate(q[i:i + 1], targets[i], vels[i], obs, p)
        np.testing.assert_array_equal(got.setpoints[i], one.setpoints[0])
    with pytest.raises(ValueError, match="target_pos"):
        law.evaluate(q, targets[:3], tv, obs, p)
