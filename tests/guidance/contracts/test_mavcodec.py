"""The fast MAVLink codec against pymavlink, both ways: fields, bytes, signatures, CRC.

pymavlink is the independent reference: what mavcodec frames, pymavlink's parser reads to
the same fields; what pymavlink packs, mavcodec parses to the same fields and, zero-trimmed,
frames to the same bytes.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")  # mavutil's connections speak MAVLink 2 (signing needs it)

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from guidance.contracts.mavcodec import Signer, frame, msg_type, parse, trim, verify_signature  # noqa: E402
from guidance.runtime.ports import free_udp_port  # noqa: E402

KEY = bytes(range(32))

# One message of each kind the bridge and the stand-in exchange; floats exact in float32.
MESSAGES = {
    "SET_POSITION_TARGET_LOCAL_NED": dict(
        time_boot_ms=123456, target_system=3, target_component=1, coordinate_frame=1, type_mask=3527,
        x=0.0, y=0.0, z=0.0, vx=1.25, vy=-2.5, vz=0.125, afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0),
    "COMMAND_LONG": dict(
        target_system=3, target_component=1, command=400, confirmation=2,
        param1=1.0, param2=0.0, param3=0.0, param4=0.0, param5=0.0, param6=0.0, param7=0.0),
    "HEARTBEAT": dict(type=2, autopilot=12, base_mode=217, custom_mode=6 << 16, system_status=4, mavlink_version=3),
    "GLOBAL_POSITION_INT": dict(
        time_boot_ms=1234, lat=473977420, lon=85455940, alt=488000, relative_alt=1500, vx=10, vy=-20, vz=30, hdg=9000),
}
IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in MESSAGES}


def pymavlink_message(name: str, values: dict):
    """pymavlink's message object for ``values`` (its constructor takes fields in definition order)."""
    cls = mavlink.mavlink_map[IDS[name]]
    return cls(*(values[f] for f in cls.fieldnames))


def fields_of(msg, names) -> dict:
    return {f: getattr(msg, f) for f in names}


@pytest.fixture
def signing_peer():
    """A pymavlink connection with ``setup_signing`` (it never sends: only its MAVLink object is used)."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{free_udp_port()}", source_system=255, source_component=190,
                                      dialect="ardupilotmega")
    conn.setup_signing(KEY, sign_outgoing=True, allow_unsigned_callback=None)
    yield conn
    conn.close()


@pytest.mark.parametrize("name", list(MESSAGES))
@pytest.mark.parametrize("trimmed", [False, True], ids=["untrimmed", "trimmed"])
def test_mavcodec_frames_decode_in_pymavlink_to_the_same_fields(name, trimmed):
    mt = msg_type(IDS[name])
    values = MESSAGES[name]
    payload = mt.pack_kw(**values)
    pkt = frame(mt, trim(payload) if trimmed else payload, 201, 42, 7)
    (m,) = mavlink.MAVLink(None).parse_buffer(pkt)
    assert (m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (name, mt.id, 42, 7, 201)
    assert fields_of(m, mt.fields) == values


@pytest.mark.parametrize("name", list(MESSAGES))
def test_pymavlink_frames_parse_in_mavcodec_to_the_same_fields_and_bytes(name):
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    tx.seq = 77
    raw = pymavlink_message(name, MESSAGES[name]).pack(tx)
    (p,) = parse(b"\x00junk" + raw + b"\xfd")  # garbage before, a torn start byte after
    mt = msg_type(p.msgid)
    assert (mt.name, p.seq, p.sysid, p.compid, p.signed, p.version, p.raw) == (name, 77, 255, 190, False, 2, raw)
    assert mt.as_dict(p.payload) == MESSAGES[name]
    # pymavlink zero-trims the payload; trim + frame gives its very bytes
    assert frame(mt, trim(mt.pack_kw(**MESSAGES[name])), 77, 255, 190) == raw


def test_trim_keeps_one_byte_and_only_drops_trailing_zeros():
    assert trim(bytes(5)) == b"\x00"
    assert trim(b"\x01\x00\x02\x00\x00") == b"\x01\x00\x02"
    assert trim(b"\x01\x02") == b"\x01\x02"


def test_mavcodec_signed_frames_verify_in_pymavlink_and_a_wrong_key_does_not(signing_peer):
    mt = msg_type(IDS["GLOBAL_POSITION_INT"])
    signer = Signer(KEY, link_id=2)
    for k in range(3):  # rising timestamps: pymavlink refuses a replay
        pkt = frame(mt, mt.pack_kw(**MESSAGES["GLOBAL_POSITION_INT"]), k, 3, 1, signer)
        (m,) = signing_peer.mav.parse_buffer(pkt)
        assert m.get_type() == "GLOBAL_POSITION_INT" and m.get_signed() and m.get_link_id() == 2
        assert m.lat == MESSAGES["GLOBAL_POSITION_INT"]["lat"]
    assert signing_peer.mav.signing.goodsig_count == 3
    bad = frame(mt, mt.pack_kw(**MESSAGES["GLOBAL_POSITION_INT"]), 9, 3, 1, Signer(bytes(32), link_id=2))
    (m,) = signing_peer.mav.parse_buffer(bad)  # a connection parses robustly: bad data, not an exception
    assert m.get_type() == "BAD_DATA" and "signature" in m.reason
    assert signing_peer.mav.signing.badsig_count == 1


def test_pymavlink_signed_frames_verify_in_mavcodec(signing_peer):
    mav = signing_peer.mav
    raw = pymavlink_message("COMMAND_LONG", MESSAGES["COMMAND_LONG"]).pack(mav)
    (p,) = parse(raw)
    assert p.signed and p.raw == raw
    assert verify_signature(p, KEY) == (True, mav.signing.link_id, mav.signing.timestamp - 1)  # it counts on after signing
    assert not verify_signature(p, bytes(32))[0]
    assert msg_type(p.msgid).as_dict(p.payload) == MESSAGES["COMMAND_LONG"]


@pytest.mark.parametrize("name", list(MESSAGES))
def test_a_corrupted_crc_or_payload_is_rejected(name):
    mt = msg_type(IDS[name])
    pkt = frame(mt, mt.pack_kw(**MESSAGES[name]), 0, 1, 1)
    assert [p.msgid for p in parse(pkt)] == [mt.id]
    for at in (len(pkt) - 1, len(pkt) - 2, 10):  # either CRC byte, the first payload byte
        bad = bytearray(pkt)
        bad[at] ^= 0x40
        assert list(parse(bytes(bad))) == []
    bad = bytearray(pkt)
    bad[-1] ^= 0x40
    with pytest.raises(mavlink.MAVError, match="CRC"):  # pymavlink agrees
        mavlink.MAVLink(None).parse_buffer(bytes(bad))


def test_mavlink1_and_mavlink2_packets_in_one_datagram_all_parse():
    from pymavlink.dialects.v10 import ardupilotmega as mavlink1

    v1 = mavlink1.MAVLink(None, srcSystem=9, srcComponent=2)
    v1.seq = 5
    hb = MESSAGES["HEARTBEAT"]
    raw1 = mavlink1.MAVLink_heartbeat_message(*(hb[f] for f in mavlink1.MAVLink_heartbeat_message.fieldnames)).pack(v1)
    mt = msg_type(IDS["GLOBAL_POSITION_INT"])
    raw2 = frame(mt, mt.pack_kw(**MESSAGES["GLOBAL_POSITION_INT"]), 6, 9, 2)
    packets = list(parse(raw1 + b"\x01\x02" + raw2 + raw1[:4]))  # junk between, a torn MAVLink 1 packet last
    assert [(p.version, p.msgid, p.seq, p.sysid, p.compid) for p in packets] == [(1, 0, 5, 9, 2), (2, mt.id, 6, 9, 2)]
    assert packets[0].raw == raw1 and msg_type(0).as_dict(packets[0].payload) == hb
