"""The bridge against the real stand-in: real UDP MAVLink, a real bridge subprocess, real Zenoh.

Tolerances (stated): a state on Zenoh is within 0.3 m of the stand-in's truth at the same
instant (0.3 m, plus speed x the state's age when packets are lost); a commanded displacement
over T seconds is v T within 25% + 0.2 m (the stand-in's first-order response, tau 0.3 s);
the setpoint rate at the vehicle is 20 Hz within 20%.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from pymavlink import mavutil

from guidance.contracts import wire
from tests.support.stack import Stack
from tests.support.wait import wait_until

pytestmark = pytest.mark.slow
mavlink = mavutil.mavlink
KEY_HEX = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


def horiz(v) -> float:
    return float(np.hypot(v[0], v[1]))


def fly_and_check_motion(st: Stack, seconds: float = 2.5) -> None:
    """Command a distinct velocity per vehicle; check the truth moved so and the states match it."""
    v = {uid: (0.3 + 0.05 * k, (-1) ** k * 0.3) for k, uid in enumerate(st.ids)}
    p0 = {uid: st.truth_pos(uid) for uid in st.ids}
    st.cmd.update(v)
    time.sleep(0.6)  # past the first-order response's transient
    p1 = {uid: st.truth_pos(uid) for uid in st.ids}
    time.sleep(seconds)
    for uid in st.ids:
        disp = st.truth_pos(uid)[:2] - p1[uid][:2]
        want = np.array(v[uid]) * seconds
        assert np.linalg.norm(disp - want) < 0.25 * np.linalg.norm(want) + 0.2, (uid, disp, want, st.describe())
        assert np.linalg.norm(st.truth_pos(uid)[:2] - p0[uid][:2]) > 0.5  # it did move
        s = st.states[uid]
        truth = st.truth_pos(uid)
        age = time.time() - s.rx_t  # under packet loss the latest state may be a few periods old
        assert age < 1.0, (uid, age)
        assert np.linalg.norm(np.array([s.x, s.y, s.z]) - truth) < 0.3 + np.linalg.norm(v[uid]) * age, (uid, s, truth, age)
        assert np.linalg.norm(np.array([s.vx, s.vy]) - np.array(v[uid])) < 0.15, (uid, s)
        assert s.mode in ("OFFBOARD", "GUIDED") and s.armed


def test_five_px4_vehicles_fly_follow_hover_hold_resume_and_land(tmp_path, zenoh_router):
    st = Stack(tmp_path, zenoh_router, 5, extra="[bridge]\nend_action = \"land\"\nlost_s = 2.0\nstale_s = 0.5\n")
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        assert st.alive == set(st.ids)
        for uid in st.ids:  # the lifecycle in order, and altitude held at the vehicle's own altitude
            assert st.phases[uid][:8] == ["connecting", "waiting_position", "configuring", "arming", "taking_off",
                                          "pre_offboard", "entering_offboard", "flying"], st.phases[uid]
            alt = st.sc.altitudes()[st.index(uid)]
            assert abs(-st.truth_pos(uid)[2] - alt) < 0.3, (uid, st.truth_pos(uid), alt)
        n0, t0 = st.sim.stats["setpoints"], time.monotonic()
        fly_and_check_motion(st)
        rate = (st.sim.stats["setpoints"] - n0) / (time.monotonic() - t0) / len(st.ids)
        assert 16.0 < rate < 24.0, rate  # the setpoint rate actually seen at the vehicles

        # Guidance goes quiet: hover after stale_s, the lost action (hold) after lost_s.
        st.publishing.clear()
        t_quiet = time.monotonic()
        assert st.wait_phase("hover", 2.0), st.describe()
        t_hover = time.monotonic() - t_quiet
        assert 0.4 < t_hover < 1.5, t_hover
        time.sleep(0.8)
        assert all(horiz(st.truth_vel(u)) < 0.1 for u in st.ids), [st.truth_vel(u) for u in st.ids]
        assert st.wait_phase("failsafe", 3.0), st.describe()
        t_lost = time.monotonic() - t_quiet
        assert 1.8 < t_lost < 3.5, t_lost
        assert all("lost_s" in st.status[u].detail for u in st.ids)
        assert wait_until(lambda: all(st.status[u].mode == "LOITER" for u in st.ids), 3.0), st.describe()
        p_hold = {u: st.truth_pos(u) for u in st.ids}

        # Setpoints back: re-entering OFFBOARD, flying, moving again.
        st.cmd.update({u: (0.0, 0.4) for u in st.ids})
        st.publishing.set()
        assert st.wait_phase("flying", 5.0), st.describe()
        for u in st.ids:
            assert st.phases[u][-4:] == ["failsafe", "pre_offboard", "entering_offboard", "flying"], st.phases[u]
        time.sleep(1.5)
        assert all(st.truth_pos(u)[1] - p_hold[u][1] > 0.3 for u in st.ids)

        # Controlled stop: hover, land, wait for touchdown; the tokens go.
        rc = st.bridge.stop(timeout=40.0)
        assert rc == 0, st.describe()
        for u in st.ids:
            assert st.phases[u][-2:] == ["stopping", "landed"], st.phases[u]
        # The bridge calls a landing done below 0.2 m (or disarmed) and exits; the autopilot's LAND goes on to
        # touchdown by itself: each vehicle reaches the ground within a few seconds without the bridge.
        assert wait_until(lambda: all(-st.truth_pos(u)[2] < 0.1 for u in st.ids), 5.0), \
            [st.truth_pos(u) for u in st.ids]
        assert wait_until(lambda: not st.alive, 2.0)
        assert "hover 1 s, then land" in st.bridge.log_text()
    finally:
        st.close()


def test_ardupilot_flavour_under_packet_loss_and_guidance_liveliness(tmp_path, zenoh_router, session_factory):
    st = Stack(tmp_path, zenoh_router, 2, autopilot="ardupilot", extra="[bridge]\nend_action = \"hold\"\n",
               sitl_overrides={"loss_up": 0.15, "loss_down": 0.15, "seed": 3})
    daemon = session_factory()
    token = daemon.liveliness().declare_token(st.keys.alive_guidance("0"))
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        assert all(st.status[u].mode == "GUIDED" for u in st.ids)
        assert st.sim.stats["rx_dropped"] > 0 and st.sim.stats["tx_dropped"] > 0  # the loss is real
        fly_and_check_motion(st, seconds=2.0)
        # The daemon's liveliness goes while setpoints still flow: the lost action at once.
        token.undeclare()
        assert st.wait_phase("failsafe", 1.5), st.describe()
        assert all("liveliness" in st.status[u].detail for u in st.ids)
        assert wait_until(lambda: all(st.status[u].mode == "LOITER" for u in st.ids), 3.0), st.describe()
        token = daemon.liveliness().declare_token(st.keys.alive_guidance("0"))
        assert st.wait_phase("flying", 6.0), st.describe()
        rc = st.bridge.stop(timeout=20.0)
        assert rc == 0 and all(st.phases[u][-1] == "stopping" for u in st.ids), st.describe()
        assert "hold acknowledged" in st.bridge.log_text()
    finally:
        token.undeclare()
        st.close()


def test_batched_states_carry_every_vehicle_at_the_telemetry_rate(tmp_path, zenoh_router):
    """``--publish-states batch``: no sample on state/{id}; StateBatches on states/bridge-pid{PID} whose rows
    track the stand-in's truth (the tolerances above) and bring each vehicle at its telemetry rate."""
    st = Stack(tmp_path, zenoh_router, 4, bridge_args=["--publish-states", "batch"])
    batches: list[tuple[str, float, wire.StateColumns]] = []
    sub = st.session.declare_subscriber(st.keys.state_batch("*"), lambda s: batches.append(
        (str(s.key_expr), time.time(), wire.decode_state_batch(s.payload.to_bytes()))))
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        v = {uid: (0.4, -0.2 * k) for k, uid in enumerate(st.ids)}
        st.cmd.update(v)
        time.sleep(1.0)
        n0 = len(batches)
        time.sleep(2.0)
        window = batches[n0:]
        assert window and {key for key, _, _ in window} == {st.keys.state_batch(f"bridge-pid{st.bridge.pid}")}
        rows = {uid: 0 for uid in st.ids}
        for _, rx, b in window:
            assert len(set(b.ids.tolist())) == len(b.ids) and rx - b.t < 0.5
            for uid in b.ids.tolist():
                rows[uid] += 1
        hz = st.sc.rates.telemetry_hz
        assert all(0.8 * hz * 2.0 <= n <= 1.2 * hz * 2.0 + 1 for n in rows.values()), (rows, hz)
        _, rx, b = batches[-1]
        for k, uid in enumerate(b.ids.tolist()):
            truth = st.truth_pos(uid)
            age = time.time() - b.t
            got = np.array([b.x[k], b.y[k], b.z[k]])
            assert np.linalg.norm(got - truth) < 0.3 + np.linalg.norm(v[uid]) * age, (uid, got, truth, age)
            assert np.linalg.norm(np.array([b.vx[k], b.vy[k]]) - np.array(v[uid])) < 0.15, (uid, b)
        assert st.states == {}  # nothing on the per-UAV keys
    finally:
        sub.undeclare()
        st.close()


def test_mavsdk_backend_flies(tmp_path, zenoh_router):
    st = Stack(tmp_path, zenoh_router, 2, bridge_args=["--backend", "mavsdk"], extra="[bridge]\nend_action = \"land\"\n")
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        n0, t0 = st.sim.stats["setpoints"], time.monotonic()
        fly_and_check_motion(st, seconds=2.0)
        rate = (st.sim.stats["setpoints"] - n0) / (time.monotonic() - t0) / len(st.ids)
        assert 15.0 < rate < 30.0, rate  # MAVSDK's own 20 Hz stream
        st.publishing.clear()
        assert st.wait_phase("hover", 2.0), st.describe()
        rc = st.bridge.stop(timeout=30.0)
        assert rc == 0 and all(st.phases[u][-1] == "landed" for u in st.ids), st.describe()
    finally:
        st.close()


def test_signing_refuses_unsigned_sender_and_the_bridge_flies(tmp_path, zenoh_router):
    st = Stack(tmp_path, zenoh_router, 1, extra=f'signing_key = "{KEY_HEX}"\n[bridge]\nend_action = "hold"\n')
    intruder = None
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        uid = st.ids[0]
        vehicle_port = st.sim.local_ports()[0]
        intruder = mavutil.mavlink_connection(f"udpout:127.0.0.1:{vehicle_port}", source_system=200, source_component=1)
        before = st.sim.stats["unsigned_rejected"]
        for _ in range(10):  # an unsigned disarm and an unsigned fast setpoint
            intruder.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
            intruder.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, 5.0, 5.0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.02)
        assert wait_until(lambda: st.sim.stats["unsigned_rejected"] >= before + 20, 2.0), st.sim.stats
        assert st.sim.fleet.armed[0] and horiz(st.truth_vel(uid)) < 0.2
        assert st.sim.stats["bad_signature"] == 0  # the bridge's own traffic verifies
        fly_and_check_motion(st, seconds=1.5)
        assert st.bridge.stop(timeout=20.0) == 0
    finally:
        if intruder:
            intruder.close()
        st.close()


def test_vehicle_reboot_is_detected_and_recovered(tmp_path, zenoh_router):
    # The reboot comes once the vehicle is flying (about 6 s after the stand-in starts).
    extra = '[[sitl.faults]]\nkind = "reboot"\nat_s = 8.0\nfor_s = 1.0\n'
    st = Stack(tmp_path, zenoh_router, 1, extra=extra)
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 8.0), st.describe()
        uid = st.ids[0]
        assert wait_until(lambda: "waiting_position" in st.phases[uid][1:] and st.phases[uid].index("flying") < len(st.phases[uid]) - 1, 12.0), st.describe()
        assert st.wait_phase("flying", 25.0), st.describe()
        log_text = st.bridge.log_text()
        assert "rebooted" in log_text or "disarmed unexpectedly" in log_text or "link_lost" in log_text, log_text[-3000:]
        assert st.sim.fleet.armed[0] and abs(-st.truth_pos(uid)[2] - 2.5) < 0.5
    finally:
        st.close()
