"""Staleness after faults: samples a queue held back, clocks that jump, the settle after a gap.

The rule (guidance.daemon.freshness.QueueLateness) is pure; the daemon applies it to every
input over real Zenoh sessions on loopback (a router in this process), with its receiver
clock moved by the test and the senders' stamps chosen by it: a partition that heals
within the Zenoh lease delivers queued samples seconds late (measured across two network
namespaces, docs/faults.md), and a sender's clock may be off or jump (docs/daemon.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from guidance.contracts.keys import Keys
from guidance.daemon.freshness import GHOST_S, QueueLateness, neighbour_ghosts, resume_hold_reason, select_states
from guidance.daemon.service import GuidanceDaemon
from tests.guidance.daemon.test_daemon import (  # the daemon tests' real-Zenoh fixtures and helpers
    Collector,
    SettableClock,
    World,
    endpoint,  # noqa: F401 - a fixture
    received,
    scenario_for_test,
    sessions,  # noqa: F401 - a fixture
    wait_subscribed,
)
from tests.support.wait import expect_within

OFFSET = 1.7e9  # the senders' wall clock against the receiver's monotonic one: cancels in the rule


def test_a_steady_stream_is_never_late_whatever_the_clock_offset() -> None:
    q = QueueLateness()
    rng = np.random.default_rng(1)
    lates = [q.lateness("k", rx, rx + OFFSET - 0.003 - 0.002 * rng.random()) for rx in np.arange(0, 10, 0.05)]
    assert max(lates) <= 0.002 + 1e-9  # only the delivery jitter


def test_a_backlog_delivered_in_a_burst_is_as_late_as_the_queue_held_it() -> None:
    q = QueueLateness()
    for rx in np.arange(0.0, 5.0, 0.05):  # live: delivered 3 ms after the stamp
        assert q.lateness("k", rx, rx + OFFSET - 0.003) == pytest.approx(0.0, abs=1e-6)
    # the link is cut at 5.0 and heals at 9.0: the queue's samples (stamps 5.0..9.0) all arrive at 9.0..9.1
    stamps = np.arange(5.0, 9.0, 0.05)
    burst = [q.lateness("k", 9.0 + 0.1 * k / stamps.size, s + OFFSET) for k, s in enumerate(stamps)]
    assert burst[0] == pytest.approx(3.997, abs=1e-3)  # the oldest: held 4 s, less the 3 ms the live ones take
    assert all(b > 0.04 for b in burst[:-1]) and np.all(np.diff(burst) < 0)  # each newer one less late
    assert q.lateness("k", 9.2, 9.2 + OFFSET - 0.003) == pytest.approx(0.0, abs=1e-6)  # live again


def test_sender_clock_steps_do_not_make_samples_late() -> None:
    q = QueueLateness()
    for rx in np.arange(0.0, 1.0, 0.05):
        q.lateness("k", rx, rx + OFFSET)
    # stepped an hour ahead: d falls, the baseline follows at once
    assert q.lateness("k", 1.0, 1.0 + OFFSET + 3600.0) == 0.0
    assert q.lateness("k", 1.05, 1.05 + OFFSET + 3600.0) == pytest.approx(0.0, abs=1e-6)
    # stepped back two hours: the stamp goes backwards, the key starts again
    assert q.lateness("k", 1.1, 1.1 + OFFSET - 3600.0) == 0.0 and q.resets == 1
    assert q.lateness("k", 1.15, 1.15 + OFFSET - 3600.0) == pytest.approx(0.0, abs=1e-6)
    # keys are independent; non-finite stamps count nothing
    assert q.lateness("other", 1.2, 5.0) == 0.0 and q.lateness("k", 1.2, float("nan")) == 0.0


def test_a_dropped_uav_stays_a_stationary_neighbour_for_ghost_s() -> None:
    pos, vel = np.array([[0.0, 0.0], [5.0, 0.0], [9.0, 0.0]]), np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    age = np.array([0.1, 3.0, GHOST_S + 1.0])  # fresh; dropped 3 s ago; dropped too long ago
    sel = select_states(pos, vel, age, 0.5)
    ghost, q, dr_age = neighbour_ghosts(pos, vel, age, sel, 0.5)
    assert ghost.tolist() == [False, True, False]
    np.testing.assert_allclose(q[1], [5.0, 2.0])  # frozen at its state dead-reckoned to 2 stale_s
    assert dr_age.tolist() == [0.1, 1.0, 1.0] and q[0].tolist() == [0.1, 0.0]  # the fresh one: carried by its age


def test_resume_hold_reason() -> None:
    assert resume_hold_reason(None, 0.5) == ""
    assert "settling for 0.5 s" in resume_hold_reason(0.1, 0.5)
    assert resume_hold_reason(0.5, 0.5) == ""


def test_daemon_judges_a_late_backlog_by_its_age_and_a_clock_jump_as_fresh(sessions) -> None:  # noqa: F811
    """Receipt time alone would take a sample the router queued 3 s as fresh: the daemon drops it. A sender's
    clock stepped an hour either way changes nothing: staleness stays judged on receipt."""
    sc = scenario_for_test(stale_s=0.5, target_stale_s=100.0)
    net = sessions()
    clock = SettableClock(1000.0)
    stamp = [OFFSET + 1000.0]
    world = World(net, Keys(sc.prefix), stamp=lambda: stamp[0])
    pos, vel = np.array([[0.0, 0.0], [3.0, 0.0]]), np.zeros((2, 2))
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d)

        def send(t_rx: float, t_stamp: float, ids=(1, 2)) -> None:
            n0 = received(d)
            clock.t, stamp[0] = t_rx, OFFSET + t_stamp
            world.states(list(ids), pos[[i - 1 for i in ids]], vel[[i - 1 for i in ids]])
            world.target(5.0, 5.0, 0.0, 0.0)
            expect_within(lambda: received(d) == n0 + len(ids) + 1, what="the samples")

        for k in range(5):  # live, 3 ms from stamp to receipt
            send(1000.0 + 0.1 * k, 1000.0 + 0.1 * k - 0.003)
        clock.t = 1000.45
        assert d.tick_once().law_ids.tolist() == [1, 2]
        # UAV 2's next sample comes out of a queue 3 s late (stamped 1001.0, received 1004.0); UAV 1's is live
        send(1004.0, 1004.0 - 0.003, ids=(1,))
        send(1004.0, 1001.0, ids=(2,))
        clock.t = 1004.05
        r = d.tick_once()
        assert r.ids.tolist() == [1]  # 2 is 3 s old by the rule: dropped (not guided), not used as fresh
        assert d.metrics()["late"] >= 1 and d.metrics()["late_max_s"] == pytest.approx(2.997, abs=0.01)
        # the senders' clock steps an hour ahead, then two hours back: every sample is fresh on receipt
        send(1004.1, 1004.1 + 3600.0)
        clock.t = 1004.15
        assert d.tick_once().law_ids.tolist() == [1, 2]
        send(1004.2, 1004.2 - 3600.0)
        clock.t = 1004.25
        r = d.tick_once()
        assert r.law_ids.tolist() == [1, 2] and r.reason == ""
        assert np.all(r.state_age_s < 0.1)


def test_after_a_target_gap_the_daemon_holds_until_the_swarm_is_heard_again(sessions) -> None:  # noqa: F811
    sc = scenario_for_test(stale_s=0.5, target_stale_s=1.0)
    net = sessions()
    clock = SettableClock(1000.0)
    world = World(net, Keys(sc.prefix), stamp=lambda: clock.t + OFFSET)
    out = Collector(net, world.k)
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)

        def send(t: float) -> None:
            n0 = received(d)
            clock.t = t
            world.states([1, 2], pos, np.zeros((2, 2)))
            world.target(5.0, 5.0, 0.0, 0.0)
            expect_within(lambda: received(d) == n0 + 3, what="the samples")

        send(1000.0)
        clock.t = 1000.05
        assert d.tick_once().reason == ""  # guided
        clock.t = 1001.2  # the target is 1.2 s old: hold
        assert d.tick_once().reason.startswith("target stale")
        send(1003.0)  # back after the gap: hold for stale_s more, then guide
        r = d.tick_once()
        assert r.reason.startswith("inputs back after a gap") and np.all(r.setpoints == 0.0)
        send(1003.3)
        assert d.tick_once().reason.startswith("inputs back after a gap")
        send(1003.55)
        r = d.tick_once()
        assert r.reason == "" and r.law_ids.tolist() == [1, 2] and np.any(r.setpoints != 0.0)
        expect_within(lambda: out.latest.get(1) is not None and out.latest[1].branch != "hold", what="guidance")
