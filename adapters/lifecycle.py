"""One vehicle's lifecycle as a small explicit state machine, and its pure decision rules.

Phases (the names are a contract: the world waits for "flying" on every UAV)::

    connecting -> waiting_position -> configuring -> arming -> taking_off -> pre_offboard
      -> entering_offboard -> flying <-> hover
    flying/hover -> failsafe (guidance lost: lost_action) -> pre_offboard (setpoints back)
    any airborne phase -> stopping (SIGINT/SIGTERM) -> landed (or stays "stopping" for hold/return)
    any phase -> link_lost (no heartbeat) -> waiting_position (link back)
    any phase -> error (a bounded retry ran out or a command was denied)
    any phase -> waiting_position (vehicle rebooted or disarmed unexpectedly: restart, bounded)

Nothing here does I/O: ``Lifecycle`` records and logs transitions, ``guidance_decision``
turns setpoint age and guidance liveliness into fly / hover / lost, ``altitude_hold``
gives the vertical velocity that holds an altitude.
"""

from __future__ import annotations

import logging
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
    "altitude_hold",
    "Decision",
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
    "arming": {"taking_off"},
    "taking_off": {"pre_offboard"},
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


def altitude_hold(altitude_m: float, target_m: float, kp: float = 1.0, vz_max: float = 1.0) -> float:
    """Down velocity (m/s, NED) that holds ``target_m``: vd = -kp (target - altitude), |vd| <= vz_max."""
    vd = -kp * (target_m - altitude_m)
    return max(-vz_max, min(vz_max, vd))
