"""The freshness rule, alone and as the daemon and ``check`` apply it: no router, no sleeps."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.daemon import freshness
from guidance.daemon.freshness import DEAD_RECKONED, DROPPED, FRESH
from guidance.daemon.ingest import KIND_OBSTACLE, KIND_STATE, KIND_TARGET
from guidance.daemon.service import GuidanceDaemon
from guidance.logs.check import _collect, _inputs_at
from guidance.logs.runlog import RunLogWriter, read_run_log

STALE, TARGET_STALE, OBSTACLE_STALE, EXPIRY = 0.5, 1.0, 0.4, 2.0


def above(x: float) -> float:
    return float(np.nextafter(x, np.inf))


# ----------------------------------------------------------------------------- the rule
def test_state_boundaries() -> None:
    ages = np.array([0.0, STALE, above(STALE), 2 * STALE, above(2 * STALE), np.inf, np.nan, -0.1])
    assert freshness.state_status(ages, STALE).tolist() == [
        FRESH, FRESH, DEAD_RECKONED, DEAD_RECKONED, DROPPED, DROPPED, DROPPED, FRESH]


def test_obstacle_boundaries() -> None:
    ages = np.array([0.0, OBSTACLE_STALE, above(OBSTACLE_STALE), EXPIRY, above(EXPIRY), np.inf])
    assert freshness.obstacle_status(ages, OBSTACLE_STALE, EXPIRY).tolist() == [
        FRESH, FRESH, DEAD_RECKONED, DEAD_RECKONED, DROPPED, DROPPED]
    # an expiry below the stale age: the expiry wins
    assert freshness.obstacle_status(np.array([0.3, 0.6]), 0.5, 0.4).tolist() == [FRESH, DROPPED]


def test_target_boundaries() -> None:
    assert freshness.target_hold_reason(None, TARGET_STALE) == "no target received yet"
    assert freshness.target_hold_reason(0.0, TARGET_STALE) == ""
    assert freshness.target_hold_reason(TARGET_STALE, TARGET_STALE) == ""
    reason = freshness.target_hold_reason(above(TARGET_STALE), TARGET_STALE)
    assert reason.startswith("target stale: last sample 1.00 s ago") and "target_stale_s 1 s" in reason


def test_dead_reckoning_is_the_scalar_arithmetic_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    pos, vel = rng.uniform(-50, 50, (200, 2)), rng.uniform(-3, 3, (200, 2))
    age = rng.uniform(0.0, 3 * STALE, 200)
    age[:3] = [STALE, 2 * STALE, np.inf]  # the boundaries, and a slot never filled
    sel = freshness.select_states(pos, vel, age, STALE)
    for k in range(200):
        x, y = pos[k].tolist()
        vx, vy = vel[k].tolist()
        a = round(float(age[k]) / 1e-4) * 1e-4 if np.isfinite(age[k]) else 0.0  # freshness.AGE_QUANTUM_S
        expected = (x + vx * a, y + vy * a) if float(age[k]) <= 2 * STALE else (x, y)  # every usable row
        assert tuple(sel.positions[k].tolist()) == expected, k
        assert sel.dr_age_s[k] == (a if float(age[k]) <= 2 * STALE else 0.0), k
    assert sel.usable.tolist() == (age <= 2 * STALE).tolist()
    assert sel.dead_reckoned.tolist() == ((age > STALE) & (age <= 2 * STALE)).tolist()
    assert np.isfinite(sel.positions).all()  # the dropped inf-aged row is not moved by inf * v
    assert not np.shares_memory(sel.positions, pos)


def test_obstacle_selection_keeps_order_and_dead_reckons() -> None:
    rows = np.array([[0.0, 0.0, 1.0, -1.0, 0.2], [1.0, 1.0, 0.5, 0.0, 0.3], [2.0, 2.0, 0.0, 0.0, 0.1]])
    age = np.array([0.1, 1.5, above(EXPIRY)])
    sel = freshness.select_obstacles(rows, age, OBSTACLE_STALE, EXPIRY)
    assert sel.kept.tolist() == [True, True, False]
    # every kept sample carried to the tick by its age, the fresh one (0.1 s) as the stale one (1.5 s)
    assert sel.rows.tolist() == [[0.0 + 1.0 * 0.1, 0.0 - 1.0 * 0.1, 1.0, -1.0, 0.2],
                                 [1.0 + 0.5 * 1.5, 1.0 + 0.0 * 1.5, 0.5, 0.0, 0.3]]
    assert sel.dr_age_s.tolist() == [0.1, 1.5]
    assert sel.status.tolist() == [freshness.FRESH, freshness.DEAD_RECKONED, freshness.DROPPED]
    assert rows[1, 0] == 1.0  # the input is left alone


def test_empty_inputs() -> None:
    sel = freshness.select_states(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), STALE)
    assert sel.status.shape == (0,) and sel.positions.shape == (0, 2) and sel.usable.shape == (0,)
    obs = freshness.select_obstacles(np.zeros((0, 5)), np.zeros(0), OBSTACLE_STALE, EXPIRY)
    assert obs.rows.shape == (0, 5) and obs.dr_age_s.shape == (0,) and obs.kept.shape == (0,)


# ----------------------------------------------------------------------------- daemon and check agree
NOW = 1000.0
JUST = 2.0**-30  # above a boundary by a step that NOW - age keeps exactly
STATE_AGES = {1: 0.0, 2: 0.2, 3: STALE, 4: 0.7, 5: 2 * STALE, 6: 2 * STALE + JUST, 7: 5.0}
OBSTACLE_AGES = {"a": 0.1, "b": OBSTACLE_STALE, "c": 1.3, "d": EXPIRY, "e": EXPIRY + JUST}


def _inputs(target_age: float) -> list[tuple[str, str, bytes, float]]:
    """(kind, key, payload, receipt time) of the synthetic inputs, receipts as seen at NOW."""
    keys = Keys("test/freshness")
    rng = np.random.default_rng(3)
    out = []
    for i, age in STATE_AGES.items():
        x, y, vx, vy = rng.uniform(-2, 2, 4).tolist()
        out.append((KIND_STATE, keys.state(i), wire.encode(wire.UavState(t=50.0 + i, id=i, x=x, y=y, vx=vx, vy=vy)),
                    NOW - age))
    for name, age in OBSTACLE_AGES.items():
        x, y, vx, vy = rng.uniform(-2, 2, 4).tolist()
        out.append((KIND_OBSTACLE, keys.obstacle(name), wire.encode(wire.ObstacleState(
            t=60.0, name=name, x=x, y=y, vx=vx, vy=vy, radius=0.2)), NOW - age))
    out.append((KIND_TARGET, keys.target, wire.encode(wire.Target(t=70.0, x=3.0, y=1.0, vx=0.2, vy=0.0)),
                NOW - target_age))
    return sorted(out, key=lambda x: x[3])  # in order of receipt, as a log has them


@pytest.mark.parametrize("target_age", [0.3, TARGET_STALE, TARGET_STALE + JUST])
def test_daemon_and_check_select_and_dead_reckon_the_same_rows(tmp_path: Path, target_age: float) -> None:
    sc = load_scenario("paper-4.2a")
    sc = msgspec.structs.replace(
        sc, zenoh=msgspec.structs.replace(sc.zenoh, prefix="test/freshness"),
        guidance=msgspec.structs.replace(sc.guidance, stale_s=STALE, target_stale_s=TARGET_STALE,
                                         obstacle_stale_s=OBSTACLE_STALE, obstacle_expiry_s=EXPIRY))
    inputs = _inputs(target_age)

    # The daemon: no session is needed to compute (only start() and publishing use one).
    daemon = GuidanceDaemon(sc, session=None, clock=lambda: NOW, wall_clock=lambda: 0.0)  # type: ignore[arg-type]
    for kind, key, payload, rx in inputs:
        daemon.inputs.offer(kind, key, payload, rx=rx)
    r = daemon.compute()

    # check, on a log whose receive times are the daemon's receipts.
    path = tmp_path / "synthetic.mcap"
    w = RunLogWriter(path, sc.prefix, {"source": "test"})
    for _, key, payload, rx in inputs:
        w.write(key, payload, rx)
    w.close()
    ids, q, target_row, obstacles = _inputs_at(NOW, _collect(read_run_log(path)), sc.guidance)

    # the same rows, in the same order: 6 and 7 are dropped (not guided) but stay stationary neighbours (GHOST_S)
    assert r.law_ids.tolist() == ids and sorted(ids) == [1, 2, 3, 4, 5, 6, 7]
    assert sorted(r.ids.tolist()) == [1, 2, 3, 4, 5] or r.reason
    assert sorted(r.extrapolated_ids.tolist()) == [4, 5]
    np.testing.assert_array_equal(r.positions, q)  # bit for bit, dead-reckoned rows included
    # The daemon keeps obstacles in the order first heard, check by name: compare them by name.
    by_name = np.argsort(r.obstacle_names)
    assert sorted(r.obstacle_names) == ["a", "b", "c", "d"]
    np.testing.assert_array_equal(r.obstacles[by_name], obstacles)
    quantum = [round(a / 1e-4) * 1e-4 for a in (0.1, OBSTACLE_STALE, NOW - (NOW - 1.3), EXPIRY)]  # AGE_QUANTUM_S
    assert np.asarray(r.obstacle_age_s)[by_name].tolist() == quantum  # every obstacle carried by its age
    held = target_age > TARGET_STALE
    assert (target_row is None) == held == bool(r.reason) == (r.target is None)
    if not held:
        np.testing.assert_array_equal(r.target, target_row)
