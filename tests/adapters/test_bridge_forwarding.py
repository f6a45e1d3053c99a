"""A fresh setpoint is forwarded to the vehicle at once, not on the bridge's next tick.

Real processes on loopback: the stand-in (``python -m guidance sitl`` with ``--tlog``, whose
records are stamped with the wall time at which the stand-in handled each received
packet), the bridge subprocess, and a Zenoh router in this process. Latency is measured
from the ``put`` here (wall clock) to the stand-in's tlog stamp of the first
SET_POSITION_TARGET_LOCAL_NED carrying that velocity (the same machine's clock).

Tolerances (stated): with forwarding, the median latency is a Zenoh hop plus a MAVLink
send, about 1 ms; on the shared 2-core box we allow a median under 5 ms and 80% under
10 ms. A tick-only bridge (20 Hz) gives latencies spread over 0 to 50 ms (median about
25 ms), so these bounds fail without the forwarding. The vehicle fed at 20 Hz sees 20 Hz
within 25% (not 40 Hz: forwarded setpoints are not resent by the tick), and a vehicle
whose guidance pauses for 0.4 s (less than stale_s) keeps receiving the latest setpoint
at about the tick rate.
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
from guidance.runtime.ports import free_udp_base
from guidance.runtime.zenoh_session import build_config
from tests.support.bridge import BridgeProcess
from tests.support.sitl import sitl_process
from tests.support.stack import write_scenario
from tests.support.wait import wait_until

pytestmark = pytest.mark.slow


def _arrivals(tlog: str) -> list[tuple[float, int, float, float]]:
    """(stamp, target_system, vx, vy) of every SET_POSITION_TARGET_LOCAL_NED the stand-in logged."""
    out = []
    m = mavutil.mavlink_connection(tlog, dialect="common")
    try:
        while True:
            msg = m.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")
            if msg is None:
                break
            out.append((msg._timestamp, msg.target_system, msg.vx, msg.vy))
    finally:
        m.close()
    return out


def test_fresh_setpoint_reaches_the_vehicle_within_a_few_ms(tmp_path, zenoh_router):
    port_base = free_udp_base(2)
    path = write_scenario(tmp_path, 2, port_base, extra="[bridge]\nend_action = \"hold\"\nstale_s = 0.5\n")
    sc = load_scenario(path)
    a, b = sc.uav_ids()
    keys = Keys(sc.prefix)
    tlog = str(tmp_path / "sitl.tlog")
    session = zenoh.open(build_config("client", [zenoh_router], []))
    phases: dict[int, str] = {}

    def on_status(sample) -> None:
        st = wire.decode(sample.payload.to_bytes(), wire.VehicleStatus)
        phases[st.id] = st.phase

    status_sub = session.declare_subscriber(keys.status("*"), on_status)
    pubs = {u: session.declare_publisher(keys.setpoint(u)) for u in (a, b)}
    cmd_a = [0.0]
    feed_b = threading.Event()
    feed_b.set()
    quit_ = threading.Event()

    def put(uid: int, vx: float, vy: float) -> float:
        t = time.time()
        pubs[uid].put(wire.encode(wire.Setpoint(t=t, id=uid, vx=vx, vy=vy, branch="tracking")))
        return t

    def feed() -> None:  # like the daemon: 20 Hz to both, until the measurement takes over vehicle a
        k = 0
        while not quit_.wait(0.05):
            k += 1
            if feed_b.is_set():
                put(b, -0.3, 0.1 + 0.001 * (k % 50))
            if cmd_a[0] is not None:
                put(a, cmd_a[0], 0.0)

    feeder = threading.Thread(target=feed, daemon=True)
    try:
        with sitl_process(str(path), count=2, port_base=port_base, args=["--tlog", tlog]) as sitl, \
                BridgeProcess(path, [zenoh_router], ["--mode", "client"]) as bridge:
            feeder.start()
            bridge.wait_for(lambda: all(phases.get(u) == "flying" for u in (a, b)), 40)  # stops early if it exits
            assert bridge.alive(), bridge.log_text()[-3000:]
            assert all(phases.get(u) == "flying" for u in (a, b)), (phases, bridge.log_text()[-3000:])

            # Vehicle a: distinct velocities at 37 ms spacing (no fixed phase against the 50 ms tick).
            cmd_a[0] = None
            sent: list[tuple[float, float]] = []
            w0 = time.time()
            for k in range(40):
                vx = 0.2 + 0.01 * k
                sent.append((put(a, vx, 0.0), vx))
                time.sleep(0.037)
            w1 = time.time()
            # Vehicle b: guidance pauses for 0.4 s (< stale_s): the tick keeps resending the latest.
            feed_b.clear()
            p0 = time.time()
            time.sleep(0.4)
            p1 = time.time()
            feed_b.set()
            time.sleep(0.2)
            quit_.set()
            feeder.join(2.0)
            assert bridge.stop(timeout=20.0) == 0, bridge.log_text()[-3000:]
            sitl.stop()  # SIGTERM: the stand-in closes (flushes) its tlog
            sysid_a, sysid_b = sitl.sysid(0), sitl.sysid(1)
        arr = _arrivals(tlog)
        assert arr, "no SET_POSITION_TARGET_LOCAL_NED in the stand-in's tlog"
        lat = []
        for t_put, vx in sent:  # inf: never sent (a tick-only bridge skips what the next put replaced)
            first = [s for s, sys_, x, _ in arr if sys_ == sysid_a and s >= t_put - 0.002 and abs(x - vx) < 1e-4]
            lat.append(first[0] - t_put if first else np.inf)
        lat_ms = np.array(lat) * 1e3
        med, p80 = float(np.median(lat_ms)), float(np.percentile(lat_ms, 80))
        text = f"latency ms: median {med:.2f}, p80 {p80:.2f}, all {np.round(lat_ms, 1).tolist()}"
        assert np.isfinite(lat_ms).sum() >= len(sent) - 1, text  # every setpoint reached the vehicle
        assert med < 5.0 and p80 < 10.0, text

        # Not doubled: b, fed at 20 Hz, sees about 20 Hz.
        n_b = sum(1 for s, sys_, *_ in arr if sys_ == sysid_b and w0 <= s < w1)
        rate_b = n_b / (w1 - w0)
        assert 15.0 < rate_b < 25.0, rate_b
        # Still streamed while guidance pauses: the tick resends at about 20 Hz (the first resend
        # comes 1.2 periods after the last forwarded setpoint).
        n_pause = sum(1 for s, sys_, *_ in arr if sys_ == sysid_b and p0 + 0.1 <= s < p1)
        assert 4 <= n_pause <= 8, n_pause
    finally:
        quit_.set()
        status_sub.undeclare()
        session.close()


def test_a_setpoint_batch_forwards_every_vehicle_at_once(tmp_path, zenoh_router):
    """One SetpointBatch (setpoints/{shard}) for 3 vehicles: each value reaches each vehicle within a few ms
    (a tick-only bridge: 0 to 50 ms), and the bridge's metrics decode, with the forward delay in them."""
    n = 3
    port_base = free_udp_base(n)
    path = write_scenario(tmp_path, n, port_base, extra="[bridge]\nend_action = \"hold\"\nstale_s = 0.5\n")
    sc = load_scenario(path)
    ids = sc.uav_ids()
    keys = Keys(sc.prefix)
    tlog = str(tmp_path / "sitl.tlog")
    session = zenoh.open(build_config("client", [zenoh_router], []))
    phases: dict[int, str] = {}
    metrics: list[dict] = []

    def on_status(sample) -> None:
        st = wire.decode(sample.payload.to_bytes(), wire.VehicleStatus)
        phases[st.id] = st.phase

    def on_metrics(sample) -> None:
        metrics.append(wire.decode(sample.payload.to_bytes(), wire.Metrics).values)  # raises on a bad payload

    subs = [session.declare_subscriber(keys.status("*"), on_status),
            session.declare_subscriber(keys.metrics("bridge", "*"), on_metrics)]
    pub = session.declare_publisher(keys.setpoint_batch("test"))
    quit_ = threading.Event()
    sent: list[tuple[float, float]] = []
    measuring = threading.Event()

    def feed() -> None:
        k = 0
        while not quit_.wait(0.037):
            k += 1
            vx = 0.2 + 0.001 * (k % 500)
            t = time.time()
            pub.put(wire.encode(wire.SetpointBatch(t=t, ids=list(ids), vx=[vx + 0.0001 * j for j in range(n)],
                                                   vy=[0.0] * n, branch=[0] * n, input_age_s=[0.0] * n)))
            if measuring.is_set():
                sent.append((t, vx))

    feeder = threading.Thread(target=feed, daemon=True)
    try:
        with sitl_process(str(path), count=n, port_base=port_base, args=["--tlog", tlog]) as sitl, \
                BridgeProcess(path, [zenoh_router], ["--mode", "client"]) as bridge:
            feeder.start()
            bridge.wait_for(lambda: all(phases.get(u) == "flying" for u in ids), 40)  # stops early if it exits
            assert bridge.alive(), bridge.log_text()[-3000:]
            assert all(phases.get(u) == "flying" for u in ids), (phases, bridge.log_text()[-3000:])
            measuring.set()
            time.sleep(1.5)
            measuring.clear()
            wait_until(lambda: any("forward_delay_ms_p50" in m for m in metrics), 8, 0.1)
            quit_.set()
            feeder.join(2.0)
            assert bridge.stop(timeout=20.0) == 0, bridge.log_text()[-3000:]
            sitl.stop()
            sysids = [sitl.sysid(j) for j in range(n)]
        arr = _arrivals(tlog)
        lat = []
        for t_put, vx in sent:
            for j in range(n):
                first = [s for s, sys_, x, _ in arr
                         if sys_ == sysids[j] and s >= t_put - 0.002 and abs(x - (vx + 0.0001 * j)) < 2e-5]
                lat.append(first[0] - t_put if first else np.inf)
        lat_ms = np.array(lat) * 1e3
        text = f"latency ms: median {np.median(lat_ms):.2f}, all {np.round(lat_ms, 1).tolist()}"
        assert len(sent) >= 20 and np.isfinite(lat_ms).sum() >= len(lat) - n, text
        assert float(np.median(lat_ms)) < 5.0 and float(np.percentile(lat_ms, 80)) < 10.0, text
        with_delay = [m for m in metrics if "forward_delay_ms_p50" in m]
        assert with_delay, metrics
        assert 0.0 <= with_delay[-1]["forward_delay_ms_p50"] <= with_delay[-1]["forward_delay_ms_p99"] < 1000.0
        assert with_delay[-1]["setpoints_forwarded"] > 0
    finally:
        quit_.set()
        for s in subs:
            s.undeclare()
        session.close()
