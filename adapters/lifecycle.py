"""One vehicle's lifecycle as a small explicit state machine, and its pure decision rules.

Phases (the names are a contract: the world waits for "flying" on every UAV)::

    connecting -> waiting_position -> configuring -> arming -> taking_off -> pre_offboard
      -> entering_offboard -> flying <-> hover
    flying/hover -> failsafe (guidance lost: lost_action) -> pre_offboard (setpoints back)
    any airborne phase -> stopping (SIGINT/SIGTERM) -> landed (or stays "stopping" for hold/return)
    any phase -> link_lost (no heartbeat) -> waiting_position (link back)
    arming, taking_off -> configuring (ArduPilot left GUIDED: set it again, bounded)
    any phase -> error (a bounded retry ran out or a command was denied)
    any phase -> waiting_position (vehicle rebooted or disarmed unexpectedly: restart, bounded)

Nothing here does I/O: ``Lifecycle`` records and logs transitions, ``guidance_decision``
turns setpoint age and guidance liveliness into fly / hover / lost, ``held_setpoint_scale``
fades a setpoint that is held for want of a newer one, ``altitude_hold``
gives the vertical velocity that holds an altitude, ``position_fix`` says whether a
vehicle's position is real (a fix, not the zeros ArduPilot streams before its EKF has an
origin) and ``takeoff_altitude`` bounds the climb.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

__all__ = [
    "PHASES",
    "AIRBORNE",
    "TRANSITIONS",
    "Lifecycle",
    "IllegalTransition",
    "guidance_decision",
    "held_setpoint_scale",
    "altitude_hold",
    "Decision",
    "null_position",
    "position_fix",
    "takeoff_altitude",
    "EKF_POS_HORIZ_ABS",
]

PHASES = (
    "connecting",
    "waiting_position",
    "configuring",
    "arming",
    "taking_off",
    "pre_offboard",
    "entering_offboard",
    "flying",
    "hover",
    "failsafe",
    "stopping",
    "landed",
    "link_lost",
    "error",
)

# Phases in which the vehicle may be in the air (a controlled stop must bring it down or hold it).
AIRBORNE = frozenset({"taking_off", "pre_offboard", "entering_offboard", "flying", "hover", "failsafe"})

_ALWAYS = {"link_lost", "error", "stopping", "waiting_position"}  # waiting_position: restart after a reboot
TRANSITIONS: dict[str, set[str]] = {
    "connecting": {"waiting_position"},
    "waiting_position": {"configuring", "pre_offboard", "landed"},
    "configuring": {"arming"},
    "arming": {"taking_off", "configuring"},  # configuring: ArduPilot left GUIDED, set it again
    "taking_off": {"pre_offboard", "configuring"},
    "pre_offboard": {"entering_offboard", "failsafe"},
    "entering_offboard": {"flying", "hover", "failsafe", "pre_offboard"},
    "flying": {"hover", "failsafe", "pre_offboard"},
    "hover": {"flying", "failsafe", "pre_offboard"},
    "failsafe": {"pre_offboard", "landed"},
    "stopping": {"landed"},
    "landed": {"waiting_position"},
    "link_lost": {"waiting_position", "connecting"},
    "error": {"waiting_position"},
}
for _p in PHASES:
    TRANSITIONS[_p] = TRANSITIONS[_p] | (_ALWAYS - {_p})
TRANSITIONS["stopping"] -= {"stopping"}


class IllegalTransition(RuntimeError):
    pass


@dataclass
class Lifecycle:
    """The phase of one vehicle, its entry time, and a log of transitions."""

    uav_id: int
    on_change: Callable[[str, str, str], None] | None = None  # (old, new, detail)
    clock: Callable[[], float] = time.monotonic
    phase: str = "connecting"
    detail: str = ""
    entered: float = field(default=0.0)
    history: list[tuple[float, str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.log = logging.getLogger(f"adapters.lifecycle.{self.uav_id}")
        self.entered = self.clock()
        self.history.append((self.entered, self.phase, "start"))

    def to(self, new: str, detail: str = "") -> None:
        """Move to ``new``; a transition the table does not allow raises IllegalTransition."""
        if new not in TRANSITIONS:
            raise IllegalTransition(f"unknown phase {new!r}")
        if new == self.phase:
            return
        if new not in TRANSITIONS[self.phase]:
            raise IllegalTransition(f"uav {self.uav_id}: {self.phase} -> {new} is not a transition")
        old, self.phase, self.detail = self.phase, new, detail
        self.entered = self.clock()
        self.history.append((self.entered, new, detail))
        level = logging.WARNING if new in ("failsafe", "link_lost", "error") else logging.INFO
        self.log.log(level, "uav %d: %s -> %s%s", self.uav_id, old, new, f" ({detail})" if detail else "")
        if self.on_change:
            self.on_change(old, new, detail)

    def age(self) -> float:
        """Seconds in the current phase."""
        return self.clock() - self.entered


@dataclass(frozen=True)
class Decision:
    """What the guidance inputs call for: "fly", "hover" or "lost" (with the reason)."""

    action: str
    reason: str = ""


def guidance_decision(setpoint_age_s: float, guidance_alive: bool | None, stale_s: float, lost_s: float) -> Decision:
    """Fly on a fresh setpoint, hover on a stale one, and call guidance lost after ``lost_s``
    of silence or when every guidance liveliness token is gone.

    ``guidance_alive`` is None while no token was ever seen (then only the age counts).
    """
    if guidance_alive is False:
        return Decision("lost", "guidance liveliness lost")
    if setpoint_age_s > lost_s:
        return Decision("lost", f"no setpoint for {setpoint_age_s:.1f} s (lost_s {lost_s:g})")
    if setpoint_age_s > stale_s:
        return Decision("hover", f"setpoint {setpoint_age_s:.2f} s old (stale_s {stale_s:g})")
    return Decision("fly")


def held_setpoint_scale(setpoint_age_s: float, hold_s: float, stale_s: float) -> float:
    """The factor (0 to 1) on a held setpoint's horizontal velocity: 1 up to ``hold_s``, then
    linearly down to 0 at ``stale_s``, where the vehicle hovers (``guidance_decision``).

    ``hold_s`` is when a newer setpoint was due (the bridge uses 1.2 daemon periods); past it the
    setpoint is open loop, and a vehicle closing on a neighbour should not keep closing at full
    speed for the rest of ``stale_s``. Ages in s; ``hold_s >= stale_s`` keeps the full setpoint
    until it is stale (no fade).
    """
    if setpoint_age_s >= stale_s:
        return 0.0
    if setpoint_age_s <= hold_s:
        return 1.0
    return (stale_s - setpoint_age_s) / (stale_s - hold_s)


def altitude_hold(altitude_m: float, target_m: float, kp: float = 1.0, vz_max: float = 1.0) -> float:
    """Down velocity (m/s, NED) that holds ``target_m``: vd = -kp (target - altitude), |vd| <= vz_max."""
    vd = -kp * (target_m - altitude_m)
    return max(-vz_max, min(vz_max, vd))


# EKF_STATUS_REPORT.flags: EKF_POS_HORIZ_ABS, the EKF has an absolute horizontal position (MAVLink common.xml).
EKF_POS_HORIZ_ABS = 16


def null_position(lat_deg: float, lon_deg: float) -> bool:
    """True for a position that is not one: NaN, or lat = lon = 0 ("null island", what ArduPilot
    streams in GLOBAL_POSITION_INT until its EKF has an origin)."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return True
    return abs(lat_deg) < 1e-7 and abs(lon_deg) < 1e-7


def position_fix(autopilot: str, lat_deg: float, lon_deg: float, fix_type: int, ekf_flags: int,
                 home: tuple[float, float, float] | None) -> tuple[bool, str]:
    """Whether a vehicle's position is real enough to take as home: (ready, what shows it / what is missing).

    Ready: a position that is not null, and a 3-D fix (GPS_RAW_INT fix_type >= 3), the EKF's
    absolute position flag (EKF_STATUS_REPORT) or a HOME_POSITION. ArduPilot also needs its
    HOME_POSITION: its relative_alt is about a home it sets only once the EKF has a position.
    ``fix_type`` and ``ekf_flags`` are -1 while not seen.
    """
    fix = f"GPS fix_type {fix_type}" if fix_type >= 0 else "no GPS_RAW_INT"
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
        return False, f"no GLOBAL_POSITION_INT yet ({fix})"
    if null_position(lat_deg, lon_deg):
        return False, f"position lat = lon = 0: no EKF origin yet ({fix})"
    shown = []
    if fix_type >= 3:
        shown.append("3-D fix")
    if ekf_flags >= 0 and ekf_flags & EKF_POS_HORIZ_ABS:
        shown.append("EKF absolute position")
    if home is not None:
        shown.append("HOME_POSITION")
    if autopilot == "ardupilot" and home is None:
        return False, f"waiting for HOME_POSITION ({', '.join(shown) or fix})"
    if not shown:
        return False, f"no 3-D fix ({fix}), no HOME_POSITION"
    return True, ", ".join(shown)


def takeoff_altitude(altitude_m: float, home_above_origin_m: float, max_alt_m: float) -> tuple[float, str]:
    """The take-off altitude above home (m, at least 1) for a flight altitude above the origin, and
    "" or the reason it is refused (not finite, or above ``max_alt_m``: a wrong home or origin, not a climb)."""
    rel = altitude_m - home_above_origin_m
    if not math.isfinite(rel):
        return rel, f"take-off altitude is not a number (home {home_above_origin_m} m about the origin)"
    if rel > max_alt_m:
        return rel, (f"take-off altitude {rel:.1f} m above home exceeds bridge.max_takeoff_alt_m = {max_alt_m:g} m "
                     f"(home {home_above_origin_m:+.1f} m about the origin, flight altitude {altitude_m:g} m): "
                     "check the scenario's origin and the vehicle's home")
    return max(1.0, rel), ""
