"""Hostile MAVLink into the bridge's vehicle socket (the pymavlink link's udpin), over real loopback UDP.

A bounded hypothesis fuzz of random and mutated MAVLink 2 datagrams: frames of the messages
the link reads with random fields and another system's id, the vehicle's own frames with a
bad CRC, cut short, padded past their length or with a wrong length byte, and plain garbage.
Each datagram must leave a count (``received``, ``skipped`` or ``Telemetry.rejected``), no
``pump()`` may raise, and the vehicle (a pymavlink peer, sysid 3) must be read as before:
same system, its next position taken exactly. Signed, the fuzz adds forged signed frames
with the vehicle's own ids and link id, stamped anywhere up to 2^48 - 1: pymavlink's
``check_signature`` records a stream's timestamp before it checks the signature, so one of
them would have locked every genuine packet after it out; the link checks signature first
(``mavcodec.SignatureCheck``). No fuzz datagram (sent from a second socket) may make its
sender a destination of the link's writes.
"""

from __future__ import annotations

import math
import socket

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil

from adapters.links.pymavlink_link import PymavlinkLink
from adapters.urls import parse_url
from guidance.contracts.mavcodec import Signer, frame, msg_type, parse, signing_timestamp
from guidance.runtime.ports import free_udp_port
from tests.adapters.links.test_pymavlink_link import KEY, poll, px4_heartbeat

mavlink = mavutil.mavlink
# What the link acts on: HEARTBEAT, GLOBAL_POSITION_INT, COMMAND_ACK, PARAM_VALUE, HOME_POSITION,
# STATUSTEXT, GPS_RAW_INT, EKF_STATUS_REPORT; plus two it skips (LOCAL_POSITION_NED, ATTITUDE).
READ = (0, 33, 77, 22, 242, 253, 24, 193, 32, 30)
VEHICLE = 3


def counted(link: PymavlinkLink) -> int:
    return link.received + link.skipped + link.telem.rejected


@st.composite
def hostile_datagram(draw, link_id: int | None = None) -> bytes:
    """link_id: the vehicle's signing link id, for forged signed frames on its own stream (signed fuzz only)."""
    kind = draw(st.sampled_from(("other", "mutated", "garbage") + (() if link_id is None else ("forged",) * 2)))
    if kind == "garbage":
        return draw(st.binary(min_size=0, max_size=600))
    mt = msg_type(draw(st.sampled_from(READ)))
    payload = (draw(st.binary(max_size=mt.layout.size)) + bytes(mt.layout.size))[:mt.layout.size]
    sysid = draw(st.integers(0, 255).filter(lambda s: s != VEHICLE)) if kind == "other" else VEHICLE
    if kind == "forged":  # the vehicle's ids and link id, a wrong key, stamped up to 2^48 - 1
        forger = Signer(draw(st.binary(min_size=32, max_size=32).filter(lambda k: k != KEY)), link_id)
        forger.timestamp = draw(st.sampled_from((2**48 - 2, signing_timestamp() + 10**8))
                                | st.integers(0, 2**48 - 2))
        return frame(mt, payload, draw(st.integers(0, 255)), VEHICLE, 1, forger)
    pkt = frame(mt, payload, draw(st.integers(0, 255)), sysid, 1)
    if kind == "other":
        return pkt
    mutation = draw(st.sampled_from(("flip", "truncate", "oversize", "length")))
    if mutation == "flip":  # a bad CRC: the last two bytes, or the payload they cover
        at = draw(st.integers(10, len(pkt) - 1))
        return pkt[:at] + bytes([pkt[at] ^ draw(st.integers(1, 255))]) + pkt[at + 1:]
    if mutation == "truncate":
        return pkt[:draw(st.integers(1, len(pkt) - 1))]
    if mutation == "oversize":
        return pkt + draw(st.binary(min_size=1, max_size=1200).filter(lambda b: b[0] not in (0xFD, 0xFE)))
    return pkt[:1] + bytes([(pkt[1] + draw(st.integers(1, 255))) & 0xFF]) + pkt[2:]


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_fuzzed_datagrams_are_all_counted_and_the_vehicle_is_read_as_before(key):
    """Signed, the fuzz's unsigned frames (the vehicle's own id included) and its forged ones are all refused."""
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), resend_s=0.1, tries=3, signing_key=key)
    link.open()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=VEHICLE, source_component=1)
    if key:
        peer.setup_signing(key, sign_outgoing=True)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        px4_heartbeat(peer)
        assert poll(link, lambda: link.telem.sysid == VEHICLE)
        lost: list[bytes] = []
        sent: list[bytes] = []

        @settings(max_examples=200, deadline=None, derandomize=True,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
        @given(data=hostile_datagram(peer.mav.signing.link_id if key else None))
        def one(data: bytes) -> None:
            before = counted(link)
            out.sendto(data, ("127.0.0.1", port))
            sent.append(data)
            if not poll(link, lambda: counted(link) > before, timeout=2.0):
                lost.append(data)

        one()
        assert not lost, f"{len(lost)} datagrams left no count, e.g. {lost[0].hex()}"
        assert link.telem.sysid == VEHICLE and link.telem.rejected > 0
        # Only the vehicle is a destination of the link's writes, not the fuzz's socket.
        # Only the vehicle is a destination of the link's writes; the fuzz's socket too only if, unsigned, it
        # sent a whole packet with the vehicle's id (which, unsigned, nothing tells from the vehicle's own).
        vehicle, fuzzer = ("127.0.0.1", peer.port.getsockname()[1]), ("127.0.0.1", out.getsockname()[1])
        spoofed = any(p.sysid == VEHICLE for d in sent for p in parse(d))
        assert link.conn.clients == ({vehicle, fuzzer} if spoofed and not key else {vehicle}), link.conn.clients
        if key:
            assert link.signature_refused.get("bad_signature", 0) > 0
            assert len(link._sigcheck.streams) == 1  # the vehicle's: forged frames add none
        # The vehicle's next heartbeat and position are read exactly.
        px4_heartbeat(peer, armed=True)
        peer.mav.global_position_int_send(90_000, 473_977_420, 85_455_940, 500_000, 2_500, 120, -40, 5, 9000)
        assert poll(link, lambda: link.telem.armed and link.telem.time_boot_ms == 90_000)
        t = link.telem
        assert math.isclose(t.lat_deg, 47.397742) and math.isclose(t.lon_deg, 8.545594) and t.rel_alt_m == 2.5
        assert (t.vn, t.ve, t.vd) == (1.2, -0.4, 0.05)
    finally:
        out.close()
        peer.close()
        link.close()


@pytest.fixture
def signed_pair():
    """A signed link (udpin) and the vehicle (sysid 3, compid 1), a pymavlink peer signing with the same key."""
    port = free_udp_port()
    link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"), resend_s=0.1, tries=3, signing_key=KEY)
    link.open()
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=VEHICLE, source_component=1)
    peer.setup_signing(KEY, sign_outgoing=True)
    yield link, peer
    peer.close()
    link.close()


def test_a_forged_position_stamped_2_48_minus_1_does_not_lock_the_vehicle_out(signed_pair):
    """One GLOBAL_POSITION_INT with the vehicle's sysid, compid and link id, a wrong key and the last
    timestamp there is: refused, and the genuine positions after it are taken (pymavlink alone
    would have recorded 2^48 - 1 for the stream and refused them all as old)."""
    link, peer = signed_pair
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.sysid == VEHICLE)
    forger = Signer(bytes(32), peer.mav.signing.link_id)
    forger.timestamp = 2**48 - 2
    gpi = msg_type(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
    peer.write(frame(gpi, gpi.pack(1, 0, 0, 0, 0, 0, 0, 0, 0), 0, VEHICLE, 1, forger))
    assert poll(link, lambda: link.signature_refused.get("bad_signature") == 1)
    for k in range(3):
        peer.mav.global_position_int_send(1000 + k, 473_977_420, 85_455_940, 500_000, 2_500, 0, 0, 0, 0)
    assert poll(link, lambda: link.telem.pos_count == 3 and link.telem.time_boot_ms == 1002), link.signature_refused


def test_the_link_signs_past_the_newest_timestamp_it_accepted_and_at_least_the_wall_clock(signed_pair):
    """As pymavlink and the C library do: a vehicle whose clock runs 2 minutes ahead gets setpoints
    stamped past its own packets; a link quiet for long still signs at least at the wall clock."""
    link, peer = signed_pair
    ahead = signing_timestamp() + 12_000_000  # 2 minutes
    peer.mav.signing.timestamp = ahead
    px4_heartbeat(peer)
    assert poll(link, lambda: link.telem.sysid == VEHICLE)
    link.send_velocity(1.0, 0.0, 0.0)
    m = peer.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=True, timeout=3.0)
    assert m is not None and int.from_bytes(m.get_msgbuf()[-12:-6], "little") > ahead
    link.conn.mav.signing.timestamp = 1  # as if quiet since 2015: the next pump raises it to the clock
    before = signing_timestamp()
    link.pump()
    assert link.conn.mav.signing.timestamp >= before
