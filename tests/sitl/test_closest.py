"""The stand-in's closest approach: the smallest true distance between two airborne vehicles."""

import math

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from sitl import closest
from sitl.closest import ClosestApproach


def test_before_two_are_airborne_there_is_none():
    c = ClosestApproach([1, 2, 3])
    c.update(np.zeros((3, 3)), np.array([True, False, False]), 1.0)
    assert c.pair is None and c.text() == "closest -"


@pytest.mark.parametrize("n", [5, closest.DENSE_MAX + 40])  # every pair, and the KD-tree
def test_the_smallest_distance_when_and_which_over_ticks(n):
    rng = np.random.default_rng(n)
    ids = list(range(101, 101 + n))
    c = ClosestApproach(ids)
    best, when, pair = math.inf, None, None
    for k in range(30):
        pos = rng.uniform(-30, 30, (n, 3))
        air = rng.random(n) > 0.2
        c.update(pos, air, 0.01 * k)
        idx = np.flatnonzero(air)
        d = pdist(pos[idx])
        if d.min() < best:
            best, when = float(d.min()), 0.01 * k
            a, b = np.triu_indices(idx.size, 1)
            m = int(np.argmin(d))
            pair = tuple(sorted((ids[idx[a[m]]], ids[idx[b[m]]])))
    assert c.distance_m == pytest.approx(best, rel=1e-12) and c.at_s == when and c.pair == pair
    assert c.text() == f"closest {best:.3f} m (uav {pair[0]}-{pair[1]} at t={when:.1f}s)"


def test_grounded_vehicles_do_not_count():
    c = ClosestApproach([1, 2, 3])
    pos = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [5.0, 0.0, -10.0]])
    c.update(pos, np.array([False, True, True]), 2.0)  # 1 and 2 are 0.1 m apart, but 1 is on the ground
    assert c.pair == (2, 3) and c.distance_m == pytest.approx(math.hypot(4.9, 10.0))


def test_the_last_report_in_a_stand_in_log_is_read_back(tmp_path):
    c = ClosestApproach([4, 9])
    c.update(np.array([[0.0, 0.0, -5.0], [0.0, 1.25, -5.0]]), np.array([True, True]), 12.34)
    log = tmp_path / "sitl.log"
    log.write_text(f"sitl: t=1.0s closest -\nsitl: t=5.0s closest 3.000 m (uav 1-2 at t=1.0s)\n"
                   f"sitl: stopped; t=20.0s malformed 0 {c.text()} signed: unsigned-rejected 0\n")
    got = closest.closest_from_log(log)
    assert got == {"distance_m": 1.25, "pair": [4, 9], "at_sim_s": 12.3}
    assert closest.closest_from_log(tmp_path / "none.log") is None
