"""The bridge's link check: any valid message from the vehicle shows its link is up, not only a heartbeat.

At 20 % loss a 1 Hz heartbeat loses three in a row often enough that a heartbeat-only check
called live links lost while their telemetry still flowed, and their states stopped
(docs/faults.md, the link row). The vehicle here is a pymavlink peer on real loopback UDP
that sends heartbeats only at the start, then GLOBAL_POSITION_INT alone; the bridge's
VehicleBridge reads it through its real pymavlink link.
"""

from __future__ import annotations

import time

import msgspec
import zenoh
from pymavlink import mavutil

from adapters.links.pymavlink_link import PymavlinkLink
from adapters.roster import vehicles_from_scenario
from adapters.urls import parse_url
from adapters.vehicle import VehicleBridge
from adapters.zenoh_io import ZenohIO
from guidance.contracts.scenario import load_scenario
from guidance.runtime.ports import free_udp_port
from guidance.runtime.zenoh_session import build_config

mavlink = mavutil.mavlink
LINK_TIMEOUT_S = 1.0


def position(peer) -> None:
    peer.mav.global_position_int_send(int(time.monotonic() * 1e3) & 0xFFFFFFFF, int(47.397742e7), int(8.545594e7),
                                      488_000, 0, 0, 0, 0, 0)


def test_heartbeats_lost_while_telemetry_flows_keeps_the_link_up_and_silence_loses_it() -> None:
    sc = load_scenario("paper-4.2a", count=1)
    sc = msgspec.structs.replace(sc, bridge=msgspec.structs.replace(sc.bridge, link_timeout_s=LINK_TIMEOUT_S))
    port = free_udp_port()
    (spec,) = vehicles_from_scenario(sc, extra=[(1, f"udpin:127.0.0.1:{port}")])
    vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    stranger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7, source_component=1)
    with zenoh.open(build_config("peer", [], [])) as session:
        io = ZenohIO(session, sc.prefix, [1])
        link = PymavlinkLink(parse_url(f"udpin:127.0.0.1:{port}"))
        vb = VehicleBridge(spec, link, sc, io)
        phases: list[tuple[float, str]] = []

        def run(seconds: float, send) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                send()
                link.pump()
                vb.tick(time.monotonic())
                if not phases or phases[-1][1] != vb.lc.phase:
                    phases.append((time.monotonic(), vb.lc.phase))
                time.sleep(0.05)

        try:
            run(0.5, lambda: vehicle.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                         mavlink.MAV_STATE_STANDBY))
            assert vb.lc.phase == "waiting_position", phases
            hb_count = link.telem.hb_count
            # Heartbeats gone, positions at 20 Hz: 3 link timeouts without a heartbeat, the link stays up.
            run(3 * LINK_TIMEOUT_S, lambda: position(vehicle))
            assert link.telem.hb_count == hb_count  # no heartbeat came in that time
            assert time.monotonic() - link.telem.hb_rx > 2.5 * LINK_TIMEOUT_S
            assert vb.lc.phase == "waiting_position", phases
            assert all(ph != "link_lost" for _, ph in phases), phases
            # Another system's positions and garbage do not show this vehicle's link is up: lost after the timeout.
            rejected = link.telem.rejected
            quiet = time.monotonic()

            def others() -> None:
                position(stranger)
                vehicle.write(b"\xfd\x1c\x00\x00\x00\x01\x01\x21\x00\x00" + bytes(30))  # bad CRC, our sysid
            run(2 * LINK_TIMEOUT_S, others)
            lost = [t for t, ph in phases if ph == "link_lost"]
            assert lost, phases
            assert LINK_TIMEOUT_S - 0.1 < lost[0] - quiet < LINK_TIMEOUT_S + 0.5, (lost[0] - quiet, phases)
            assert "no message from the vehicle" in vb.lc.detail
            assert link.telem.rejected >= rejected + 20  # each one counted, none taken as the vehicle's
        finally:
            link.close()
            io.close()
            vehicle.close()
            stranger.close()
