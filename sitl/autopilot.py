"""Autopilot flavours: what PX4 and ArduPilot Copter call their modes, and their parameters.

The simulated vehicles share one internal set of behaviours (:class:`Mode`); a flavour maps
them to and from the autopilot's own encoding in HEARTBEAT.custom_mode and
MAV_CMD_DO_SET_MODE, and names the parameters the stand-in models. Values follow the
autopilots' sources and docs (see ``docs/sitl.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from guidance.contracts.mavcodec import param_int

__all__ = ["Mode", "Flavour", "PX4", "ARDUPILOT", "FLAVOURS", "Param", "MAV_RESULT", "arm_refusal_texts",
           "PREARM_DISPLAY_S", "SEVERITY_CRITICAL", "SEVERITY_INFO"]


class Mode(IntEnum):
    """Internal behaviours; ``kinematics`` in fleet.py decides the velocity each one commands."""

    IDLE = 0  # on the ground, nothing to do (PX4 Hold/Position on ground, AP STABILIZE)
    HOLD = 1  # hold the position where the mode was entered (PX4 AUTO.LOITER, AP LOITER/BRAKE)
    TAKEOFF = 2  # climb to the takeoff altitude above home, then hold
    EXTERNAL = 3  # follow setpoints (PX4 OFFBOARD, AP GUIDED)
    LAND = 4  # descend at the landing speed, disarm on the ground
    RTL = 5  # (ArduPilot: climb to RTL_ALT first,) fly home, then RTL_LAND
    RTL_LAND = 6  # RTL's final descent over home: lands as LAND does, still shown as RTL


class MAV_RESULT(IntEnum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


@dataclass(frozen=True)
class Param:
    """A modelled parameter: name, default (autopilot units) and the factor to SI units."""

    name: str
    default: float
    to_si: float = 1.0  # SI value = value * to_si
    key: str = ""  # the fleet array it drives (see fleet.PARAM_KEYS), "" for stored only


@dataclass(frozen=True)
class Flavour:
    name: str
    autopilot: int  # MAV_AUTOPILOT_*
    params: tuple[Param, ...]
    uses_data_streams: bool  # honours REQUEST_DATA_STREAM
    refuse_result: int  # what a refused NAV_TAKEOFF and friends get
    external_mode_name: str
    unset_param_is_nan: bool  # PX4 sends NaN for unused command params, ArduPilot 0
    # Start-up after each boot, sim s, measured on the real autopilots (docs/sitl.md, Warm-up):
    fix_s: float = 1.0  # GPS 3-D fix, EKF origin, home set
    warmup_s: float = 2.0  # ready to arm
    rc_mode_s: float = math.inf  # RC input up: the mode channel selects its FLTMODE (ArduPilot); inf: never
    arm_refused: int = MAV_RESULT.TEMPORARILY_REJECTED  # the ACK of an ARM refused by the pre-arm checks
    _by_name: dict = field(default_factory=dict, compare=False, repr=False)

    def param(self, name: str) -> Param | None:
        if not self._by_name:
            self._by_name.update({p.name: p for p in self.params})
        return self._by_name.get(name)


# PX4: custom_mode = main << 16 | sub << 24 (px4_custom_mode.h).
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD = 1, 2, 3, 4, 5, 6
PX4_MAIN_STABILIZED, PX4_MAIN_RATTITUDE = 7, 8
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL, PX4_SUB_LAND = 1, 2, 3, 4, 5, 6

# ArduPilot Copter custom modes.
AP_STABILIZE, AP_GUIDED, AP_LOITER, AP_RTL, AP_LAND, AP_BRAKE = 0, 4, 5, 6, 9, 17
# Every mode number ArduCopter has (ArduCopter/mode.h, Mode::Number); the stand-in models six of them.
AP_COPTER_MODES = frozenset({0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26,
                             27, 28})

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128

PX4 = Flavour(
    name="px4",
    autopilot=12,
    params=(
        Param("MIS_TAKEOFF_ALT", 2.5, 1.0, "takeoff_alt"),
        Param("COM_OF_LOSS_T", 1.0, 1.0, "setpoint_timeout"),
        Param("COM_DISARM_LAND", 2.0, 1.0, "disarm_land"),
        Param("COM_DISARM_PRFLT", 10.0, 1.0, "disarm_preflight"),
        Param("MPC_XY_VEL_MAX", 12.0, 1.0, "speed_max"),
        Param("MPC_ACC_HOR_MAX", 5.0, 1.0, "accel_max"),
        Param("MPC_Z_VEL_MAX_UP", 3.0, 1.0, "climb_rate"),
        Param("MPC_LAND_SPEED", 0.7, 1.0, "land_speed"),
    ),
    uses_data_streams=False,
    refuse_result=MAV_RESULT.TEMPORARILY_REJECTED,  # Commander: a refused command or mode change
    external_mode_name="OFFBOARD",
    unset_param_is_nan=True,
    fix_s=1.0,
    warmup_s=2.0,
    arm_refused=MAV_RESULT.TEMPORARILY_REJECTED,  # Commander: TRANSITION_DENIED -> TEMPORARILY_REJECTED
)

ARDUPILOT = Flavour(
    name="ardupilot",
    autopilot=3,
    params=(
        Param("PILOT_TKOFF_ALT", 250.0, 0.01, "takeoff_alt"),  # cm
        Param("GUID_TIMEOUT", 3.0, 1.0, "setpoint_timeout"),
        Param("DISARM_DELAY", 10.0, 1.0, "disarm_preflight"),
        Param("WPNAV_SPEED", 1200.0, 0.01, "speed_max"),  # cm/s
        Param("WPNAV_ACCEL", 250.0, 0.01, "accel_max"),  # cm/s/s
        Param("PILOT_SPEED_UP", 300.0, 0.01, "climb_rate"),  # cm/s
        Param("LAND_SPEED", 70.0, 0.01, "land_speed"),  # cm/s
        Param("RTL_ALT", 1500.0, 0.01, "rtl_alt"),  # cm: RTL climbs to this above home first
    ),
    uses_data_streams=True,
    refuse_result=MAV_RESULT.FAILED,
    external_mode_name="GUIDED",
    unset_param_is_nan=False,
    fix_s=12.0,
    warmup_s=30.0,
    rc_mode_s=2.5,
    arm_refused=MAV_RESULT.FAILED,  # GCS_MAVLINK::handle_command_component_arm_disarm
)

FLAVOURS = {"px4": PX4, "ardupilot": ARDUPILOT}
FLAVOUR_CODES = {"px4": 0, "ardupilot": 1}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def heartbeat_mode(flavour: int, mode: int, external_px4_main: int, in_air: bool) -> tuple[int, int]:
    """(base_mode flags without ARMED, custom_mode) for a vehicle; flavour 0 PX4, 1 ArduPilot."""
    base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
    if flavour == 0:
        if mode == Mode.EXTERNAL:
            return base | MAV_MODE_FLAG_GUIDED_ENABLED, px4_custom_mode(PX4_MAIN_OFFBOARD)
        if mode == Mode.TAKEOFF:
            return base | MAV_MODE_FLAG_AUTO_ENABLED, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_TAKEOFF)
        if mode == Mode.LAND:
            return base | MAV_MODE_FLAG_AUTO_ENABLED, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)
        if mode == Mode.RTL or mode == Mode.RTL_LAND:
            return base | MAV_MODE_FLAG_AUTO_ENABLED, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL)
        if mode == Mode.HOLD and external_px4_main in (PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL, PX4_MAIN_MANUAL):
            return base, px4_custom_mode(external_px4_main)
        return base | MAV_MODE_FLAG_AUTO_ENABLED, px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)
    # ArduPilot
    if mode == Mode.TAKEOFF and external_px4_main == AP_LOITER:
        return base, AP_LOITER  # a user takeoff in LOITER climbs in LOITER
    if mode == Mode.EXTERNAL or mode == Mode.TAKEOFF:
        return base | MAV_MODE_FLAG_GUIDED_ENABLED, AP_GUIDED
    if mode == Mode.LAND:
        return base, AP_LAND
    if mode == Mode.RTL or mode == Mode.RTL_LAND:
        return base | MAV_MODE_FLAG_AUTO_ENABLED, AP_RTL
    if mode == Mode.HOLD:
        return base, external_px4_main if external_px4_main in (AP_LOITER, AP_BRAKE) else AP_LOITER
    return base, AP_STABILIZE


def decode_set_mode(flavour: int, p1: float, p2: float, p3: float) -> tuple[str, int] | None:
    """MAV_CMD_DO_SET_MODE / SET_MODE params -> (behaviour name, the flavour's own code), or None.

    Behaviour names: "hold", "external", "takeoff", "land", "rtl", "idle", "mission"
    (PX4 AUTO.MISSION: refused, no mission), "unsupported".
    """
    if not (param_int(p1, 0) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
        return None
    main = param_int(p2)
    if flavour == 0:
        sub = param_int(p3, 0)
        if main == PX4_MAIN_OFFBOARD:
            return "external", main
        if main in (PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL, PX4_MAIN_MANUAL):
            return "hold", main
        if main == PX4_MAIN_AUTO:
            return {PX4_SUB_LOITER: ("hold", 0), PX4_SUB_TAKEOFF: ("takeoff", 0), PX4_SUB_LAND: ("land", 0),
                    PX4_SUB_RTL: ("rtl", 0), PX4_SUB_MISSION: ("mission", 0), PX4_SUB_READY: ("hold", 0)}.get(
                        sub, ("unsupported", 0))
        return "unsupported", main
    return {AP_GUIDED: ("external", main), AP_LOITER: ("hold", AP_LOITER), AP_BRAKE: ("hold", AP_BRAKE),
            AP_RTL: ("rtl", main), AP_LAND: ("land", main), AP_STABILIZE: ("idle", main)}.get(main, ("unsupported", main))


def mode_name(flavour: int, custom_mode: int) -> str:
    """A readable mode name, for the live summary."""
    if flavour == 0:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == PX4_MAIN_AUTO:
            return {PX4_SUB_TAKEOFF: "TAKEOFF", PX4_SUB_LOITER: "HOLD", PX4_SUB_LAND: "LAND", PX4_SUB_RTL: "RTL"}.get(sub, "AUTO")
        return {PX4_MAIN_OFFBOARD: "OFFBOARD", PX4_MAIN_POSCTL: "POSCTL", PX4_MAIN_ALTCTL: "ALTCTL",
                PX4_MAIN_MANUAL: "MANUAL"}.get(main, str(main))
    return {AP_STABILIZE: "STABILIZE", AP_GUIDED: "GUIDED", AP_LOITER: "LOITER", AP_RTL: "RTL", AP_LAND: "LAND",
            AP_BRAKE: "BRAKE"}.get(custom_mode, str(custom_mode))


# STATUSTEXT severities (MAV_SEVERITY).
SEVERITY_CRITICAL, SEVERITY_WARNING, SEVERITY_INFO = 2, 4, 6
# ArduPilot repeats failing pre-arm checks every PREARM_DISPLAY_PERIOD (30 s) while disarmed, the
# first time 15 s after boot (AP_Arming_Copter::update: the counter starts at PREARM_DISPLAY_PERIOD/2).
PREARM_DISPLAY_S = 30.0
PREARM_FIRST_S = 15.0
# PX4: a refused ARM ends with this (Commander::arm, mavlink_log_critical).
PX4_ARM_DENIED = "Arming denied: Resolve system health failures first"


def arm_refusal_texts(flavour: int, has_fix: bool, mode: int, prefix: str = "Arm") -> tuple[str, ...]:
    """The STATUSTEXTs (all MAV_SEVERITY_CRITICAL) a vehicle not yet ready to arm sends, in order.

    PX4 (HealthAndArmingChecks): without a 3-D fix the GPS check logs "Preflight Fail: GPS fix too
    low" (estimatorCheck.cpp); with a fix but no valid global position yet, the mode check reports
    only an event (modeCheck.cpp), so just Commander's "Arming denied: ..." comes as text.
    ArduPilot (AP_Arming::check_failed, "Arm: " during an arming attempt, ``prefix`` "PreArm" for the
    periodic report): what real ArduCopter SITL said before its EKF origin was set ("Need Alt
    Estimate" only in a mode without manual throttle, AP_Arming_Copter::alt_checks); after it,
    until the EKF uses GPS, "Need Position Estimate" in a mode that needs a position
    (AP_Arming_Copter gps checks) and "AHRS: EKF3 still initialising" otherwise.
    """
    if flavour == 0:
        return (("Preflight Fail: GPS fix too low", PX4_ARM_DENIED) if not has_fix else (PX4_ARM_DENIED,))
    manual_throttle = mode == Mode.IDLE  # STABILIZE
    if not has_fix:
        texts = ([] if manual_throttle else ["Need Alt Estimate"]) + [
            "EKF attitude is bad", "AHRS: waiting for home", "Accels inconsistent"]
    else:
        texts = ["AHRS: EKF3 still initialising" if manual_throttle else "Need Position Estimate"]
    return tuple(f"{prefix}: {t}" for t in texts)
