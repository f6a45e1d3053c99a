"""Hostile MAVLink into the stand-in's sockets: it keeps running, counts every datagram, and the fleet flies on.

Two parts: the single packets that used to stop the whole stand-in (a float command
parameter of NaN or infinity reaching ``int()``, an out-of-range message id or interval
reaching ``struct.pack``), and a bounded hypothesis fuzz of random and mutated MAVLink 2
frames (bad CRC, truncated, oversize, wrong system id, random fields of every message the
stand-in handles, COMMAND_LONG params with NaN and infinity). The datagrams are real UDP
on loopback to a vehicle's socket; a second vehicle meanwhile flies a commanded velocity
(ArduPilot GUIDED, its velocity target held for GUID_TIMEOUT, here 60 s) and must not notice.
"""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from guidance.contracts.mavcodec import checksum, frame, msg_type
from tests.sitl.conftest import Client, fly_up, running_sim
from tests.support.wait import wait_until

INF, NAN = math.inf, math.nan
# The messages the stand-in acts on (sitl/protocol.py), each fuzzed with random payload bytes.
HANDLED = (76, 75, 11, 21, 20, 23, 66, 111, 84)
COMMANDS = (20, 21, 22, 176, 178, 246, 400, 510, 511, 512, 520)


def counted(sim) -> int:
    """Every way a datagram is accounted for: packets taken, datagrams malformed, dropped while silent,
    packets with an unknown incompat flag."""
    s = sim.stats
    return s["rx"] + s["malformed"] + s["rx_dropped"] + s["unknown_flags"]


def command_long(cmd: int, params, target: int = 1, seq: int = 0) -> bytes:
    mt = msg_type(76)
    return frame(mt, mt.pack_kw(command=cmd, target_system=target, target_component=1,
                                **{f"param{k + 1}": float(v) for k, v in enumerate(params)}), seq, 255, 190)


def still_answers(c: Client, timeout: float = 5.0) -> bool:
    """The vehicle ACKs REQUEST_MESSAGE(AUTOPILOT_VERSION) within ``timeout`` (it may be rebooting: 1 s silent)."""
    return wait_until(lambda: (ack := c.command(512, 148, timeout=0.6)) is not None and ack.result in (0, 4), timeout,
                      0.0)


def test_one_packet_no_longer_stops_the_stand_in(scenario_path):
    """The issue's packet (COMMAND_LONG 246, param1 inf) and its kin: answered, the loop runs on."""
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            fly_up(c, sim)
            to = ("127.0.0.1", sim.local_ports()[0])
            hostile = [
                (246, (INF,)), (246, (NAN,)), (246, (-INF,)), (246, (1e30,)),
                (400, (0, INF)), (400, (0, NAN)), (400, (0, -1e38)),  # disarm in the air, "force" unreadable
                (176, (NAN, 6)), (176, (INF, INF, INF)), (176, (1, NAN, NAN)),  # DO_SET_MODE
                (510, (1e30,)), (510, (-5,)), (510, (70000,)),  # GET_MESSAGE_INTERVAL: no uint16 message id
                (511, (33, 1e38)), (510, (33,)),  # an interval beyond int32 microseconds, then asked for
                (512, (INF,)), (178, (0, 1e38)), (178, (0, NAN)), (22, (NAN,) * 6 + (INF,)),
            ]
            for cmd, params in hostile:
                out.sendto(command_long(cmd, params), to)
            ack = c.wait("COMMAND_ACK", 3.0, lambda m: m.command == 22)
            assert ack is not None  # the last one was answered: every one before it was handled
            assert sim.fleet.armed[0] and sim.fleet.in_air_one(0)  # no NaN "force" disarmed it
            assert sim.fleet.params["speed_max"][0] < 100  # DO_CHANGE_SPEED 1e38: DENIED
            assert still_answers(c)
            # Absurd, finite setpoint fields: the yaw rate is bounded, positions stay finite.
            for _ in range(5):
                c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x5C7, 0, 0, 0, 3e38, 0, 0, 0, 0, 0, 0, 3e38)
            assert wait_until(lambda: np.isfinite(sim.fleet.sp_yaw_rate[0]), 2.0)
            assert abs(sim.fleet.sp_yaw_rate[0]) <= 2.0 and np.isfinite(sim.fleet.pos).all()
            c.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 3e38, 9)  # kept: beyond any multicopter
            pv = c.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "MPC_XY_VEL_MAX")
            assert pv is not None and pv.param_value == 12.0
            assert still_answers(c)
        finally:
            out.close()
            c.close()


def _payload(mt, data: bytes) -> bytes:
    size = mt.layout.size
    return (data + bytes(size))[:size]


@st.composite
def hostile_datagram(draw) -> bytes:
    """One datagram: a well-formed frame of a handled message with random fields, then maybe mutated."""
    kind = draw(st.sampled_from(("command", "fields", "garbage")))
    seq = draw(st.integers(0, 255))
    sender = draw(st.integers(0, 255))
    if kind == "command":
        params = draw(st.lists(st.floats(width=32) | st.sampled_from((INF, -INF, NAN, 0.0, 1.0, 21196.0)),
                               min_size=7, max_size=7))
        target = draw(st.sampled_from((0, 1, 2, 255)))  # 1: this vehicle; others: a wrong system id
        mt = msg_type(76)
        body = mt.pack_kw(command=draw(st.sampled_from(COMMANDS) | st.integers(0, 65535)), target_system=target,
                          target_component=draw(st.sampled_from((0, 1, 190))),
                          **{f"param{k + 1}": p for k, p in enumerate(params)})
        pkt = frame(mt, body, seq, sender, 190)
    elif kind == "fields":
        mt = msg_type(draw(st.sampled_from(HANDLED)))
        pkt = frame(mt, _payload(mt, draw(st.binary(min_size=0, max_size=mt.layout.size))), seq, sender, 190)
    else:
        return draw(st.binary(min_size=0, max_size=600))
    mutation = draw(st.sampled_from(("none", "flip", "truncate", "oversize", "length")))
    if mutation == "flip":  # a bad CRC (or a damaged header)
        at = draw(st.integers(0, len(pkt) - 1))
        pkt = pkt[:at] + bytes([pkt[at] ^ draw(st.integers(1, 255))]) + pkt[at + 1:]
    elif mutation == "truncate":
        pkt = pkt[:draw(st.integers(0, len(pkt) - 1))]
    elif mutation == "oversize":
        pkt = pkt + draw(st.binary(min_size=1, max_size=1500))
    elif mutation == "length":  # a length byte that does not match the payload
        pkt = pkt[:1] + bytes([draw(st.integers(0, 255))]) + pkt[2:]
    return pkt


def test_fuzzed_frames_are_all_counted_and_the_fleet_flies_on(scenario_path):
    with running_sim(scenario_path, count=3, flavours=["px4", "ardupilot", "ardupilot"]) as sim:
        flyer = Client(sim.cfg.port_base + 2, target=3)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            flyer.mav.param_set_send(3, 1, b"GUID_TIMEOUT", 60.0, 9)
            assert flyer.wait("PARAM_VALUE", 2.0, lambda m: m.param_id == "GUID_TIMEOUT") is not None
            fly_up(flyer, sim, flavour="ardupilot")
            flyer.setpoint(vx=1.0, vy=-0.5)
            assert wait_until(lambda: np.allclose(sim.fleet.vel[2, :2], (1.0, -0.5), atol=0.05), 5.0)
            ports = sim.local_ports()
            lost: list[bytes] = []

            @settings(max_examples=120, deadline=None, derandomize=True,
                      suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
            @given(data=hostile_datagram(), vehicle=st.sampled_from((0, 1)))
            def one(data: bytes, vehicle: int) -> None:
                before = counted(sim)
                out.sendto(data, ("127.0.0.1", ports[vehicle]))
                if not wait_until(lambda: counted(sim) > before, 2.0, 0.002):
                    lost.append(data)

            one()
            assert not lost, f"{len(lost)} datagrams left no count, e.g. {lost[0].hex()}"
            # The flyer never noticed: still GUIDED, still at the commanded velocity.
            assert np.allclose(sim.fleet.vel[2, :2], (1.0, -0.5), atol=0.05) and sim.fleet.armed[2]
            assert flyer.heartbeat().custom_mode == 4
            # And the fuzzed vehicles still answer (a fuzzed reboot or mode change is theirs to make).
            for i in (0, 1):
                c = Client(sim.cfg.port_base + i, target=i + 1)
                try:
                    assert still_answers(c), f"vehicle {i} stopped answering"
                finally:
                    c.close()
            assert sim.stats["malformed"] > 0
            # A well-formed command for another system: taken off the wire, then ignored and counted.
            ignored = sim.stats["ignored_other_sysid"]
            out.sendto(command_long(400, (0, 21196), target=7), ("127.0.0.1", ports[0]))
            assert wait_until(lambda: sim.stats["ignored_other_sysid"] == ignored + 1, 2.0)
        finally:
            out.close()
            flyer.close()


def test_mavlink1_and_empty_datagrams_are_counted_too(scenario_path):
    with running_sim(scenario_path) as sim:
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            to = ("127.0.0.1", sim.local_ports()[0])
            v1 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            pkt1 = v1.heartbeat_encode(6, 8, 0, 0, 4).pack(v1, force_mavlink1=True)
            assert pkt1[0] == 0xFE
            m0, r0 = sim.stats["malformed"], sim.stats["rx"]
            out.sendto(b"", to)
            out.sendto(pkt1, to)
            out.sendto(struct.pack("<B", 0xFD) * 40, to)
            assert wait_until(lambda: sim.stats["malformed"] == m0 + 2 and sim.stats["rx"] == r0 + 1, 3.0), sim.stats
        finally:
            out.close()


def test_a_packet_with_an_unknown_incompat_flag_is_dropped_and_counted(scenario_path):
    """mavlink.io, Serialization > incompat_flags: a packet with a flag the library does not understand
    must be discarded. A setpoint and an arm with flag 0x02 (CRC right) are dropped, counted in
    ``unknown_flags``; the same packets without it are taken."""
    with running_sim(scenario_path) as sim:
        c = Client(sim.cfg.port_base)
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            assert wait_until(lambda: sim.vehicles.ready[0], 5.0)
            to = ("127.0.0.1", sim.local_ports()[0])
            spt = msg_type(84)
            setpoint = frame(spt, spt.pack_kw(target_system=1, target_component=1, coordinate_frame=1, type_mask=3527,
                                              vx=1.0), 0, 255, 190)
            arm = command_long(400, (1,), seq=1)

            def flagged(pkt: bytes, mt) -> bytes:
                body = pkt[1:2] + b"\x02" + pkt[3:-2]
                return b"\xfd" + body + struct.pack("<H", checksum(mt, body))

            st = dict(sim.stats)
            out.sendto(flagged(setpoint, spt), to)
            out.sendto(flagged(arm, msg_type(76)), to)
            assert wait_until(lambda: sim.stats["unknown_flags"] == st["unknown_flags"] + 2, 3.0), sim.stats
            assert c.wait("COMMAND_ACK", 0.5) is None and not sim.fleet.armed[0]
            assert sim.stats["setpoints"] == st["setpoints"] and sim.stats["malformed"] == st["malformed"]
            out.sendto(arm, to)
            assert c.wait("COMMAND_ACK", 2.0, lambda m: m.command == 400) is not None and sim.fleet.armed[0]
        finally:
            out.close()
            c.close()
