"""The bridge's Zenoh side over real sessions on loopback (a router on a free port)."""

from __future__ import annotations

import time

import msgspec
import numpy as np
import zenoh

from adapters.zenoh_io import STATE_BATCH_HOLD_S, ZenohIO
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from tests.support.wait import wait_until

PREFIX = "swarm/test-io"


def test_setpoints_per_key_and_batched_with_validation(session_factory):
    io = ZenohIO(session_factory(), PREFIX, [1, 2, 3])
    pub = session_factory()
    k = Keys(PREFIX)
    try:
        time.sleep(0.3)
        pub.put(k.setpoint(2), wire.encode(wire.Setpoint(t=time.time(), id=2, vx=0.5, vy=-0.25, branch="tracking")))
        assert wait_until(lambda: 2 in io.setpoints, 3.0, 0.01)
        sp = io.setpoints[2]
        assert (sp.vx, sp.vy, sp.branch) == (0.5, -0.25, "tracking")
        assert time.monotonic() - sp.rx < 3.0
        # Not ours, wrong key for the id, NaN, not JSON: none stored; the bad ones counted by reason.
        pub.put(k.setpoint(9), wire.encode(wire.Setpoint(t=time.time(), id=9, vx=1.0, vy=0.0, branch="tracking")))
        pub.put(k.setpoint(3), wire.encode(wire.Setpoint(t=time.time(), id=1, vx=1.0, vy=0.0, branch="tracking")))
        pub.put(k.setpoint(1), b'{"v":1,"t":1.0,"id":1,"vx":NaN,"vy":0,"branch":"hold"}')
        pub.put(k.setpoint(1), b"not json")
        assert wait_until(lambda: sum(io.drops.values()) >= 3, 3.0, 0.01)
        assert io.drops["key_id"] == 1 and io.drops["encoding"] >= 1
        assert 1 not in io.setpoints and 3 not in io.setpoints and 9 not in io.setpoints
        batch = wire.SetpointBatch(t=time.time(), ids=[1, 3, 7], vx=[0.1, 0.3, 0.7], vy=[-0.1, -0.3, -0.7],
                                   branch=[0, 1, 2], input_age_s=[0.0, 0.0, 0.0])
        pub.put(k.setpoint_batch("shard0"), wire.encode(batch))
        assert wait_until(lambda: 1 in io.setpoints and 3 in io.setpoints, 3.0, 0.01)
        assert (io.setpoints[3].vx, io.setpoints[3].vy, io.setpoints[3].branch) == (0.3, -0.3, "repelling")
        assert 7 not in io.setpoints
    finally:
        io.close()


def test_guidance_liveliness_tracking(session_factory):
    io = ZenohIO(session_factory(), PREFIX, [1])
    try:
        assert io.guidance_alive() is None  # never seen
        daemon = session_factory()
        tok_a = daemon.liveliness().declare_token(Keys(PREFIX).alive_guidance("a"))
        tok_b = daemon.liveliness().declare_token(Keys(PREFIX).alive_guidance("b"))
        assert wait_until(lambda: io.guidance_alive() is True and len(io.guidance_tokens) == 2, 3.0, 0.01)
        tok_a.undeclare()
        assert wait_until(lambda: len(io.guidance_tokens) == 1, 3.0, 0.01) and io.guidance_alive() is True
        tok_b.undeclare()
        assert wait_until(lambda: io.guidance_alive() is False, 3.0, 0.01)
    finally:
        io.close()


def test_states_statuses_and_alive_tokens(session_factory):
    io = ZenohIO(session_factory(), PREFIX, [4])
    obs = session_factory()
    k = Keys(PREFIX)
    got: dict[str, list] = {"state": [], "status": [], "alive": []}
    subs = [
        obs.declare_subscriber(k.state("*"), lambda s: got["state"].append((wire.decode(s.payload.to_bytes(), wire.UavState), str(s.encoding)))),
        obs.declare_subscriber(k.status("*"), lambda s: got["status"].append(wire.decode(s.payload.to_bytes(), wire.VehicleStatus))),
        obs.liveliness().declare_subscriber(k.alive_uav("*"), lambda s: got["alive"].append((str(s.key_expr), s.kind)), history=True),
    ]
    try:
        time.sleep(0.3)
        io.publish_state(wire.UavState(t=time.time(), id=4, x=1.0, y=2.0, z=-10.0, vx=0.1, vy=0.2, vz=0.0, mode="OFFBOARD", armed=True, rx_t=time.time()))
        io.publish_status(wire.VehicleStatus(t=time.time(), id=4, phase="flying"))
        io.declare_alive(4)
        assert wait_until(lambda: got["state"] and got["status"] and got["alive"], 3.0, 0.01)
        st, enc = got["state"][0]
        assert (st.id, st.x, st.z, st.mode, st.armed) == (4, 1.0, -10.0, "OFFBOARD", True)
        assert enc == wire.encoding_of(wire.UavState)
        assert got["status"][0].phase == "flying"
        assert got["alive"][0] == (k.alive_uav(4), zenoh.SampleKind.PUT)
        io.drop_alive(4)
        assert wait_until(lambda: len(got["alive"]) == 2, 3.0, 0.01) and got["alive"][1][1] == zenoh.SampleKind.DELETE
    finally:
        for s in subs:
            s.undeclare()
        io.close()


def test_absurd_setpoints_that_pass_decoding_are_dropped_and_counted(session_factory, caplog):
    """Faster than 1.5 x the vehicle's limit (yet below the wire's 1000 m/s), or stamped a day ahead: dropped,
    counted, logged once per key and reason; a good one after them is taken, and so is one a hair over the
    limit (a setpoint saturated at law.v_max == speed_max_mps after the wire's rounding)."""
    io = ZenohIO(session_factory(), PREFIX, [1, 2], max_speed_mps=12.0)
    pub = session_factory()
    k = Keys(PREFIX)
    try:
        time.sleep(0.3)
        now = time.time()
        for _ in range(3):
            pub.put(k.setpoint(1), wire.encode(wire.Setpoint(t=now, id=1, vx=999.0, vy=0.0, branch="tracking")))
        pub.put(k.setpoint(1), wire.encode(wire.Setpoint(t=now, id=1, vx=13.0, vy=13.0, branch="tracking")))  # 18.4
        pub.put(k.setpoint(2), wire.encode(wire.Setpoint(t=now + 2 * 86400, id=2, vx=0.1, vy=0.0, branch="tracking")))
        batch = wire.SetpointBatch(t=now, ids=[1, 2], vx=[500.0, 0.2], vy=[0.0, 0.0], branch=[0, 0],
                                   input_age_s=[0.0, 0.0])
        pub.put(k.setpoint_batch("shard0"), wire.encode(batch))
        assert wait_until(lambda: 2 in io.setpoints, 3.0, 0.01)  # the batch's good column is taken
        assert wait_until(lambda: io.drops["absurd_speed"] == 5 and io.drops["absurd_future"] == 1, 3.0, 0.01), io.drops
        assert 1 not in io.setpoints and io.setpoints[2].vx == 0.2 and io.received == 1
        warned = [r for r in caplog.records if "setpoint dropped" in r.getMessage()]
        assert len(warned) == 3  # speed on setpoint/1, future on setpoint/2, speed on setpoints/shard0
        pub.put(k.setpoint(1), wire.encode(wire.Setpoint(t=time.time(), id=1, vx=11.9, vy=0.0, branch="tracking")))
        assert wait_until(lambda: 1 in io.setpoints and io.setpoints[1].vx == 11.9, 3.0, 0.01)
        over = float(np.nextafter(12.0, 13.0))  # saturated at 12 m/s, rounded up by one ulp
        pub.put(k.setpoint(1), wire.encode(wire.Setpoint(t=time.time(), id=1, vx=over, vy=0.0, branch="tracking")))
        assert wait_until(lambda: io.setpoints[1].vx == over, 3.0, 0.01), io.drops
        assert io.drops["absurd_speed"] == 5
    finally:
        io.close()


def test_a_batch_slot_column_is_validated_and_an_old_batch_without_one_still_forwards(session_factory):
    """setpoints/{shard} with mode "slots"'s slot column: taken; with a malformed one (a length other than the ids',
    a slot below -1): dropped whole and counted under "schema", as any malformed batch; a batch from a sender
    from before the column (no `slot` key) is taken."""
    io = ZenohIO(session_factory(), PREFIX, [1, 2])
    pub = session_factory()
    k = Keys(PREFIX)
    try:
        time.sleep(0.3)
        cols = dict(v=1, ids=[1, 2], vx=[0.1, 0.2], vy=[0.0, 0.0], branch=[0, 1], input_age_s=[0.0, 0.0])
        for bad in ([3], [3, -2], [3, 1.5]):
            pub.put(k.setpoint_batch("shard0"), msgspec.json.encode({**cols, "t": time.time(), "slot": bad}))
        assert wait_until(lambda: io.drops["schema"] == 3, 3.0, 0.01), io.drops
        assert not io.setpoints and io.received == 0
        pub.put(k.setpoint_batch("shard0"), msgspec.json.encode({**cols, "t": time.time()}))  # no slot key at all
        assert wait_until(lambda: 1 in io.setpoints and 2 in io.setpoints, 3.0, 0.01), io.drops
        assert (io.setpoints[2].vx, io.setpoints[2].branch) == (0.2, "repelling")
        t = time.time()
        pub.put(k.setpoint_batch("shard0"), wire.encode_setpoint_batch(
            t, np.array([1, 2]), np.array([0.3, 0.4]), np.zeros(2), np.array([1, 0]), np.zeros(2), np.array([5, 0])))
        assert wait_until(lambda: io.setpoints[1].t == t and io.setpoints[2].t == t, 3.0, 0.01), io.drops
        assert (io.setpoints[1].vx, io.setpoints[2].vx, io.received) == (0.3, 0.4, 4) and io.drops["schema"] == 3
    finally:
        io.close()


def test_a_binary_setpoint_batch_forwards_as_the_json_one_and_a_malformed_one_is_dropped_by_reason(session_factory):
    """setpoints/{shard} in the binary form (msgpack, issue 11), on the same key as JSON: taken alike, its
    absurd rows dropped alike; a malformed binary batch dropped whole and counted under the JSON form's reason."""
    io = ZenohIO(session_factory(), PREFIX, [1, 2], max_speed_mps=10.0)
    pub = session_factory()
    k = Keys(PREFIX)
    enc = wire.encoding_of(wire.SetpointBatch, "msgpack")

    def binary(t: float, speeds: list[float], branches: list[int], **change) -> bytes:
        raw = wire.encode_setpoint_batch(t, np.array([1, 2, 3]), np.array(speeds), np.zeros(3), np.array(branches),
                                         np.zeros(3), form="msgpack")
        if not change:
            return raw
        m = msgspec.msgpack.decode(raw)
        m.update(change)
        return msgspec.msgpack.encode(m)

    try:
        time.sleep(0.3)
        t = time.time()
        pub.put(k.setpoint_batch("shard0"), binary(t, [0.1, 0.2, 0.3], [0, 1, 2]), encoding=enc)
        assert wait_until(lambda: 1 in io.setpoints and 2 in io.setpoints, 3.0, 0.01), io.drops
        assert [(io.setpoints[i].vx, io.setpoints[i].branch, io.setpoints[i].t) for i in (1, 2)] == \
            [(0.1, "tracking", t), (0.2, "repelling", t)] and 3 not in io.setpoints
        # JSON next, on the same key: whichever arrives
        t2 = time.time()
        pub.put(k.setpoint_batch("shard0"), wire.encode_setpoint_batch(
            t2, np.array([1, 2]), np.array([0.5, 0.6]), np.zeros(2), np.array([0, 0]), np.zeros(2)))
        assert wait_until(lambda: io.setpoints[2].t == t2, 3.0, 0.01), io.drops
        assert io.setpoints[1].vx == 0.5 and io.received == 4
        bad = {"schema": binary(t, [0.1, 0.2, 0.3], [0, 1, 2], branch=b"\0" * 20),
               "non_finite": binary(t, [0.1, 0.2, 0.3], [0, 1, 2], vy=np.array([0.0, np.nan, 0.0]).tobytes()),
               "magnitude": binary(t, [0.1, 0.2, 0.3], [0, 1, 2], vx=np.array([0.0, 2e3, 0.0]).tobytes()),
               "version": binary(t, [0.1, 0.2, 0.3], [0, 1, 2], v=3),
               "encoding": binary(t, [0.1, 0.2, 0.3], [0, 1, 2])[:-5]}
        for raw in bad.values():
            pub.put(k.setpoint_batch("shard0"), raw, encoding=enc)
        assert wait_until(lambda: sum(io.drops.values()) == len(bad), 3.0, 0.01), io.drops
        assert dict(io.drops) == {r: 1 for r in bad} and io.received == 4
        # An absurd row (faster than 1.5 x 10 m/s, under the wire's 1000): that row only, as in JSON.
        pub.put(k.setpoint_batch("shard0"), binary(time.time(), [0.7, 20.0, 0.0], [0, 0, 0]), encoding=enc)
        assert wait_until(lambda: io.drops["absurd_speed"] == 1 and io.setpoints[1].vx == 0.7, 3.0, 0.01), io.drops
        assert io.setpoints[2].vx == 0.6
    finally:
        io.close()


def test_batched_states_go_out_as_one_state_batch_per_flush(session_factory):
    """``state_batch_source``: nothing on state/{id}; each flush puts the UAVs held since the last one (the
    newest state of each) as one StateBatch on states/{source}, stamped with the oldest state's t."""
    io = ZenohIO(session_factory(), PREFIX, [4, 5, 6], state_batch_source="bridge-a")
    obs = session_factory()
    k = Keys(PREFIX)
    singles: list = []
    batches: list[tuple[str, str, wire.StateColumns]] = []
    subs = [obs.declare_subscriber(k.state("*"), singles.append),
            obs.declare_subscriber(k.state_batch("*"), lambda s: batches.append(
                (str(s.key_expr), str(s.encoding), wire.decode_state_batch(s.payload.to_bytes()))))]
    try:
        time.sleep(0.3)
        t0 = time.time()
        io.publish_state(wire.UavState(t=t0, id=5, x=1.0, y=2.0, vx=0.1, vy=0.2))
        io.publish_state(wire.UavState(t=t0 + 0.001, id=4, x=3.0, y=4.0, vx=0.0, vy=0.0))
        io.publish_state(wire.UavState(t=t0 + 0.002, id=5, x=1.5, y=2.5, vx=0.3, vy=0.4))  # replaces the first
        assert io.flush_states() == 2
        assert io.flush_states() == 0  # nothing held: nothing sent
        io.publish_state(wire.UavState(t=t0 + 0.05, id=6, x=9.0, y=9.0, vx=0.0, vy=0.0))
        assert io.flush_states() == 1
        assert wait_until(lambda: len(batches) == 2, 3.0, 0.01)
        time.sleep(0.2)
        key, enc, b = batches[0]
        assert key == k.state_batch("bridge-a") and enc == wire.encoding_of(wire.StateBatch)
        assert b.ids.tolist() == [5, 4] and b.t == t0 + 0.001
        assert b.x.tolist() == [1.5, 3.0] and b.vy.tolist() == [0.4, 0.0]
        assert batches[1][2].ids.tolist() == [6] and batches[1][2].t == t0 + 0.05
        # A state held STATE_BATCH_HOLD_S after the first held one sends the batch at once.
        io.publish_state(wire.UavState(t=t0 + 1.0, id=4, x=0.0, y=0.0, vx=0.0, vy=0.0))
        time.sleep(STATE_BATCH_HOLD_S)
        io.publish_state(wire.UavState(t=t0 + 1.001, id=6, x=0.0, y=0.0, vx=0.0, vy=0.0))
        assert io.flush_states() == 0
        assert wait_until(lambda: len(batches) == 3, 3.0, 0.01)
        assert batches[2][2].ids.tolist() == [4, 6] and batches[2][2].t == t0 + 1.0
        time.sleep(0.2)
        assert len(batches) == 3 and singles == []
    finally:
        for s in subs:
            s.undeclare()
        io.close()
