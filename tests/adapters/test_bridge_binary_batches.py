"""Binary batches end to end (issue 11): a real daemon reads a msgpack StateBatch and puts a msgpack
SetpointBatch, and a real bridge forwards it to its vehicles.

Real parts on loopback: a Zenoh router in this process, the guidance daemon (``GuidanceDaemon`` on its
own client session, ticking in a thread, ``publish="batch"``, ``batch_encoding="msgpack"``), the bridge
as a child process and the stand-in (``swarm-guidance sitl --tlog``). The test puts, in the binary
form, a StateBatch of three UAVs that are not vehicles (ids 101-103: neighbours the law takes in), and
the target. The bridge puts its vehicles' states on the per-UAV keys (JSON) as always. Checked: the
daemon dropped nothing, its law rows hold the batch's UAVs, every batch it put is msgpack, and each
vehicle's tlog has SET_POSITION_TARGET_LOCAL_NED velocities equal to values of those batches.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from pymavlink import mavutil

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.daemon.service import GuidanceDaemon
from guidance.runtime.ports import free_udp_base
from guidance.runtime.zenoh_session import build_config
from tests.support.bridge import BridgeProcess
from tests.support.sitl import sitl_process
from tests.support.stack import write_scenario

pytestmark = pytest.mark.slow

NEIGHBOURS = [101, 102, 103]


def _velocities(tlog: str) -> list[tuple[int, float, float]]:
    """(target_system, vx, vy) of every SET_POSITION_TARGET_LOCAL_NED the stand-in logged."""
    out = []
    m = mavutil.mavlink_connection(tlog, dialect="common")
    try:
        while (msg := m.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
            out.append((msg.target_system, msg.vx, msg.vy))
    finally:
        m.close()
    return out


def test_a_daemon_on_binary_batches_guides_vehicles_through_a_real_bridge(tmp_path, zenoh_router):
    n, port_base = 3, free_udp_base(3)
    path = write_scenario(tmp_path, n, port_base, extra="[bridge]\nend_action = \"hold\"\nstale_s = 0.5\n")
    sc = load_scenario(path)
    ids, keys, tlog = sc.uav_ids(), Keys(sc.prefix), str(tmp_path / "sitl.tlog")
    net, daemon_session = (zenoh.open(build_config("client", [zenoh_router], [])) for _ in range(2))
    phases: dict[int, str] = {}
    batches: list[tuple[str, bytes]] = []

    def on_status(sample) -> None:
        st = wire.decode(sample.payload.to_bytes(), wire.VehicleStatus)
        phases[st.id] = st.phase

    subs = [net.declare_subscriber(keys.status("*"), on_status),
            net.declare_subscriber(keys.setpoint_batch("*"),
                                   lambda s: batches.append((str(s.encoding), s.payload.to_bytes())))]
    states = net.declare_publisher(keys.state_batch("test"), encoding=wire.encoding_of(wire.StateBatch, "msgpack"))
    quit_ = threading.Event()

    def feed() -> None:  # the batch's neighbours and the target, at 10 Hz, stamped now
        k = len(NEIGHBOURS)
        while not quit_.wait(0.1):
            t = time.time()
            states.put(wire.encode_batch(wire.StateBatch(
                t=t, ids=NEIGHBOURS, x=[40.0, 41.0, 42.0], y=[40.0] * k, z=[0.0] * k, vx=[0.0] * k, vy=[0.0] * k,
                vz=[0.0] * k), "msgpack"))
            net.put(keys.target, wire.encode(wire.Target(t=t, x=20.0, y=10.0, vx=0.0, vy=0.0)))

    feeder = threading.Thread(target=feed, daemon=True)
    stop = threading.Event()
    daemon = GuidanceDaemon(sc, daemon_session, uav_ids=ids, publish="batch", batch_encoding="msgpack",
                            claim_timeout_s=0.2)
    ticking = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
    try:
        daemon.start()
        ticking.start()
        feeder.start()
        with sitl_process(str(path), count=n, port_base=port_base, args=["--tlog", tlog]) as sitl, \
                BridgeProcess(path, [zenoh_router], ["--mode", "client"]) as bridge:
            bridge.wait_for(lambda: all(phases.get(u) == "flying" for u in ids), 40)  # stops early if it exits
            assert all(phases.get(u) == "flying" for u in ids), (phases, bridge.log_text()[-3000:])
            time.sleep(2.0)
            r = daemon.last_result
            assert r is not None and set(NEIGHBOURS) <= set(r.law_ids.tolist()) and set(ids) <= set(r.law_ids.tolist())
            assert not daemon.inputs.dropped, daemon.inputs.dropped
            assert daemon.inputs.counters()["received"].get("states", 0) >= 10
            assert bridge.stop(timeout=20.0) == 0, bridge.log_text()[-3000:]
            sitl.stop()
            sysids = {sitl.sysid(j): ids[j] for j in range(n)}
        stop.set()
        ticking.join(5.0)
    finally:
        quit_.set()
        stop.set()
        feeder.join(2.0)
        ticking.join(5.0)
        daemon.close()
        for s in subs:
            s.undeclare()
        daemon_session.close()
        net.close()
    assert batches and all(enc == wire.encoding_of(wire.SetpointBatch, "msgpack") and wire.batch_form(raw) == "msgpack"
                           for enc, raw in batches)
    sent: dict[int, list[tuple[float, float]]] = {u: [] for u in ids}
    for _, raw in batches:
        b = wire.decode_setpoint_batch(raw)
        for uid, vx, vy, branch in zip(b.ids.tolist(), b.vx.tolist(), b.vy.tolist(), b.branch.tolist()):
            if branch != wire.HOLD:
                sent[uid].append((vx, vy))
    assert all(sent[u] for u in ids), sent  # guided, not held
    # Not bit for bit: MAVLink carries float32, and a vehicle's velocity may come out of the bridge's frame
    # conversion a few 1e-7 relative off (seen on the second vehicle): equal within 1e-4 m/s.
    forwarded: dict[int, int] = {u: 0 for u in ids}
    for sysid, vx, vy in _velocities(tlog):
        uid = sysids.get(sysid)
        if uid is not None and (vx, vy) != (0.0, 0.0):
            d = np.abs(np.asarray(sent[uid]) - (vx, vy)).max(axis=1)
            forwarded[uid] += int(d.min() < 1e-4)
    # Each vehicle flew the daemon's binary setpoints, many ticks of them (about 2 s at 20 Hz after "flying").
    assert all(c >= 10 for c in forwarded.values()), forwarded
