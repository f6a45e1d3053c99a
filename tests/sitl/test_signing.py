"""MAVLink 2 signing at the stand-in: unsigned, wrongly signed, replayed and stale packets refused and counted.

The packets are built and signed by pymavlink's own MAVLink object (an implementation
independent of the stand-in's ``guidance.contracts.mavcodec``) and sent over real loopback
UDP to a vehicle's socket; its answers are read by a pymavlink client without a key.

The rules checked are the spec's (mavlink.io, guide/message_signing.html): the signature is
sha256_48(key + header + payload + CRC + link id + timestamp); the timestamp (10 us since
2015-01-01) must rise per (sysid, compid, link id) stream, so an old one is a replay; a new
stream is taken only if its timestamp is at most one minute behind the receiver's. With a
key, the stand-in takes unsigned only RADIO_STATUS and RADIO, ArduPilot's accept list
(GCS_Signing.cpp, accept_unsigned_callback).
"""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from guidance.contracts.mavcodec import NEW_STREAM_WINDOW, signing_timestamp
from guidance.runtime.ports import free_udp_port
from tests.sitl.conftest import Client, running_sim
from tests.support.wait import wait_until

KEY = bytes(range(32))
ARM, REQUEST_MESSAGE = 400, 512


def sender(key: bytes | None, link_id: int = 0, timestamp: int | None = None) -> mavlink.MAVLink:
    """A pymavlink MAVLink object (sysid 255, compid 190) that signs with ``key`` from ``timestamp``."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    return mav


def arm(mav: mavlink.MAVLink, value: float) -> bytes:
    return mav.command_long_encode(1, 1, ARM, 0, value, 0, 0, 0, 0, 0, 0).pack(mav)


def test_unsigned_commands_setpoints_and_everything_but_radio_status_are_refused_and_counted(scenario_path):
    with running_sim(scenario_path, signing_key=KEY) as sim:
        gcs = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            to = ("127.0.0.1", sim.local_ports()[0])
            plain = sender(None)
            st = dict(sim.stats)
            unsigned = [
                arm(plain, 1),
                plain.command_int_encode(1, 1, 0, ARM, 0, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain),
                plain.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 3, 0, 0, 0, 0, 0, 0, 0).pack(plain),
                plain.set_mode_encode(1, 1, 6 << 16).pack(plain),
                plain.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 1.0, 9).pack(plain),
                plain.heartbeat_encode(6, 8, 0, 0, 4).pack(plain),
                plain.param_request_list_encode(1, 1).pack(plain),
            ]
            for pkt in unsigned:
                out.sendto(pkt, to)
            out.sendto(plain.radio_status_encode(200, 190, 100, 90, 80, 0, 0).pack(plain), to)
            assert wait_until(lambda: sim.stats["unsigned_rejected"] == st["unsigned_rejected"] + len(unsigned), 3.0), \
                sim.stats
            assert wait_until(lambda: sim.stats["unsigned_accepted"] == st["unsigned_accepted"] + 1, 3.0)
            assert sim.stats["setpoints"] == st["setpoints"] and sim.stats["commands"] == st["commands"]
            assert not sim.fleet.armed[0] and sim.param_values[0]["MPC_XY_VEL_MAX"] != 1.0
            assert gcs.wait("COMMAND_ACK", 0.5) is None and gcs.wait("PARAM_VALUE", 0.2) is None
            # The same command signed is taken (the vehicle may still be warming up: any ACK will do).
            signed = sender(KEY)
            out.sendto(signed.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(signed), to)
            ack = gcs.wait("COMMAND_ACK", 3.0, lambda m: m.command == REQUEST_MESSAGE)
            assert ack is not None and ack.result == 0 and ack.get_msgbuf()[2] & 1  # sent signed too
        finally:
            out.close()
            gcs.close()


def test_replayed_forged_and_stale_signed_packets_are_refused_and_counted(scenario_path):
    with running_sim(scenario_path, signing_key=KEY) as sim:
        gcs = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        to = ("127.0.0.1", sim.local_ports()[0])

        def ack_of(pkt: bytes, timeout: float = 2.0):
            out.sendto(pkt, to)
            return gcs.wait("COMMAND_ACK", timeout, lambda m: m.command == ARM)

        try:
            assert wait_until(lambda: sim.vehicles.ready[0], 5.0)  # past the warm-up: arming is possible
            good = sender(KEY)
            armed_pkt = arm(good, 1)
            assert ack_of(armed_pkt).result == 0 and sim.fleet.armed[0]
            assert ack_of(arm(good, 0)).result == 0 and not sim.fleet.armed[0]  # on the ground: disarmed
            # The captured arm, sent again: its timestamp is older than the stream's last one.
            st = dict(sim.stats)
            assert ack_of(armed_pkt, 1.0) is None
            assert sim.stats["replayed"] == st["replayed"] + 1 and not sim.fleet.armed[0]
            # A forged packet (wrong key) on the same stream, stamped far ahead, cannot move the
            # stream on: the signature is checked before the timestamp.
            forged = sender(bytes(32), timestamp=signing_timestamp() + 10**9)
            assert ack_of(arm(forged, 1), 1.0) is None
            assert sim.stats["bad_signature"] == st["bad_signature"] + 1 and not sim.fleet.armed[0]
            assert ack_of(arm(good, 1)).result == 0 and sim.fleet.armed[0]
            # A new stream (link id 7) more than a minute behind is refused; one 30 s behind is taken.
            old = sender(KEY, link_id=7, timestamp=signing_timestamp() - NEW_STREAM_WINDOW - 200_000)
            assert ack_of(arm(old, 0), 1.0) is None
            assert sim.stats["too_old"] == st["too_old"] + 1 and sim.fleet.armed[0]
            recent = sender(KEY, link_id=8, timestamp=signing_timestamp() - NEW_STREAM_WINDOW // 2)
            assert ack_of(arm(recent, 0)).result == 0 and not sim.fleet.armed[0]
            assert sim.stats["unsigned_rejected"] == st["unsigned_rejected"]
        finally:
            out.close()
            gcs.close()


def _timestamp(msg) -> int:
    """The signing timestamp of a received signed pymavlink message (10 us units)."""
    return int.from_bytes(msg.get_msgbuf()[-12:-6], "little")


def test_a_packet_accepted_on_one_link_is_refused_when_replayed_on_the_other(scenario_path):
    """ArduPilot keeps one signing stream table for all its links (GCS_Signing.cpp): a signed
    command captured on the API link and sent again to the GCS link is a replay there too."""
    gcs_port = free_udp_port()
    with running_sim(scenario_path, signing_key=KEY, gcs_port=gcs_port) as sim:
        api = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        to_api = ("127.0.0.1", sim.local_ports()[0])
        to_gcs = ("127.0.0.1", sim.transport.gcs_sock[0].getsockname()[1])
        try:
            assert wait_until(lambda: sim.vehicles.ready[0], 5.0)
            good = sender(KEY)
            armed_pkt = arm(good, 1)
            out.sendto(armed_pkt, to_api)
            assert api.wait("COMMAND_ACK", 2.0, lambda m: m.command == ARM).result == 0 and sim.fleet.armed[0]
            out.sendto(arm(good, 0), to_api)
            assert api.wait("COMMAND_ACK", 2.0, lambda m: m.command == ARM).result == 0 and not sim.fleet.armed[0]
            st = dict(sim.stats)
            out.sendto(armed_pkt, to_gcs)
            assert wait_until(lambda: sim.stats["replayed"] == st["replayed"] + 1, 3.0), sim.stats
            assert not sim.fleet.armed[0]
        finally:
            out.close()
            api.close()


def test_the_stand_in_signs_past_the_newest_timestamp_it_accepted(scenario_path):
    """The spec, the C library and pymavlink raise their own timestamp to the newest accepted one:
    a ground station whose clock runs 2 minutes ahead must find the stand-in's telemetry no
    stream over a minute behind its own timestamp (pymavlink's new-stream rule)."""
    with running_sim(scenario_path, signing_key=KEY) as sim:
        api = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            ahead = signing_timestamp() + 2 * NEW_STREAM_WINDOW
            fast = sender(KEY, timestamp=ahead)
            out.sendto(fast.command_long_encode(1, 1, REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(fast),
                       ("127.0.0.1", sim.local_ports()[0]))
            ack = api.wait("COMMAND_ACK", 3.0, lambda m: m.command == REQUEST_MESSAGE)
            assert ack is not None and ack.result == 0
            assert _timestamp(ack) > ahead  # the answer, and everything after it
            hb = api.wait("HEARTBEAT", 3.0)
            assert hb is not None and _timestamp(hb) > ahead
        finally:
            out.close()
            api.close()
