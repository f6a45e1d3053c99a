"""The pymavlink back end against a MAVLink peer on real loopback UDP sockets.

The peer is a plain pymavlink endpoint playing the vehicle's side of the protocol, so the
bytes the link sends are parsed by an independent MAVLink parser, and the link parses
bytes it did not build.
"""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil  # noqa: E402  (after adapters: MAVLink 2)

from adapters.links.pymavlink_link import TYPE_MASK_VELOCITY, PymavlinkLink, px4_custom_mode
from adapters.urls import parse_url
from guidance.runtime.ports import free_udp_port

mavlink = mavutil.mavlink
KEY = bytes(range(32))


def poll(link: PymavlinkLink, cond, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        link.pump()
        link.service(time.monotonic())
        if cond():
            return True
        time.sleep(0.01)
    return False


def recv(peer, kind: str, timeout: float = 3.0, link: PymavlinkLink | None = None, command: int | None = None):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if link:
            link.service(time.monotonic())
        m = peer.recv_match(type=kind, blocking=True, timeout=0.05)
        if m is not None and (command is None or m.command == command):
            return m
    return None


@pytest.fixture
def pair():
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), resend_s=0.1, tries=3)
    link.open()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    yield link, peer
    peer.close()
    link.close()


def px4_heartbeat(peer, armed=False, main=4, sub=3):
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, px4_custom_mode(main, sub),
                            mavlink.MAV_STATE_ACTIVE)


def test_heartbeat_position_and_setpoint_bytes(pair):
    link, peer = pair
    px4_heartbeat(peer, armed=True, main=6)
    peer.mav.global_position_int_send(5000, int(47.397742e7), int(8.545594e7), 498_000, 10_000, 150, -250, 30, 0)
    assert poll(link, lambda: link.telem.pos_count == 1)
    t = link.telem
    assert (t.sysid, t.autopilot, t.armed, t.external, t.mode) == (3, "px4", True, True, "OFFBOARD")
    assert (t.lat_deg, t.lon_deg) == pytest.approx((47.397742, 8.545594), abs=1e-7)
    assert (t.alt_amsl_m, t.rel_alt_m) == pytest.approx((498.0, 10.0))
    assert (t.vn, t.ve, t.vd) == pytest.approx((1.5, -2.5, 0.3))
    link.send_velocity(1.25, -0.5, 0.1)
    m = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
    assert m is not None
    assert (m.target_system, m.target_component, m.coordinate_frame, m.type_mask) == (3, 1, 1, 3527)
    assert TYPE_MASK_VELOCITY == 3527
    assert (m.vx, m.vy, m.vz) == pytest.approx((1.25, -0.5, 0.1))
    assert m.get_srcSystem() == 245


def test_other_systems_and_gcs_are_ignored(pair):
    link, peer = pair
    peer.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    assert not poll(link, lambda: link.telem.hb_count > 0, timeout=0.3)
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.hb_count == 1)
    peer.mav.srcSystem = 9  # a second vehicle on the same port
    peer.mav.global_position_int_send(1, 0, 0, 0, 0, 0, 0, 0, 0)
    assert not poll(link, lambda: link.telem.pos_count > 0, timeout=0.3)


def test_command_denied_is_named_and_unanswered_times_out(pair):
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.hb_count == 1)
    p = link.arm()
    m = recv(peer, "COMMAND_LONG", link=link, command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert (m.command, m.param1, m.target_system) == (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 3)
    peer.mav.command_ack_send(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_DENIED)
    assert poll(link, lambda: p.done)
    assert (p.ok, p.result) == (False, "MAV_RESULT_DENIED")
    # No answer: resent with a growing confirmation field, then a bounded timeout.
    p = link.takeoff(5.0)
    confirmations = []
    end = time.monotonic() + 3.0
    while not p.done and time.monotonic() < end:
        link.pump()
        link.service(time.monotonic())
        m = peer.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.02)
        if m is not None and m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            assert m.command == mavlink.MAV_CMD_NAV_TAKEOFF and math.isnan(m.param7)  # PX4: MIS_TAKEOFF_ALT
            confirmations.append(m.confirmation)
    assert p.done and not p.ok and p.result.startswith("TIMEOUT")
    assert confirmations == [0, 1, 2]


def test_param_set_confirmed_by_echo(pair):
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.hb_count == 1)
    p = link.prepare_takeoff(7.5)
    m = recv(peer, "PARAM_SET", link=link)
    assert m.param_id == "MIS_TAKEOFF_ALT" and m.param_value == pytest.approx(7.5)
    peer.mav.param_value_send(b"MIS_TAKEOFF_ALT", 2.5, mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)  # not the value asked
    assert not poll(link, lambda: p.done, timeout=0.15)
    peer.mav.param_value_send(b"MIS_TAKEOFF_ALT", 7.5, mavlink.MAV_PARAM_TYPE_REAL32, 1, 0)
    assert poll(link, lambda: p.done) and p.ok


def test_ardupilot_modes_and_takeoff(pair):
    link, peer = pair
    peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0)
    assert poll(link, lambda: link.telem.hb_count == 1)
    assert (link.telem.autopilot, link.telem.mode, link.telem.external) == ("ardupilot", "GUIDED", True)
    # ArduPilot streams telemetry only when asked: the link asks until positions arrive.
    m = recv(peer, "REQUEST_DATA_STREAM", link=link)
    assert m is not None and m.start_stop == 1 and m.req_message_rate == 10
    link.takeoff(6.0)
    m = recv(peer, "COMMAND_LONG", link=link, command=mavlink.MAV_CMD_NAV_TAKEOFF)
    assert m.command == mavlink.MAV_CMD_NAV_TAKEOFF and m.param7 == pytest.approx(6.0)
    link.end_action("hold")
    m = recv(peer, "COMMAND_LONG", link=link, command=mavlink.MAV_CMD_DO_SET_MODE)
    assert (m.command, m.param2) == (mavlink.MAV_CMD_DO_SET_MODE, 5.0)  # LOITER


def test_reboot_detected_from_time_boot_ms(pair):
    link, peer = pair
    px4_heartbeat(peer)
    peer.mav.global_position_int_send(60_000, 0, 0, 0, 0, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.pos_count == 1)
    peer.mav.global_position_int_send(60_100, 0, 0, 0, 0, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.pos_count == 2) and link.telem.reboots == 0
    peer.mav.global_position_int_send(1_200, 0, 0, 0, 0, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.pos_count == 3) and link.telem.reboots == 1



def test_a_position_read_late_is_stamped_with_its_arrival(pair):
    """A bridge whose loop is busy reads a datagram late: the position is as old as its arrival
    (the kernel's SO_TIMESTAMPNS, socket(7)), not its reading, so guidance ages it right."""
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.sysid == 3)
    sent_wall, sent_mono = time.time(), time.monotonic()
    peer.mav.global_position_int_send(60_000, 473977420, 85455940, 498000, 10000, 0, 0, 0, 0)
    time.sleep(0.4)  # the loop is busy: the datagram waits in the socket's queue
    read_wall = time.time()
    assert poll(link, lambda: link.telem.pos_count == 1)
    assert link.telem.pos_rx_wall == pytest.approx(sent_wall, abs=0.05)
    assert read_wall - link.telem.pos_rx_wall > 0.35
    assert link.telem.pos_rx == pytest.approx(sent_mono, abs=0.05)  # the monotonic stamp moved back with it
    # read at once, it is stamped at once
    sent_wall = time.time()
    peer.mav.global_position_int_send(60_100, 473977420, 85455940, 498000, 10000, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.pos_count == 2)
    assert link.telem.pos_rx_wall == pytest.approx(sent_wall, abs=0.05)

def test_signing_both_directions():
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), signing_key=KEY)
    link.open()
    unsigned = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    signed.setup_signing(KEY, sign_outgoing=True)
    wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    wrong.setup_signing(bytes(32), sign_outgoing=True)
    try:
        px4_heartbeat(unsigned)
        px4_heartbeat(wrong)
        assert not poll(link, lambda: link.telem.hb_count > 0, timeout=0.5)
        px4_heartbeat(signed)
        assert poll(link, lambda: link.telem.hb_count == 1)
        # The link's setpoints are signed with the key: the keyed peer accepts them...
        link.send_velocity(0.5, 0.0, 0.0)
        m = recv(signed, "SET_POSITION_TARGET_LOCAL_NED")
        assert m is not None and m._signed
        # ...and a peer that requires a different key refuses them.
        px4_heartbeat(wrong)
        time.sleep(0.05)
        link.pump()
        link.send_velocity(0.5, 0.0, 0.0)  # goes to the last sender, the wrong-key peer
        assert recv(wrong, "SET_POSITION_TARGET_LOCAL_NED", timeout=0.5) is None
    finally:
        for c in (unsigned, signed, wrong):
            c.close()
        link.close()


def test_signed_fast_velocity_packet_is_pymavlink_bytes_on_one_timestamp_stream():
    """Signed, the fast setpoint is pymavlink's signed packet byte for byte, and both count one timestamp on.

    MAVLink signing (mavlink.io, Message Signing): the timestamp must rise on every packet of a
    (sysid, compid, link id) stream, so the fast path signs on pymavlink's own signing state.
    """
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), signing_key=KEY)
    link.open()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    peer.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None)
    try:
        px4_heartbeat(peer)
        assert poll(link, lambda: link.telem.sysid == 3)
        assert link._fast_out and not link._gpi_direct  # a signed link's input is verified by pymavlink
        mav = link.conn.mav
        for k in range(20):
            ts = mav.signing.timestamp
            ours = link.velocity_packet(1000 + k, 0.5 * k, -1.0, 0.25)
            assert mav.signing.timestamp == ts + 1
            mav.signing.timestamp = ts
            ref = mav.set_position_target_local_ned_encode(1000 + k, 3, link._compid, mavlink.MAV_FRAME_LOCAL_NED,
                                                           TYPE_MASK_VELOCITY, 0, 0, 0, 0.5 * k, -1.0, 0.25,
                                                           0, 0, 0, 0, 0).pack(mav)
            assert ours == ref and mav.signing.timestamp == ts + 1
        # Sent, they verify at a peer that takes signed packets only, with rising timestamps.
        for _ in range(5):
            link.send_velocity(1.0, 0.0, 0.0)
        got = [recv(peer, "SET_POSITION_TARGET_LOCAL_NED") for _ in range(5)]
        assert all(m is not None and m._signed for m in got)
        assert peer.mav.signing.goodsig_count >= 5 and peer.mav.signing.badsig_count == 0
    finally:
        peer.close()
        link.close()


def test_other_sysid_packets_and_garbage_are_counted(pair):
    """Every datagram leaves a trace: decoded (``received``), skipped, or ``Telemetry.rejected``."""
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.sysid == 3)
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{link.url.port}", source_system=9, source_component=1)
    try:
        r0 = link.telem.rejected
        other.mav.global_position_int_send(1, 2, 3, 4, 5, 6, 7, 8, 9)
        other.mav.command_ack_send(400, 0)
        assert poll(link, lambda: link.telem.rejected == r0 + 2)
        assert link.telem.pos_count == 0
        other.write(b"\xfd\x09garbage that is no packet")
        assert poll(link, lambda: link.telem.rejected > r0 + 2)
    finally:
        other.close()


def test_fast_velocity_packet_is_pymavlink_bytes(pair):
    """The directly packed setpoint equals pymavlink's encode + pack at the same seq, for many values."""
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.sysid == 3)
    assert link._fast_out and link._fast_in
    mav = link.conn.mav
    import random

    rnd = random.Random(5)
    for k in range(300):
        mav.seq = rnd.randrange(256)
        vn, ve, vd = (rnd.uniform(-12, 12) for _ in range(3))
        if k % 50 == 0:
            vn = ve = vd = 0.0
        boot = rnd.randrange(2**32)
        ours = link.velocity_packet(boot, vn, ve, vd)
        ref = mav.set_position_target_local_ned_encode(boot, 3, link._compid, mavlink.MAV_FRAME_LOCAL_NED,
                                                       TYPE_MASK_VELOCITY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0).pack(mav)
        assert ours == ref
    # sending advances the sequence like MAVLink.send, and the peer parses what arrives
    mav.seq = 254
    for _ in range(3):
        link.send_velocity(1.5, -2.0, 0.25)
    assert mav.seq == 1
    seqs = []
    for _ in range(3):
        m = recv(peer, "SET_POSITION_TARGET_LOCAL_NED")
        assert m is not None and (m.vx, m.vy, m.vz) == pytest.approx((1.5, -2.0, 0.25))
        seqs.append(m.get_seq())
    assert seqs == [254, 255, 0]


def test_bundled_datagram_decodes_only_what_the_bridge_uses(pair):
    """Several packets in one datagram (as PX4 and the stand-in send them): each is seen, the ignored ones skipped,
    and a corrupted GLOBAL_POSITION_INT counted as rejected."""
    link, peer = pair
    px4_heartbeat(peer, armed=True)
    assert poll(link, lambda: link.telem.sysid == 3)
    vm = peer.mav

    def pk(msg):
        return msg.pack(vm)

    gpi = vm.global_position_int_encode(1234, 473977420, 85455940, 498000, 10000, 120, -340, 5, 0)
    att = vm.attitude_encode(1234, 0.1, 0.2, 0.3, 0, 0, 0)
    lpn = vm.local_position_ned_encode(1234, 1, 2, 3, 4, 5, 6)
    home = vm.home_position_encode(473977000, 85455000, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    datagram = pk(att) + pk(gpi) + pk(lpn) + pk(home)
    seen = []
    link.on_position = lambda t: seen.append((t.time_boot_ms, t.lat_deg, t.lon_deg, t.alt_amsl_m, t.rel_alt_m, t.vn, t.ve, t.vd))
    peer.port.sendto(datagram, peer.destination_addr)
    assert poll(link, lambda: link.telem.home is not None)
    assert len(seen) == 1 and seen[0] == pytest.approx((1234, 47.397742, 8.545594, 498.0, 10.0, 1.2, -3.4, 0.05))
    assert link.telem.home == pytest.approx((47.3977, 8.5455, 488.0))
    assert link.skipped >= 2
    # zero-trimmed payload (velocities and hdg 0): still decoded
    gpi0 = vm.global_position_int_encode(1300, 473977420, 85455940, 498000, 10000, 0, 0, 0, 0)
    peer.port.sendto(pk(gpi0), peer.destination_addr)
    assert poll(link, lambda: len(seen) == 2)
    assert seen[1][0] == 1300 and seen[1][5:] == (0.0, 0.0, 0.0)
    # a flipped payload bit: CRC fails, rejected, telemetry unchanged
    bad = bytearray(pk(vm.global_position_int_encode(1400, 1, 2, 3, 4, 5, 6, 7, 0)))
    bad[12] ^= 0x10
    before = link.telem.rejected
    peer.port.sendto(bytes(bad), peer.destination_addr)
    assert poll(link, lambda: link.telem.rejected > before)
    assert len(seen) == 2 and link.telem.time_boot_ms == 1300
    # the link still answers the peer (its address was learnt from the datagrams)
    link.send_velocity(0.5, 0.0, 0.0)
    assert recv(peer, "SET_POSITION_TARGET_LOCAL_NED") is not None


def test_quiet_streams_asks_off_and_repeats_only_while_they_arrive():
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), quiet_streams=(32, 30))
    link.open()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=3, source_component=1)
    try:
        px4_heartbeat(peer)
        assert poll(link, lambda: link.telem.sysid == 3)
        def quiet_request(timeout):  # SET_MESSAGE_INTERVAL for one of the quiet ids (not the GPI request)
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                m = recv(peer, "COMMAND_LONG", timeout=0.05, link=link, command=511)
                if m is not None and int(m.param1) in (30, 32):
                    return m
            return None

        # nothing asked before positions flow
        assert quiet_request(0.3) is None
        peer.mav.global_position_int_send(10, 473977420, 85455940, 498000, 10000, 0, 0, 0, 0)
        assert poll(link, lambda: link.telem.pos_count == 1)
        asked = set()
        end = time.monotonic() + 3
        while len(asked) < 2 and time.monotonic() < end:
            m = quiet_request(0.2)
            if m is not None:
                assert m.param2 == -1
                asked.add(int(m.param1))
        assert asked == {30, 32}
        # ATTITUDE keeps coming, LOCAL_POSITION_NED stopped: the next request is for ATTITUDE only
        peer.mav.attitude_send(20, 0, 0, 0, 0, 0, 0)
        assert poll(link, lambda: 30 in link._quiet_seen)
        link._next_quiet = 0.0
        m = quiet_request(1.0)
        assert m is not None and int(m.param1) == 30
        link._next_quiet = 0.0
        assert quiet_request(0.3) is None  # nothing seen since
        assert link._quiet_tries == 2
    finally:
        peer.close()
        link.close()


def test_readiness_messages_are_recorded_and_null_home_refused(pair):
    """STATUSTEXT (with its severity), GPS_RAW_INT fix_type, EKF_STATUS_REPORT flags and HOME_POSITION reach
    Telemetry through the fast UDP path; a HOME_POSITION at lat = lon = 0 is not a home. The link asks for
    HOME_POSITION (REQUEST_MESSAGE 242) while it has none, and for GLOBAL_POSITION_INT at the telemetry rate
    (SET_MESSAGE_INTERVAL) once the link is up; ArduPilot also gets REQUEST_DATA_STREAM."""
    link, peer = pair
    peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_STANDBY)
    assert poll(link, lambda: link.telem.hb_count == 1)
    asked = set()
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not {"interval", "stream", "home"} <= asked:
        link.service(time.monotonic())
        m = peer.recv_match(type=["COMMAND_LONG", "REQUEST_DATA_STREAM"], blocking=True, timeout=0.05)
        if m is None:
            continue
        if m.get_type() == "REQUEST_DATA_STREAM":
            asked.add("stream")
        elif m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and int(m.param1) == 33:
            assert m.param2 == pytest.approx(1e5)  # 10 Hz
            asked.add("interval")
        elif m.command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == 242:
            asked.add("home")
    assert asked == {"interval", "stream", "home"}, asked
    peer.mav.home_position_send(0, 0, 0, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    peer.mav.gps_raw_int_send(0, 0, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
    peer.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, b"PreArm: AHRS: waiting for home")
    peer.mav.ekf_status_report_send(0x07, 0, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.statustext and link.telem.ekf_flags == 7)
    t = link.telem
    assert t.home is None and t.fix_type == 0
    assert t.statustext == ["PreArm: AHRS: waiting for home"] and t.statustext_meta[0][1] == 2
    assert t.texts_since(0.0) == ["PreArm: AHRS: waiting for home"]
    peer.mav.home_position_send(int(47.397742e7), int(8.545594e7), 488_000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    peer.mav.gps_raw_int_send(0, 3, int(47.397742e7), int(8.545594e7), 488_000, 100, 100, 0, 0, 12)
    assert poll(link, lambda: link.telem.home is not None and link.telem.fix_type == 3)
    assert link.telem.home == pytest.approx((47.397742, 8.545594, 488.0))


def test_chunked_statustext_is_joined(pair):
    """A MAVLink 2 STATUSTEXT longer than 50 bytes arrives in chunks of one nonzero ``id`` (``chunk_seq`` 0, 1, ...;
    the last chunk shorter than 50 bytes: common.xml, STATUSTEXT). PX4 sends its 51-byte "Arming denied: Resolve
    system health failures first" that way; pymavlink hands over the chunks one by one, the link joins them."""
    link, peer = pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.hb_count == 1)
    text = b"Arming denied: Resolve system health failures first"
    assert len(text) == 51
    peer.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, text[:50], 7, 0)
    peer.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, text[50:], 7, 1)
    peer.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"Armed by external command", 0, 0)
    assert poll(link, lambda: len(link.telem.statustext) == 2)
    assert link.telem.statustext == [text.decode(), "Armed by external command"]
    assert [sev for _, sev in link.telem.statustext_meta] == [mavlink.MAV_SEVERITY_CRITICAL, mavlink.MAV_SEVERITY_INFO]
