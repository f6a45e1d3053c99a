"""The real MAVSDK (ctypes binding over libcmavsdk) flies the stand-in: PX4 and ArduPilot, 5 at once."""

from __future__ import annotations

import threading
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, Telemetry

from tests.sitl.conftest import write_scenario
from tests.support.sitl import sitl_process
from tests.support.wait import wait_until

# Vehicles 2 and 4 (UAV ids) are ArduPilot Copter, the rest PX4.
MIXED = """
[[vehicles.entries]]
id = 2
autopilot = "ardupilot"
[[vehicles.entries]]
id = 4
autopilot = "ardupilot"
"""

ALT = 2.5
VEL = (1.5, -1.0)  # m/s north, east
FLY_S = 2.0


def _fly(system, flavour: str, report: dict) -> None:
    """The whole mission for one vehicle; records what it saw in ``report``."""
    action, offboard, tel = Action(system), Offboard(system), Telemetry(system)
    assert wait_until(lambda: tel.health().is_global_position_ok and tel.health().is_home_position_ok, 10)
    action.set_takeoff_altitude(ALT)
    action.arm()
    assert wait_until(tel.armed, 5), "not armed"
    action.takeoff()
    assert wait_until(lambda: tel.position().relative_altitude_m > ALT - 0.2, 15), "no takeoff"
    report["alt"] = tel.position().relative_altitude_m
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    time.sleep(0.5)  # stream setpoints before the switch, as PX4 wants
    offboard.start()
    assert wait_until(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5), f"mode {tel.flight_mode()}"
    p0 = tel.position_velocity_ned().position
    offboard.set_velocity_ned(VelocityNedYaw(VEL[0], VEL[1], 0.0, 0.0))
    time.sleep(FLY_S)
    pv = tel.position_velocity_ned()
    report["moved"] = (pv.position.north_m - p0.north_m, pv.position.east_m - p0.east_m,
                       pv.position.down_m - p0.down_m)
    report["vel"] = (pv.velocity.north_m_s, pv.velocity.east_m_s)
    offboard.stop()
    assert wait_until(lambda: tel.flight_mode() != FlightMode.OFFBOARD, 5)
    report["after_stop"] = tel.flight_mode()
    action.land()
    assert wait_until(lambda: not tel.armed(), 20), "did not land and disarm"
    report["landed_alt"] = tel.position().relative_altitude_m
    report["flavour"] = flavour


def test_mavsdk_flies_five_px4_and_ardupilot_vehicles_with_one_instance(tmp_path):
    path = write_scenario(tmp_path, MIXED)
    with sitl_process(str(path), count=5) as sitl:
        assert sum("ardupilot" in line for line in sitl.lines if line.startswith("uav")) == 2
        mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            for i in range(5):
                mav.add_any_connection(sitl.url(i))
            assert wait_until(lambda: mav.system_count() == 5, 10), f"{mav.system_count()} systems"
            systems = {s.get_system_id(): s for s in mav.get_systems()}
            assert sorted(systems) == [1, 2, 3, 4, 5]
            flavours = {1: "px4", 2: "ardupilot", 3: "px4", 4: "ardupilot", 5: "px4"}
            want = {sid: ("PX4" if fl == "px4" else "ARDUPILOT") for sid, fl in flavours.items()}
            # MAVSDK settles the autopilot type shortly after discovery (AUTOPILOT_VERSION)
            assert wait_until(lambda: all(systems[sid].autopilot_type().name == want[sid] for sid in systems), 5), \
                {sid: s.autopilot_type().name for sid, s in systems.items()}
            reports: dict[int, dict] = {sid: {} for sid in systems}
            errors: list[BaseException] = []

            def run(sid: int) -> None:
                try:
                    _fly(systems[sid], flavours[sid], reports[sid])
                except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread below
                    errors.append(exc)

            threads = [threading.Thread(target=run, args=(sid,)) for sid in systems]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            assert not errors, errors
            for sid, r in reports.items():
                north, east, down = r["moved"]
                # First-order response (tau 0.3 s) from rest: the distance is the commanded
                # velocity times FLY_S, less about tau of lag (and a sample period of telemetry).
                assert VEL[0] * (FLY_S - 0.7) <= north <= VEL[0] * (FLY_S + 0.2), (sid, r)
                assert VEL[1] * (FLY_S + 0.2) <= east <= VEL[1] * (FLY_S - 0.7), (sid, r)
                assert abs(down) < 0.3, (sid, r)
                assert abs(r["vel"][0] - VEL[0]) < 0.2 and abs(r["vel"][1] - VEL[1]) < 0.2, (sid, r)
                assert r["after_stop"] == FlightMode.HOLD, (sid, r)  # PX4 Hold; ArduPilot BRAKE reads as Hold
                assert r["landed_alt"] < 0.1
                assert r["alt"] > ALT - 0.2
        finally:
            mav.destroy()
