"""The guidance daemon in-process, over real Zenoh sessions on loopback.

A router is opened in this process on a free port; the daemon and a "network" session
(standing in for bridges and the world) connect to it as clients. The daemon's receiver
clock is a settable clock, so staleness is tested without sleeping through timeouts.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid

import msgspec
import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from guidance import law, modes
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.daemon import freshness
from guidance.daemon.service import GuidanceDaemon
from guidance.daemon.shards import ClaimConflict, format_uav_spec, parse_uav_spec
from guidance.runtime.zenoh_session import build_config
from tests.support.router import router
from tests.support.wait import expect_within


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def endpoint():
    with router() as ep:
        yield ep


@pytest.fixture
def sessions(endpoint):
    opened: list[zenoh.Session] = []

    def open_one() -> zenoh.Session:
        s = zenoh.open(build_config("client", [endpoint], []))
        opened.append(s)
        return s

    yield open_one
    for s in reversed(opened):
        s.close()


class SettableClock:
    """The daemon's receiver clock, moved by the test."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def scenario_for_test(**guidance: float):
    sc = load_scenario("paper-4.2a")
    prefix = f"test/{uuid.uuid4().hex[:12]}"
    return msgspec.structs.replace(
        sc, zenoh=msgspec.structs.replace(sc.zenoh, prefix=prefix),
        guidance=msgspec.structs.replace(sc.guidance, **guidance))



class Collector:
    """Latest setpoint per UAV id (decoded with wire.decode), plus every batch."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.latest: dict[int, wire.Setpoint] = {}
        self.count = 0
        self.batches: list[wire.SetpointBatch] = []
        self._subs = [session.declare_subscriber(keys.setpoint("*"), self._on),
                      session.declare_subscriber(keys.setpoint_batch("*"), self._on_batch)]

    def _on(self, sample: zenoh.Sample) -> None:
        sp = wire.decode(sample.payload.to_bytes(), wire.Setpoint)
        assert str(sample.encoding) == wire.encoding_of(wire.Setpoint)
        self.latest[sp.id] = sp
        self.count += 1

    def _on_batch(self, sample: zenoh.Sample) -> None:
        self.batches.append(wire.decode(sample.payload.to_bytes(), wire.SetpointBatch))

    def wait_tick(self, t: float, ids, timeout_s: float = 5.0) -> dict[int, wire.Setpoint]:
        expect_within(lambda: all(i in self.latest and self.latest[i].t == t for i in ids), timeout_s,
                   f"setpoints of tick {t} for {len(list(ids))} UAVs")
        return {i: self.latest[i] for i in ids}


class World:
    """Publishes states, the target and obstacles as bridges and the world would."""

    def __init__(self, session: zenoh.Session, keys: Keys, stamp=time.time) -> None:  # noqa: ANN001
        """stamp: the senders' clock (Unix s); a test that moves the daemon's clock moves this one with it,
        or the daemon sees samples a queue held back (freshness.QueueLateness)."""
        self.s = session
        self.k = keys
        self.stamp = stamp

    def states(self, ids, pos, vel) -> None:
        for i, p, v in zip(ids, np.asarray(pos).tolist(), np.asarray(vel).tolist()):
            self.s.put(self.k.state(i), wire.encode(wire.UavState(t=self.stamp(), id=int(i), x=p[0], y=p[1], vx=v[0], vy=v[1])),
                       encoding=wire.encoding_of(wire.UavState))

    def target(self, x, y, vx, vy) -> None:
        self.s.put(self.k.target, wire.encode(wire.Target(t=self.stamp(), x=x, y=y, vx=vx, vy=vy)))

    def obstacle(self, name, x, y, vx, vy, radius) -> None:
        self.s.put(self.k.obstacle(name), wire.encode(wire.ObstacleState(t=self.stamp(), name=name, x=x, y=y, vx=vx, vy=vy, radius=radius)))


def wait_subscribed(net: zenoh.Session, *daemons: GuidanceDaemon, out: Collector | None = None) -> None:
    """Wait (bounded) until inputs put on ``net`` reach every daemon: a put races a declaration in flight.

    A daemon declares its liveliness token after its subscribers, on the same link: once the
    router answers with the token it has the subscribers; then ``net`` must see them too.
    With ``out``, also until each daemon's session sees the collector's subscribers, or the
    setpoints of a first tick_once can be published before they are known, and lost.
    """
    for d in daemons:
        if out is not None:
            _expect_subscribers(d.session, (d.keys.setpoint("0"), d.keys.setpoint_batch("x")), "the collector's")
        token = d.keys.alive_guidance(d.shard)
        expect_within(lambda: any(r.ok is not None for r in net.liveliness().get(token, timeout=1.0)),
                   what=f"the router to know {token}")
        _expect_subscribers(net, (d.keys.state("0"), d.keys.state_batch("x"), d.keys.target, d.keys.obstacle("x"),
                                  d.keys.world), "a")


def _expect_subscribers(session: zenoh.Session, keys, whose: str) -> None:  # noqa: ANN001
    """Wait (bounded) until ``session`` knows a subscriber on each of ``keys``."""
    for key in keys:
        p = session.declare_publisher(key)
        try:
            expect_within(lambda: p.matching_status.matching, what=f"{whose} subscriber on {key}")
        finally:
            p.undeclare()


def received(d: GuidanceDaemon) -> int:
    return sum(d.inputs.counters()["received"].values())


def swarm(n: int, seed: int = 0, box: float = 3.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-box / 2, box / 2, size=(n, 2)), rng.uniform(-0.5, 0.5, size=(n, 2))


# ----------------------------------------------------------------------------- specs
def test_uav_spec_parses_ranges_and_ids():
    assert parse_uav_spec("1-5,60") == [1, 2, 3, 4, 5, 60]
    assert parse_uav_spec("7, 3-4,3") == [3, 4, 7]
    for bad in ("", "a", "5-3", "-1", "1,,2", "1-2-3"):
        with pytest.raises(ValueError):
            parse_uav_spec(bad)


@given(st.sets(st.integers(0, 500), min_size=1, max_size=60))
def test_uav_spec_round_trips(ids):
    assert parse_uav_spec(format_uav_spec(ids)) == sorted(ids)


# ----------------------------------------------------------------------------- the law over Zenoh
def test_setpoints_over_zenoh_equal_the_law(sessions):
    sc = scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    world, out = World(net, keys), Collector(net, keys)
    clock = SettableClock()
    with GuidanceDaemon(sc, sessions(), clock=clock, publish="both", claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)
        ids = list(range(1, 41))
        pos, vel = swarm(40)
        obstacles = np.array([[0.4, 0.1, -1.1, 0.0, 0.2], [-0.6, 0.9, 0.0, 0.3, 0.35]])
        world.states(ids, pos, vel)
        world.target(-1.0, 0.2, 0.0, 1.0)
        for name, row in zip(("a", "b"), obstacles.tolist()):
            world.obstacle(name, *row)
        expect_within(lambda: received(d) == 43, what="all inputs")
        clock.t += 0.03
        r = d.tick_once()
        # Every state is carried to the tick by its age (0.03 s here), recorded per row for check.
        assert r.law_ids.tolist() == ids and np.allclose(r.law_age_s, 0.03, atol=1e-4) and not r.law_extrapolated.any()
        q = freshness.dead_reckon(pos, vel, r.law_age_s, np.ones(len(ids), dtype=bool))
        # and so is every obstacle (by the same 0.03 s)
        assert np.allclose(r.obstacle_age_s, 0.03, atol=1e-4)
        obstacles[:, 0:2] = freshness.dead_reckon(obstacles[:, 0:2], obstacles[:, 2:4], np.asarray(r.obstacle_age_s),
                                                  np.ones(2, dtype=bool))
        expected = law.evaluate(q, np.array([-1.0, 0.2]), np.array([0.0, 1.0]), obstacles, sc.law_params)
        # Non-vacuous: both branches occur and an obstacle is within its band for someone.
        assert set(expected.branch.tolist()) == {0, 1} and expected.obstacle_active.any()
        got = out.wait_tick(r.t, ids)
        for k, i in enumerate(ids):
            assert (got[i].vx, got[i].vy) == tuple(expected.setpoints[k].tolist())
            assert got[i].branch == law.BRANCH_NAMES[expected.branch[k]]
            assert got[i].input_age_s == pytest.approx(0.03, abs=0.02)
            assert got[i].reason == ""
        expect_within(lambda: any(b.t == r.t for b in out.batches), what="the batch")
        batch = next(b for b in out.batches if b.t == r.t)
        assert batch.ids == ids
        np.testing.assert_array_equal(np.c_[batch.vx, batch.vy], expected.setpoints)
        np.testing.assert_array_equal(batch.branch, expected.branch)
        assert batch.slot == [] and all(got[i].slot == -1 for i in ids)  # mode "paper": no slots, either way


def test_shard_uses_neighbours_outside_it_and_batched_states(sessions):
    sc = scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    out = Collector(net, keys)
    clock = SettableClock()
    with GuidanceDaemon(sc, sessions(), uav_ids=[1, 2], clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)
        # UAV 3 (not in the shard) is 0.1 m from UAV 2: it must push UAV 2 away.
        pos = np.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.1]])
        net.put(keys.state_batch("bridge-a"), wire.encode(wire.StateBatch(
            t=time.time(), ids=[1, 2, 3], x=pos[:, 0].tolist(), y=pos[:, 1].tolist(), z=[0.0] * 3,
            vx=[0.0] * 3, vy=[0.0] * 3, vz=[0.0] * 3)))
        World(net, keys).target(3.0, 0.0, 0.0, 0.0)
        expect_within(lambda: received(d) == 2, what="batch and target")
        r = d.tick_once()
        expected = law.evaluate(pos, np.array([3.0, 0.0]), np.zeros(2), np.zeros((0, 5)), sc.law_params)
        assert r.ids.tolist() == [1, 2]
        assert expected.branch[1] == law.REPELLING
        got = out.wait_tick(r.t, [1, 2])
        assert got[2].branch == "repelling" and (got[2].vx, got[2].vy) == tuple(expected.setpoints[1].tolist())
        assert (got[1].vx, got[1].vy) == tuple(expected.setpoints[0].tolist())
        time.sleep(0.1)
        assert 3 not in out.latest  # not this shard's


# ----------------------------------------------------------------------------- staleness
def test_stale_uav_is_extrapolated_then_dropped_loudly(sessions, caplog):
    sc = scenario_for_test(stale_s=0.5, target_stale_s=100.0)
    keys = Keys(sc.prefix)
    net = sessions()
    clock = SettableClock(1000.0)
    world = World(net, keys, stamp=lambda: clock.t + 1.7e9)  # the senders' clock runs with the daemon's
    token = net.liveliness().declare_token(keys.alive_uav(1))  # UAV 1's link is up...
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d)
        expect_within(lambda: "1" in d.alive_uavs, what="UAV 1's liveliness token")
        pos = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
        vel = np.array([[1.0, 0.5], [0.0, 0.0], [0.0, 0.0]])
        world.states([1, 2, 3], pos, vel)
        world.target(5.0, 5.0, 0.0, 0.0)
        expect_within(lambda: received(d) == 4, what="inputs at t=1000")
        tgt = (np.array([5.0, 5.0]), np.zeros(2))

        clock.t = 1000.4  # all fresh: carried to the tick by their age, 0.4 s
        r = d.tick_once()
        np.testing.assert_allclose(r.positions, pos + vel * 0.4, rtol=0, atol=1e-12)
        assert r.extrapolated_ids.tolist() == []  # none stale
        # ...then only UAVs 2 and 3 keep reporting.
        clock.t = 1000.6
        world.states([2, 3], pos[1:], vel[1:])
        expect_within(lambda: received(d) == 6, what="fresh states of 2 and 3")
        clock.t = 1000.8  # UAV 1 is 0.8 s old (stale): dead-reckoned q + v * age, and logged
        with caplog.at_level(logging.WARNING, logger="guidance.daemon"):
            r = d.tick_once()
        moved = pos + vel * 0.2  # 2 and 3: 0.2 s old (at rest here)
        moved[0] = pos[0] + vel[0] * 0.8
        np.testing.assert_allclose(r.positions, moved, rtol=0, atol=1e-12)
        assert r.extrapolated_ids.tolist() == [1]
        np.testing.assert_array_equal(r.setpoints, law.evaluate(r.positions, *tgt, np.zeros((0, 5)), sc.law_params).setpoints)
        assert any("UAV 1" in m and "extrapolating" in m for m in caplog.messages)

        clock.t = 1001.05  # 1.05 s > 2 x stale_s: dropped, with its liveliness in the log
        with caplog.at_level(logging.ERROR, logger="guidance.daemon"):
            r = d.tick_once()
        # no longer guided, but still a neighbour, frozen where its state dead-reckoned to 2 x stale_s puts it
        assert r.law_ids.tolist() == [1, 2, 3] and r.ids.tolist() == [2, 3]
        np.testing.assert_allclose(r.positions[0], pos[0] + vel[0] * 1.0, rtol=0, atol=1e-12)
        assert any("UAV 1" in m and "DROPPED" in m and "still present" in m for m in caplog.messages)
        assert d.metrics()["uavs_dropped"] == 1 and d.metrics()["uavs_live"] == 2
        token.undeclare()
        expect_within(lambda: "1" not in d.alive_uavs, what="UAV 1's token to go")
        assert "absent" in d._liveliness_text(1)
        # It comes back with a fresh state.
        world.states([1, 2, 3], pos, vel)
        expect_within(lambda: received(d) == 9, what="UAV 1 back")
        clock.t = 1001.1
        assert d.tick_once().law_ids.tolist() == [1, 2, 3]


def test_stale_target_means_hold_with_a_reason(sessions):
    sc = scenario_for_test(stale_s=100.0, target_stale_s=1.0)
    keys = Keys(sc.prefix)
    net = sessions()
    world, out = World(net, keys), Collector(net, keys)
    clock = SettableClock(1000.0)
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)
        pos, vel = swarm(5, seed=3)
        world.states([1, 2, 3, 4, 5], pos, vel)
        expect_within(lambda: received(d) == 5, what="states")
        r = d.tick_once()  # no target yet
        got = out.wait_tick(r.t, [1, 2, 3, 4, 5])
        assert all(sp.branch == "hold" and sp.vx == 0.0 and sp.vy == 0.0 and "no target" in sp.reason for sp in got.values())
        world.target(1.0, 1.0, 0.5, 0.0)
        expect_within(lambda: received(d) == 6, what="target")
        clock.t = 1000.9
        r = d.tick_once()
        got = out.wait_tick(r.t, [1, 2, 3, 4, 5])
        assert all(sp.branch in ("tracking", "repelling") for sp in got.values())
        assert any(sp.vx != 0.0 for sp in got.values())
        clock.t = 1001.2  # the target is 1.2 s old
        r = d.tick_once()
        got = out.wait_tick(r.t, [1, 2, 3, 4, 5])
        assert all(sp.branch == "hold" and (sp.vx, sp.vy) == (0.0, 0.0) and "target stale" in sp.reason
                   for sp in got.values())
        assert d.metrics()["hold_reason"].startswith("target stale")


def test_stale_obstacle_is_extrapolated_then_removed(sessions):
    sc = scenario_for_test(stale_s=100.0, target_stale_s=100.0, obstacle_stale_s=0.5, obstacle_expiry_s=2.0)
    keys = Keys(sc.prefix)
    net = sessions()
    world = World(net, keys)
    clock = SettableClock(1000.0)
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d)
        pos = np.array([[0.0, 0.0], [1.0, 0.0]])
        world.states([1, 2], pos, np.zeros((2, 2)))
        world.target(3.0, 0.0, 0.0, 0.0)
        world.obstacle("rock", 0.5, 0.3, -1.0, 0.25, 0.1)
        expect_within(lambda: received(d) == 4, what="inputs")
        clock.t = 1000.3  # fresh (0.3 s): carried to the tick by its age, as a UAV state is
        np.testing.assert_allclose(d.tick_once().obstacles, [[0.2, 0.375, -1.0, 0.25, 0.1]], rtol=0, atol=1e-12)
        clock.t = 1001.0  # 1.0 s > obstacle_stale_s: still dead-reckoned (DEAD_RECKONED)
        r = d.tick_once()
        np.testing.assert_allclose(r.obstacles, [[-0.5, 0.55, -1.0, 0.25, 0.1]], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(
            r.setpoints, law.evaluate(pos, np.array([3.0, 0.0]), np.zeros(2), r.obstacles, sc.law_params).setpoints)
        clock.t = 1002.01  # past the expiry: removed
        r = d.tick_once()
        assert r.obstacles.shape == (0, 5)
        assert d.metrics()["obstacles"] == 0


# ----------------------------------------------------------------------------- shards
def _one_daemon_tick(sc, sessions, net, out, clock, ids, publish_inputs) -> dict:
    """One daemon over every UAV: its first tick on the published inputs (60 states, target, obstacle), as received."""
    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as one:
        wait_subscribed(net, one, out=out)
        publish_inputs()
        expect_within(lambda: received(one) == 62, what="inputs at the single daemon")
        r = one.tick_once()
        return out.wait_tick(r.t, ids)


def test_two_shards_give_the_same_setpoints_as_one_daemon(sessions):
    sc = scenario_for_test(stale_s=100.0, target_stale_s=100.0, obstacle_stale_s=100.0, obstacle_expiry_s=100.0)
    keys = Keys(sc.prefix)
    net = sessions()
    world, out = World(net, keys), Collector(net, keys)
    ids = list(range(1, 61))
    pos, vel = swarm(60, seed=7, box=3.5)
    clock = SettableClock(1000.0)

    def publish_inputs() -> None:
        world.states(ids, pos, vel)
        world.target(2.0, -1.0, 0.3, 0.3)
        world.obstacle("o", 0.0, 0.0, 0.5, 0.0, 0.3)

    single = _one_daemon_tick(sc, sessions, net, out, clock, ids, publish_inputs)
    assert {sp.branch for sp in single.values()} == {"tracking", "repelling"}
    # Stateless: the shards, started afresh on the same inputs, compute the same thing.
    a = GuidanceDaemon(sc, sessions(), uav_ids=range(1, 31), clock=clock, claim_timeout_s=0.2)
    b = GuidanceDaemon(sc, sessions(), uav_ids=range(31, 61), shard="upper", clock=clock, claim_timeout_s=0.2)
    with a, b:
        wait_subscribed(net, a, b, out=out)
        publish_inputs()  # again, for the newcomers: the network keeps no history
        expect_within(lambda: received(a) == 62 and received(b) == 62, what="inputs at both shards")
        ra, rb = a.tick_once(t=5.0), b.tick_once(t=5.0)
        assert ra.ids.tolist() == list(range(1, 31)) and rb.ids.tolist() == list(range(31, 61))
        sharded = out.wait_tick(5.0, ids)
    for i in ids:
        assert (sharded[i].vx, sharded[i].vy, sharded[i].branch, sharded[i].slot) == \
            (single[i].vx, single[i].vy, single[i].branch, single[i].slot)


def test_a_duplicate_claim_is_refused(sessions):
    sc = scenario_for_test()
    with GuidanceDaemon(sc, sessions(), uav_ids=range(1, 11), shard="first", claim_timeout_s=0.3):
        late = GuidanceDaemon(sc, sessions(), uav_ids=[5, 12, 13, 10], claim_timeout_s=2.0)
        with pytest.raises(ClaimConflict, match=r"shard 'first'.*on UAVs 5,10"):
            late.start()
        late.close()
        everyone = GuidanceDaemon(sc, sessions(), claim_timeout_s=2.0)  # "all" overlaps everything
        with pytest.raises(ClaimConflict, match="first"):
            everyone.start()
        everyone.close()
        same_name = GuidanceDaemon(sc, sessions(), uav_ids=[20], shard="first", claim_timeout_s=2.0)
        with pytest.raises(ClaimConflict, match="the shard name"):
            same_name.start()
        same_name.close()
        with GuidanceDaemon(sc, sessions(), uav_ids=range(11, 21), claim_timeout_s=2.0) as disjoint:
            assert {c.shard for c in disjoint.other_claims()} == {"first"}


# ----------------------------------------------------------------------------- the loop
def test_the_loop_ticks_at_a_fixed_rate_and_publishes_metrics(sessions):
    sc = scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    world = World(net, keys)
    metrics: list[wire.Metrics] = []
    sub = net.declare_subscriber(keys.metrics("guidance", "all"),
                                 lambda s: metrics.append(wire.decode(s.payload.to_bytes(), wire.Metrics)))
    tick_t: list[float] = []
    with GuidanceDaemon(sc, sessions(), rate_hz=40.0, metrics_period_s=0.25, claim_timeout_s=0.2) as d:
        out = net.declare_subscriber(keys.setpoint(1), lambda s: tick_t.append(wire.decode(s.payload.to_bytes(), wire.Setpoint).t))
        stop = threading.Event()
        thread = threading.Thread(target=d.run, args=(stop,), kwargs={"duration_s": 1.5})
        t0 = time.monotonic()
        thread.start()
        # Keep the inputs fresh while it runs.
        while thread.is_alive() and time.monotonic() - t0 < 5:
            world.states([1, 2], [[0.0, 0.0], [1.0, 0.0]], np.zeros((2, 2)))
            world.target(2.0, 2.0, 0.0, 0.0)
            time.sleep(0.02)
        thread.join(timeout=5)
        assert not thread.is_alive()
        out.undeclare()
    sub.undeclare()
    # 1.5 s at 40 Hz is 60 ticks; drift-free scheduling neither adds nor loses any.
    assert 58 <= d.ticks + d.missed_ticks <= 61
    assert d.ticks >= 50
    gaps = np.diff(tick_t)
    assert np.median(gaps) == pytest.approx(0.025, abs=0.004)
    assert len(metrics) >= 3
    v = metrics[-1].values
    assert v["ticks"] > 0 and v["received"]["state"] > 0 and v["branches"]["tracking"] > 0
    assert 0 < v["tick_p50_s"] <= v["tick_p99_s"] < 0.025


def test_an_overrunning_tick_is_counted_and_slots_skipped(sessions):
    sc = scenario_for_test(stale_s=100.0, target_stale_s=100.0)
    keys = Keys(sc.prefix)
    net = sessions()
    # 5000 UAVs at 500 Hz: a tick cannot fit in 2 ms on this machine.
    n = 5000
    pos, vel = swarm(n, seed=1, box=200.0)
    with GuidanceDaemon(sc, sessions(), rate_hz=500.0, publish="batch", claim_timeout_s=0.2) as d:
        wait_subscribed(net, d)
        net.put(keys.state_batch("all"), wire.encode(wire.StateBatch(
            t=time.time(), ids=list(range(n)), x=pos[:, 0].tolist(), y=pos[:, 1].tolist(), z=[0.0] * n,
            vx=vel[:, 0].tolist(), vy=vel[:, 1].tolist(), vz=[0.0] * n)))
        World(net, keys).target(0.0, 0.0, 0.0, 0.0)
        expect_within(lambda: received(d) == 2, what="inputs")
        d.run(threading.Event(), duration_s=0.5)
    assert d.last_counts["own"] == n
    assert d.overruns > 0 and d.missed_ticks > 0
    slow = sorted(d._tick_times)[-3:]
    assert d.ticks + d.missed_ticks == pytest.approx(250, abs=3), (d.ticks, d.missed_ticks, d.overruns, slow)


# ----------------------------------------------------------------------------- the per-tick input record
def test_tick_inputs_name_the_samples_each_tick_used(sessions):
    """wire.TickInputs on inputs/{shard}: the law's UAVs in order, each sample's stamp, the ages dead-reckoned."""
    sc = scenario_for_test(stale_s=0.5, target_stale_s=100.0, obstacle_stale_s=0.5, obstacle_expiry_s=2.0)
    keys = Keys(sc.prefix)
    net = sessions()
    records: list[wire.TickInputs] = []
    encodings: set[str] = set()

    def on_inputs(s: zenoh.Sample) -> None:
        encodings.add(str(s.encoding))
        records.append(wire.decode(s.payload.to_bytes(), wire.TickInputs))

    sub = net.declare_subscriber(keys.tick_inputs("*"), on_inputs)
    clock = SettableClock(1000.0)

    def put_state(i: int, stamp: float, x: float) -> None:
        net.put(keys.state(i), wire.encode(wire.UavState(t=stamp, id=i, x=x, y=0.0, vx=1.0, vy=0.5)))

    def put_batch(stamp: float) -> None:
        ids = list(range(10, 15))
        net.put(keys.state_batch("b"), wire.encode(wire.StateBatch(
            t=stamp, ids=ids, x=[0.3 * i for i in ids], y=[1.0] * 5, z=[0.0] * 5, vx=[0.0] * 5, vy=[0.0] * 5,
            vz=[0.0] * 5)))

    def put_obstacle(name: str, stamp: float) -> None:
        y = 0.5 if name == "a" else -2.0
        net.put(keys.obstacle(name), wire.encode(wire.ObstacleState(t=stamp, name=name, x=0.5, y=y, vx=-1.0, vy=0.0,
                                                                     radius=0.2)))

    with GuidanceDaemon(sc, sessions(), uav_ids=[1, 2, 10], clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d)
        put_state(1, 4000.1, 0.0)
        put_state(2, 4000.2, 2.0)
        expect_within(lambda: received(d) == 2, what="per-UAV states")
        d.tick_once()  # no target yet: holds, and gives UAVs 1 and 2 the first slots
        expect_within(lambda: len(records) == 1, what="the hold tick's record")
        assert records[0].target_t is None and records[0].reason == "no target received yet"
        assert records[0].ids() == [1, 2] and records[0].stamps() == [4000.1, 4000.2]
        put_batch(5000.0)
        net.put(keys.target, wire.encode(wire.Target(t=4001.0, x=5.0, y=5.0, vx=0.0, vy=0.0)))
        put_obstacle("a", 4002.0)
        put_obstacle("b", 4002.5)
        expect_within(lambda: received(d) == 6, what="inputs at t=1000")
        clock.t = 1000.6  # everything again but UAV 1 and obstacle a, with new stamps
        put_state(2, 4010.2, 2.0)
        put_batch(5010.0)
        net.put(keys.target, wire.encode(wire.Target(t=4011.0, x=5.0, y=5.0, vx=0.0, vy=0.0)))
        put_obstacle("b", 4012.5)
        expect_within(lambda: received(d) == 10, what="inputs at t=1000.6")
        clock.t = 1000.8
        r = d.tick_once()
        expect_within(lambda: len(records) == 2, what="the second tick's record")
        rec = records[1]
        assert encodings == {wire.encoding_of(wire.TickInputs)}
        assert rec.t == r.t and rec.shard == d.shard and rec.reason == ""
        assert rec.id_runs == [1, 2, 10, 5]  # slot order: 1, 2 (first heard), then the batch
        assert rec.ids() == r.law_ids.tolist() == [1, 2, 10, 11, 12, 13, 14]
        assert rec.state_t == [4000.1, 4010.2, 5010.0] and rec.state_n == [1, 1, 5]  # one run for the batch
        # every state carried to the tick by its age, one age per run: UAV 1's 0.8 s (stale), the others' 0.2 s
        assert rec.state_age_s == pytest.approx([0.8, 0.2, 0.2], abs=1e-9)
        assert rec.ages() == pytest.approx([0.8] + [0.2] * 6, abs=1e-9)
        assert rec.extrapolated == [1] and rec.extrapolated_age_s == rec.state_age_s[:1]  # the stale one
        assert rec.target_t == 4011.0
        assert rec.obstacles == ["a", "b"] and rec.obstacle_t == [4002.0, 4012.5]
        # both obstacles carried to the tick by their age (rounded to 0.1 ms): a's 0.8 s (stale), b's 0.2 s
        assert rec.obstacle_age_s == pytest.approx([0.8, 0.2], abs=1e-9)
        # The record and the samples it names give the law's inputs exactly.
        a1, a2 = rec.state_age_s[0:2]
        q = np.array([[0.0 + 1.0 * a1, 0.0 + 0.5 * a1], [2.0 + 1.0 * a2, 0.0 + 0.5 * a2]]
                     + [[0.3 * i, 1.0] for i in range(10, 15)])  # the batch is at rest
        np.testing.assert_array_equal(r.positions, q)
        a, b = rec.obstacle_age_s
        np.testing.assert_array_equal(r.obstacles, [[0.5 - 1.0 * a, 0.5, -1.0, 0.0, 0.2],
                                                    [0.5 - 1.0 * b, -2, -1.0, 0.0, 0.2]])
    sub.undeclare()


def test_tick_inputs_can_be_turned_off(sessions):
    sc = scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    got: list[str] = []
    sub = net.declare_subscriber(keys.tick_inputs("*"), lambda s: got.append(str(s.key_expr)))
    out = Collector(net, keys)
    for publish_inputs in (False, True):
        with GuidanceDaemon(sc, sessions(), clock=SettableClock(), publish_inputs=publish_inputs,
                            claim_timeout_s=0.2) as d:
            wait_subscribed(net, d, out=out)
            World(net, keys).states([1], [[0.0, 0.0]], [[0.0, 0.0]])
            expect_within(lambda: received(d) >= 1, what="a state")
            r = d.tick_once()
            out.wait_tick(r.t, [1])
            if publish_inputs:
                expect_within(lambda: got == [keys.tick_inputs(d.shard)], what="the record")
            else:
                time.sleep(0.2)
                assert got == []
    sub.undeclare()


def test_world_clock_held_or_over_means_hold(sessions):
    """While the world holds t = 0 (waiting for every UAV to fly), or after it stopped,
    the daemon commands zero velocity, so an early UAV does not chase the held target."""
    sc = scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    world, out = World(net, keys), Collector(net, keys)
    clock = SettableClock()

    def world_clock(st: float, running: bool) -> None:
        net.put(keys.world, wire.encode(wire.WorldStatus(t=time.time(), st=st, running=running, duration_s=8.0)))

    with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)
        ids = [1, 2, 3]
        pos, vel = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]), np.zeros((3, 2))
        world.states(ids, pos, vel)
        world.target(-1.0, 0.0, 0.0, 1.0)
        world_clock(0.0, False)
        expect_within(lambda: received(d) == 4 and d._world is not None, what="inputs and the world clock")
        r = d.tick_once()
        got = out.wait_tick(r.t, ids)
        assert all((sp.branch, sp.vx, sp.vy) == ("hold", 0.0, 0.0) for sp in got.values())
        assert "not started" in got[1].reason
        world_clock(0.05, True)
        expect_within(lambda: d._world[1].running, what="the clock running")
        r = d.tick_once()
        got = out.wait_tick(r.t, ids)
        expected = law.evaluate(pos, np.array([-1.0, 0.0]), np.array([0.0, 1.0]), None, sc.law_params)
        assert [(got[i].vx, got[i].vy) for i in ids] == [tuple(u) for u in expected.setpoints.tolist()]
        world_clock(8.0, False)
        expect_within(lambda: not d._world[1].running, what="the clock stopped")
        r = d.tick_once()
        got = out.wait_tick(r.t, ids)
        assert all(sp.branch == "hold" for sp in got.values()) and "over" in got[1].reason


def test_mode_slots_puts_the_same_slots_on_the_batch_as_on_the_per_uav_keys(sessions):
    """publish "both" in mode slots: the batch's slot column is each UAV's Setpoint.slot (the mode's); on hold, none."""
    base = scenario_for_test(stale_s=100.0, target_stale_s=0.5, obstacle_stale_s=100.0, obstacle_expiry_s=100.0)
    sc = msgspec.structs.replace(base, law=msgspec.structs.replace(base.law, mode="slots"))
    net, clock, ids, (pos, vel) = sessions(), SettableClock(1000.0), list(range(1, 25)), swarm(24, seed=3, box=3.0)
    world, out = World(net, Keys(sc.prefix)), Collector(net, Keys(sc.prefix))
    with GuidanceDaemon(sc, sessions(), uav_ids=range(1, 21), clock=clock, publish="both", claim_timeout_s=0.2) as d:
        wait_subscribed(net, d, out=out)
        world.states(ids, pos, vel)
        world.target(1.0, -0.5, 0.2, 0.1)
        expect_within(lambda: received(d) == 25, what="states and target")
        r = d.tick_once()
        own = list(range(1, 21))
        got = out.wait_tick(r.t, own)
        expect_within(lambda: any(b.t == r.t for b in out.batches), what="the batch")
        batch = next(b for b in out.batches if b.t == r.t)
        expected = modes.evaluate(pos, np.array([1.0, -0.5]), np.array([0.2, 0.1]), None, sc.law_params, "slots",
                                  **modes.options(sc.law))
        assert batch.ids == own
        assert batch.slot == [got[i].slot for i in own] == expected.slot[:20].tolist()
        assert len(set(batch.slot)) == 20 and min(batch.slot) >= 0  # a slot each (the shard's 20 of the 24)
        # The target goes stale: a hold, no slot on either path.
        clock.t += 1.0
        r = d.tick_once()
        assert r.reason
        got = out.wait_tick(r.t, own)
        expect_within(lambda: any(b.t == r.t for b in out.batches), what="the hold batch")
        held = next(b for b in out.batches if b.t == r.t)
        assert held.branch == [wire.HOLD] * 20 and held.slot == [] and all(got[i].slot == -1 for i in own)


def test_slot_reassign_s_sets_how_often_the_daemon_reassigns(sessions):
    """[law] slot_reassign_s reaches the daemon's SlotAssigner: UAVs that trade places every 0.25 s get their slots
    traded at every tick with a 0.25 s period, and keep them with 1.0 s; the ticks' records say which solved."""
    base = scenario_for_test(stale_s=100.0, target_stale_s=100.0)
    pos, still = swarm(30, seed=5, box=6.0)[0], np.zeros((30, 2))
    ids = list(range(1, 31))
    changes, resolved = {}, {}
    for period in (0.25, 1.0):
        sc = msgspec.structs.replace(base, law=msgspec.structs.replace(base.law, mode="slots", slot_reassign_s=period))
        net, clock = sessions(), SettableClock(1000.0)
        world, out = World(net, Keys(sc.prefix)), Collector(net, Keys(sc.prefix))
        slots, records = [], []
        with GuidanceDaemon(sc, sessions(), clock=clock, claim_timeout_s=0.2) as d:
            wait_subscribed(net, d, out=out)
            world.target(0.5, 0.5, 0.0, 0.0)
            for k in range(5):  # ticks 0.25 s apart; between them the UAVs trade places (k odd: reversed)
                before = received(d)
                world.states(ids, pos[::-1] if k % 2 else pos, still)
                expect_within(lambda: received(d) >= before + 30, what=f"the states of tick {k}")
                r = d.tick_once(t=2000.0 + 0.25 * k)
                got = out.wait_tick(r.t, ids)
                slots.append([got[i].slot for i in ids])
                records.append(d.tick_inputs(r).slot_resolve)
        changes[period] = sum(a != b for a, b in zip(slots, slots[1:]))
        resolved[period] = records
        assert all(min(s) >= 0 and len(set(s)) == 30 for s in slots)
    assert resolved == {0.25: [True] * 5, 1.0: [True, False, False, False, True]}
    assert changes == {0.25: 4, 1.0: 0}  # (at 1.0 s the UAVs are back where they were at 0 s: nothing to trade)


@pytest.mark.parametrize(("mode", "lag"), [("comoving", False), ("slots", False), ("paper", True)])
def test_a_swarm_mode_over_zenoh_equals_the_mode_and_shards_agree(sessions, mode, lag):
    """[law] mode (and the lag option) reach the daemon: setpoints are guidance.modes.evaluate's; shards agree."""
    base = scenario_for_test(stale_s=100.0, target_stale_s=100.0, obstacle_stale_s=100.0, obstacle_expiry_s=100.0)
    lag_keys = {"lag_s": 0.3, "accel_mps2": 2.0} if lag else {}
    sc = msgspec.structs.replace(base, law=msgspec.structs.replace(base.law, mode=mode, **lag_keys))
    keys = Keys(sc.prefix)
    net = sessions()
    world, out = World(net, keys), Collector(net, keys)
    ids = list(range(1, 61))
    pos, vel = swarm(60, seed=11, box=3.5)
    obstacles = np.array([[0.0, 0.0, 0.5, 0.0, 0.3]])
    clock = SettableClock(1000.0)

    def publish_inputs() -> None:
        world.states(ids, pos, vel)
        world.target(2.0, -1.0, 0.3, 0.3)
        world.obstacle("o", *obstacles[0].tolist())

    expected = modes.evaluate(pos, np.array([2.0, -1.0]), np.array([0.3, 0.3]), obstacles, sc.law_params, mode,
                              **modes.options(sc.law))
    paper = law.evaluate(pos, np.array([2.0, -1.0]), np.array([0.3, 0.3]), obstacles, sc.law_params)
    assert np.abs(expected.setpoints - paper.setpoints).max() > 1e-3  # the mode changes the answer
    single = _one_daemon_tick(sc, sessions, net, out, clock, ids, publish_inputs)
    for k, i in enumerate(ids):
        assert (single[i].vx, single[i].vy) == tuple(expected.setpoints[k].tolist())
        assert single[i].branch == law.BRANCH_NAMES[expected.branch[k]]
        assert single[i].slot == int(expected.slot[k])  # the slot on the wire (-1 outside mode slots)
    if mode == "slots":
        assert len({single[i].slot for i in ids}) == len(ids) and min(single[i].slot for i in ids) >= 0
    a = GuidanceDaemon(sc, sessions(), uav_ids=range(1, 31), clock=clock, claim_timeout_s=0.2)
    b = GuidanceDaemon(sc, sessions(), uav_ids=range(31, 61), shard="upper", clock=clock, claim_timeout_s=0.2)
    with a, b:
        wait_subscribed(net, a, b, out=out)
        publish_inputs()
        expect_within(lambda: received(a) == 62 and received(b) == 62, what="inputs at both shards")
        a.tick_once(t=5.0)
        b.tick_once(t=5.0)
        sharded = out.wait_tick(5.0, ids)
    for i in ids:
        assert (sharded[i].vx, sharded[i].vy, sharded[i].branch, sharded[i].slot) == \
            (single[i].vx, single[i].vy, single[i].branch, single[i].slot)
