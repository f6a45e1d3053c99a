"""Raw pymavlink checks against the stand-in on loopback UDP: protocol, rules, faults."""

from __future__ import annotations

import math
import time

import numpy as np
from pymavlink import mavutil

from guidance.contracts.frames import GeoOrigin, geodetic_to_swarm
from guidance.contracts.scenario import load_scenario
from guidance.runtime.ports import free_udp_base
from sitl.config import sysid_for
from tests.sitl.conftest import PX4_HOLD, PX4_OFFBOARD, PX4_TAKEOFF, Client, fly_up, running_sim, wait_ready

KEY = bytes(range(32))


def test_streams_at_default_rates_and_positions_match_homes(scenario_path):
    with running_sim(scenario_path, count=3) as sim:
        c = Client(sim.cfg.port_base + 2, target=3)
        expected = ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS",
                    "EXTENDED_SYS_STATE", "GPS_RAW_INT", "HOME_POSITION")
        try:
            assert wait_ready(c)  # past the (short) warm-up: a fix, a home
            msgs = c.collect(2.0)  # the rates below are counted over exactly this window
            # The slowest streams (1 Hz and below) may fall just outside a 2 s window on a
            # loaded machine: listen on, bounded, until each kind has shown up once.
            extra = c.collect_until(lambda got: set(expected) <= {m.get_type() for m in msgs + got}, 5.0)
        finally:
            c.close()
    kinds = [m.get_type() for m in msgs]
    seen = set(kinds) | {m.get_type() for m in extra}
    for name in expected:
        assert name in seen, name
    assert all(m.get_srcSystem() == 3 and m.get_srcComponent() == 1 for m in msgs)
    assert 15 <= kinds.count("GLOBAL_POSITION_INT") <= 23  # 10 Hz for 2 s
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.autopilot, hb.type) == (12, 2) and hb.base_mode & 1
    # Vehicle 2 (0-based) starts at the grid's third point: origin (10, -5) + (0, 6).
    sc = load_scenario(scenario_path, count=3)
    expect = sc.initial_positions()[2]
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    ned = geodetic_to_swarm(gpi.lat / 1e7, gpi.lon / 1e7, gpi.alt / 1000, GeoOrigin.from_scenario(sc))
    assert np.allclose(ned[:2], expect, atol=0.02) and abs(ned[2]) < 0.01
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert (lpn.x, lpn.y, lpn.z) == (0.0, 0.0, 0.0)  # about its own home
    home = next(m for m in msgs + extra if m.get_type() == "HOME_POSITION")
    assert (home.latitude, home.longitude) == (gpi.lat, gpi.lon)


def test_command_protocol_request_message_intervals_and_params(scenario_path):
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        try:
            ack = c.command(512, 148)
            assert ack.result == 0
            av = c.wait("AUTOPILOT_VERSION")
            assert av is not None and av.capabilities & 128
            assert c.command(512, 9999).result == 3  # UNSUPPORTED
            assert c.command(31000).result == 3  # an unknown command
            # 2 Hz GLOBAL_POSITION_INT, then check the rate
            assert c.command(511, 33, 500_000).result == 0
            c.collect(0.2)
            n = len(c.collect(1.5, "GLOBAL_POSITION_INT"))
            assert 2 <= n <= 4
            assert c.command(511, 33, -1).result == 0
            c.collect(0.1)
            assert c.collect(0.6, "GLOBAL_POSITION_INT") == []
            assert c.command(511, 33, 0).result == 0  # back to the default rate
            # parameters
            c.mav.param_request_list_send(1, 1)
            names = {m.param_id for m in c.collect(0.4, "PARAM_VALUE")}
            assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "MPC_XY_VEL_MAX"} <= names
            c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 3.0, 9)
            pv = c.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
            assert pv.param_value == 3.0
            c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
            assert c.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 1.0
            # takeoff with NaN altitude uses MIS_TAKEOFF_ALT. Disarmed, PX4 takes it as the switch to
            # AUTO.TAKEOFF (Commander: a mode change, no armed check) and climbs once armed.
            assert wait_ready(c)
            assert c.command(22, *[math.nan] * 7).result == 0
            assert c.wait("HEARTBEAT", 1.0, lambda m: m.custom_mode == PX4_TAKEOFF) is not None
            assert not sim.fleet.in_air()[0]
            assert c.command(400, 1).result == 0
            m = c.wait("GLOBAL_POSITION_INT", 6.0, lambda m: m.relative_alt > 2900)
            assert m is not None and m.relative_alt < 3200
            # no disarm in the air: Commander::disarm -> TEMPORARILY_REJECTED, "Disarming denied: not landed"
            assert c.command(400, 0).result == 1
            assert c.command(21).result == 0
            ext = c.wait("EXTENDED_SYS_STATE", 2.0, lambda m: m.landed_state == 4)  # LANDING
            assert ext is not None
        finally:
            c.close()


def test_rejected_type_mask_is_ignored_and_counted(scenario_path):
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        try:
            fly_up(c, sim)
            for _ in range(10):  # acceleration setpoints (MAVSDK's 0xC3F): PX4 ignores them
                c.setpoint(mask=0xC3F)
                time.sleep(0.05)
            st = c.wait("STATUSTEXT", 2.0, lambda m: "rejected" in m.text)
            assert st is not None and "0x0C3F" in st.text
            assert c.command(176, 129, 6).result == 1  # OFFBOARD refused (TEMPORARILY_REJECTED): no valid stream
            assert sim.stats["rejected_setpoints"] >= 10 and sim.rejected[0] >= 10
            assert sim.stats["setpoints"] == 0
            c.setpoint(vx=1.0, mask=0xDC7, frame=8)  # body velocity: accepted
            assert c.command(176, 129, 6).result == 0
            assert sim.stats["setpoints"] >= 1
        finally:
            c.close()


def test_px4_offboard_loss_failsafe_after_com_of_loss_t(scenario_path):
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        try:
            fly_up(c, sim)
            for loss_t in (0.5, 1.2):  # the failsafe follows the parameter
                c.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", loss_t, 9)
                pv = c.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "COM_OF_LOSS_T")
                assert abs(pv.param_value - loss_t) < 1e-6
                for _ in range(6):
                    c.setpoint(vx=1.0)
                    time.sleep(0.05)
                assert c.command(176, 129, 6).result == 0
                for _ in range(6):
                    c.setpoint(vx=1.0)
                    time.sleep(0.05)
                assert c.wait("HEARTBEAT", 2.0, lambda m: m.custom_mode == PX4_OFFBOARD) is not None
                c.setpoint(vx=1.0)
                t_last = time.monotonic()
                texts, hb = [], None
                while hb is None and time.monotonic() - t_last < loss_t + 2.0:
                    m = c.wait(["HEARTBEAT", "STATUSTEXT"], 0.2)
                    if m is not None and m.get_type() == "STATUSTEXT":
                        texts.append(m.text)
                    elif m is not None and m.custom_mode == PX4_HOLD:
                        hb = m
                waited = time.monotonic() - t_last
                assert hb is not None, "did not leave OFFBOARD"
                assert loss_t - 0.05 <= waited <= loss_t + 0.5, waited
                assert "Failsafe activated" in texts  # PX4 failsafe framework notifyUser
        finally:
            c.close()


def test_ardupilot_guided_velocity_times_out_after_guid_timeout(scenario_path):
    with running_sim(scenario_path, autopilot="ardupilot") as sim:
        c = Client(sim.cfg.port_base)
        try:
            hb = c.heartbeat()
            assert hb.autopilot == 3 and hb.custom_mode == 0  # STABILIZE
            c.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 1.0, 9)
            assert c.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "GUID_TIMEOUT") is not None
            assert c.command(22, 0, 0, 0, 0, 0, 0, 2).result == 4  # FAILED: not armed
            fly_up(c, sim, flavour="ardupilot")
            c.setpoint(vx=2.0)
            assert c.wait("LOCAL_POSITION_NED", 3.0, lambda m: m.vx > 1.5) is not None
            m = c.wait("LOCAL_POSITION_NED", 4.0, lambda m: abs(m.vx) < 0.05)
            assert m is not None, "velocity command did not time out"
            assert c.heartbeat().custom_mode == 4  # still GUIDED
            assert c.command(176, 1, 17).result == 0  # BRAKE
            assert c.command(176, 1, 13).result == 3  # SPORT: a real Copter mode, not modelled
            assert c.command(176, 1, 99).result == 4  # no such mode: FAILED (GCS_MAVLINK::_set_mode_common)
        finally:
            c.close()


def test_px4_takeoff_below_the_vehicle_is_accepted_and_does_not_climb(scenario_path):
    """MAVSDK's p7 = 2.0 (AMSL) on a PX4 whose home is at 488 m: real PX4 SIH ACCEPTs and stays down (issue 12).

    PX4 navigator takeoff.cpp (Takeoff::set_takeoff_position): a target below the current
    altitude is clamped to it, with mavlink_log_critical "Already higher than takeoff altitude";
    Commander ACKs NAV_TAKEOFF as the switch to AUTO.TAKEOFF.
    """
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        try:
            assert wait_ready(c)
            assert c.command(400, 1).result == 0
            c.mav.command_long_send(1, 1, 22, 0, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, 2.0)
            got = c.collect_until(lambda ms: any(m.get_type() == "STATUSTEXT" and "takeoff" in m.text for m in ms), 2.0,
                                  ["COMMAND_ACK", "STATUSTEXT"])
            ack = next(m for m in got if m.get_type() == "COMMAND_ACK" and m.command == 22)
            assert ack.result == 0
            text = next(m for m in got if m.get_type() == "STATUSTEXT" and "takeoff" in m.text)
            assert (text.severity, text.text) == (2, "Already higher than takeoff altitude")
            assert c.wait("HEARTBEAT", 1.0, lambda m: m.custom_mode == PX4_TAKEOFF) is not None
            alts = [m.relative_alt for m in c.collect(1.5, "GLOBAL_POSITION_INT")]
            assert alts and max(alts) < 50  # mm: it does not climb
            assert bool(sim.fleet.armed[0]) and not sim.fleet.in_air()[0]
        finally:
            c.close()


def test_messages_for_other_sysids_are_ignored_on_a_shared_port(scenario_path):
    gcs = free_udp_base(1)
    with running_sim(scenario_path, count=3, gcs_port=gcs) as sim:
        c = Client(gcs, target=2)  # one GCS port shared by all three vehicles
        try:
            seen = {m.get_srcSystem() for m in c.collect(1.5, "HEARTBEAT")}
            assert seen == {1, 2, 3}
            acks = []
            for _ in range(3):
                # pymavlink's udpin answers the last sender only: send to every vehicle's GCS socket,
                # as MAVSDK does on a shared port
                for s in sim.gcs_sock:
                    c.conn.port.sendto(c.mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(c.mav),
                                       ("127.0.0.1", s.getsockname()[1]))
                acks += c.collect(0.3, "COMMAND_ACK")
            assert acks and {a.get_srcSystem() for a in acks} == {2}
            assert sim.fleet.armed.tolist() == [False, True, False]
            assert sim.stats["ignored_other_sysid"] >= 6
        finally:
            c.close()


def test_sysids_wrap_past_255_and_the_gcs_link_keeps_them_unique(scenario_path, tmp_path):
    assert [sysid_for(1, i) for i in (0, 254, 255, 256)] == [1, 255, 1, 2]
    assert sysid_for(200, 100) == 45
    big = tmp_path / "big.toml"
    big.write_text(scenario_path.read_text().replace("count = 6", "count = 300"))
    gcs = free_udp_base(1)
    with running_sim(big, count=300, gcs_port=gcs) as sim:
        assert sim.sysids[255] == 1
        assert sum(s is not None for s in sim.gcs_sock) == 255
        c = Client(sim.cfg.port_base + 299, target=sysid_for(1, 299))
        try:
            assert c.heartbeat() is not None
            assert wait_ready(c)
            assert c.command(400, 1).result == 0
            assert bool(sim.fleet.armed[299]) and not sim.fleet.armed[44]
        finally:
            c.close()


# ----------------------------------------------------------------------------- faults
def test_fault_loss_up(scenario_path):
    with running_sim(scenario_path, loss_up=0.5, seed=3) as sim:
        c = Client(sim.cfg.port_base)
        try:
            n = len(c.collect(2.0, "GLOBAL_POSITION_INT"))
        finally:
            c.close()
    assert 4 <= n <= 16  # about 10 of 20
    assert sim.stats["tx_dropped"] > 0


def test_fault_loss_down(scenario_path):
    with running_sim(scenario_path, loss_down=1.0) as sim:
        c = Client(sim.cfg.port_base)
        try:
            assert c.heartbeat() is not None  # vehicle -> client still flows
            assert c.command(400, 1, timeout=1.0) is None
            assert not sim.fleet.armed[0] and sim.stats["rx_dropped"] >= 2
        finally:
            c.close()


def test_fault_latency(scenario_path):
    with running_sim(scenario_path, latency_s=0.15) as sim:
        c = Client(sim.cfg.port_base)
        try:
            assert c.heartbeat() is not None
            assert wait_ready(c)
            c.collect(0.3)
            t0 = time.monotonic()
            c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            # wait_ready's REQUEST_MESSAGE ACKs may still be on their way (0.3 s round trip): the ARM's own
            ack = c.wait("COMMAND_ACK", 2.0, cond=lambda m: m.command == 400)
            rtt = time.monotonic() - t0
            assert ack is not None and ack.result == 0
            assert 0.29 <= rtt <= 0.8  # 0.15 s each way
        finally:
            c.close()


def test_fault_silence_then_back(scenario_path):
    with running_sim(scenario_path, faults=[_fault("silence", 1.0, 1.0)]) as sim:
        c = Client(sim.cfg.port_base)
        try:
            t0 = time.monotonic()
            got = c.collect(2.6, "GLOBAL_POSITION_INT")
        finally:
            c.close()
    stamps = np.array([m._timestamp for m in got]) - t0
    gaps = np.diff(stamps)
    assert gaps.max() >= 0.9, "no silence seen"
    assert (stamps > 2.1).any(), "did not come back"


def test_fault_reboot(scenario_path):
    with running_sim(scenario_path, faults=[_fault("reboot", 1.5, 0.5)]) as sim:
        c = Client(sim.cfg.port_base)
        try:
            assert wait_ready(c)
            assert c.command(400, 1).result == 0
            before = c.wait("ATTITUDE", 2.0)
            assert before.time_boot_ms < 1500
            after = c.wait("ATTITUDE", 3.0, lambda m: m.time_boot_ms < before.time_boot_ms)
            assert after is not None, "time_boot_ms did not restart"
            hb = c.heartbeat()
            assert not hb.base_mode & 128  # disarmed after the reboot
            assert wait_ready(c)  # after its new warm-up (tests/sitl/test_warmup.py)
            assert c.command(400, 1).result == 0
            assert c.command(400, 0).result == 0
            assert c.command(246, 1).result == 0  # a commanded reboot, disarmed: accepted
            assert c.command(400, 1, timeout=0.6) is None  # silent while rebooting
        finally:
            c.close()


def test_fault_gps_loss(scenario_path):
    with running_sim(scenario_path, faults=[_fault("gps_loss", 0.0, 2.5)]) as sim:
        c = Client(sim.cfg.port_base)
        try:
            got = c.collect(1.0)
            kinds = {m.get_type() for m in got}
            assert "GLOBAL_POSITION_INT" not in kinds and "LOCAL_POSITION_NED" not in kinds
            sys_status = next(m for m in got if m.get_type() == "SYS_STATUS")
            assert sys_status.onboard_control_sensors_present & 0x20
            assert not sys_status.onboard_control_sensors_health & 0x20
            assert next(m for m in got if m.get_type() == "GPS_RAW_INT").fix_type < 2
            # Refused without GPS: PX4 Commander::arm -> TRANSITION_DENIED -> TEMPORARILY_REJECTED.
            assert c.command(400, 1).result == 1
            assert c.wait("GLOBAL_POSITION_INT", 3.0) is not None  # back after 2.5 s
            assert c.command(400, 1).result == 0
        finally:
            c.close()


def test_signing_rejects_unsigned_commands_and_setpoints(scenario_path):
    with running_sim(scenario_path, signing_key=KEY) as sim:
        plain = Client(sim.cfg.port_base)
        try:
            hb = plain.wait("HEARTBEAT", 3.0)
            assert hb is not None  # pymavlink without a key still reads signed packets
            assert plain.command(400, 1, timeout=1.0) is None  # unsigned: dropped, no ACK
            plain.setpoint(vx=1.0)
        finally:
            plain.close()
        time.sleep(0.1)
        assert sim.stats["unsigned_rejected"] >= 2 and not sim.fleet.armed[0]
        signed = Client(sim.cfg.port_base, key=KEY)
        try:
            signed.conn.mav.signing.allow_unsigned_callback = None
            ack = signed.command(400, 1)
            assert ack is not None and ack.result == 0 and ack.get_signed()
        finally:
            signed.close()
        bad = Client(sim.cfg.port_base, key=bytes(32))
        try:
            assert bad.command(400, 0, timeout=1.0) is None  # wrong key
            assert sim.stats["bad_signature"] >= 1 and sim.fleet.armed[0]
        finally:
            bad.close()


def test_tlog_is_readable_by_mavutil(scenario_path, tmp_path):
    path = tmp_path / "run.tlog"
    with running_sim(scenario_path, tlog=str(path)) as sim:
        c = Client(sim.cfg.port_base)
        try:
            assert wait_ready(c)
            assert c.command(400, 1).result == 0
        finally:
            c.close()
    log = mavutil.mavlink_connection(str(path))
    kinds = []
    while (m := log.recv_match()) is not None:
        kinds.append(m.get_type())
    assert "COMMAND_LONG" in kinds and "COMMAND_ACK" in kinds and kinds.count("HEARTBEAT") >= 1


def _fault(kind: str, at: float, dur: float):
    from guidance.contracts.scenario import SitlFault

    return SitlFault(kind=kind, at_s=at, for_s=dur, ids=[1])
