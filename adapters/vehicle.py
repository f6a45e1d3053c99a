"""One bridged vehicle: its link, lifecycle, failsafes, telemetry to Zenoh and setpoints to MAVLink.

One tick of one vehicle reads top to bottom::

    link.service()          resend commands, heartbeat to the vehicle
    link checks             age of the last valid message -> link_lost; reboot or unexpected disarm -> restart
    phase step              the lifecycle (adapters.lifecycle): commands, confirmations, failsafes
    stream                  SET_POSITION_TARGET_LOCAL_NED, unless a fresh one was forwarded within RESEND_AFTER periods;
                            a held setpoint fades to zero by stale_s (adapters.lifecycle.held_setpoint_scale)
    status                  VehicleStatus on every transition and at 1 Hz

Each GLOBAL_POSITION_INT becomes a UavState in the swarm frame (guidance.contracts.frames) as
it arrives. See docs/bridge.md (Lifecycle, Streams).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

from adapters.lifecycle import (
    AIRBORNE,
    Lifecycle,
    altitude_hold,
    guidance_decision,
    held_setpoint_scale,
    null_position,
    position_fix,
    takeoff_altitude,
)
from adapters.links import Link, Pending, Telemetry
from adapters.roster import VehicleSpec
from adapters.zenoh_io import ZenohIO
from guidance.contracts import wire
from guidance.contracts.frames import GeoOrigin, NedRotation, global_to_swarm

__all__ = ["VehicleBridge", "RESEND_AFTER", "RESEND_MIN", "NOT_READY", "ARM_NOT_READY", "STREAMING"]

# The tick resends the latest setpoint to a vehicle when no fresh one was forwarded to it for
# RESEND_AFTER setpoint periods (the daemon's own stream, with up to 0.2 period of jitter,
# then needs no resend), and at most once per RESEND_MIN periods (so a resend stream runs
# at the tick rate). Worst gap at the vehicle: about (1 + RESEND_AFTER) periods.
RESEND_AFTER = 1.2
RESEND_MIN = 0.75

# Results after which retrying the same command is pointless: report them at once.
_FINAL_DENIALS = {"MAV_RESULT_DENIED", "MAV_RESULT_UNSUPPORTED", "COMMAND_DENIED", "UNSUPPORTED",
                  "COMMAND_DENIED_NOT_LANDED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN"}
# Results that mean "not ready yet" where the vehicle is still warming up (ArduCopter answers ARM
# and a mode change that needs a position with MAV_RESULT_FAILED plus a STATUSTEXT; PX4 answers
# ARM with TEMPORARILY_REJECTED, older PX4 with DENIED; MAVSDK names them FAILED, BUSY,
# COMMAND_DENIED): retried every arm_retry_s within arm_timeout_s, not at once.
NOT_READY = frozenset({"MAV_RESULT_FAILED", "MAV_RESULT_TEMPORARILY_REJECTED", "FAILED", "BUSY", "TEMPORARILY_REJECTED"})
ARM_NOT_READY = NOT_READY | {"MAV_RESULT_DENIED", "COMMAND_DENIED"}
# The phases that stream setpoints; leaving them for another sends one zero velocity first,
# since ArduPilot flies on with the last velocity for GUID_TIMEOUT (3 s) when setpoints stop.
STREAMING = frozenset({"pre_offboard", "entering_offboard", "flying", "hover"})


class VehicleBridge:
    """One vehicle: its link, lifecycle, failsafes and streams."""

    def __init__(self, spec: VehicleSpec, link: Link, scenario, io: ZenohIO, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """clock: the monotonic clock (s) of the phases' ages; the tick's ``now`` must come from it."""
        self.spec, self.link, self.io = spec, link, io
        self.clock = clock
        self.id = spec.uav_id
        self.cfg = scenario.bridge
        self.origin = GeoOrigin.from_scenario(scenario)
        self.rot = NedRotation(self.origin)
        self.lc = Lifecycle(self.id, on_change=self._on_change, clock=clock)
        self.log = logging.getLogger(f"adapters.bridge.{self.id}")
        link.on_position = self._on_position
        self.started = clock()
        self.pos = (math.nan, math.nan, math.nan)  # swarm frame, m
        self.takeoff_rel = 0.0
        self.home_above_origin = 0.0
        self.stop_requested = False
        self.stop_t = 0.0
        self.done = False
        self.restarts = 0
        self.states_published = 0
        self._reboots_seen = 0
        self._pending: Pending | None = None
        self._attempt = 0
        self._attempt_t = 0.0
        self._offboard_tries = 0  # re-entries into pre_offboard after a refused OFFBOARD/GUIDED
        self._guided_resets = 0  # returns to configuring because ArduPilot left GUIDED before arming or take-off
        self._arm_refused_t = -math.inf  # the last "not ready" arm refusal, across GUIDED re-sets
        self._reasons_logged: set[str] = set()  # "not ready" reasons already logged in this phase
        self._null_logged = False  # a null position (lat = lon = 0) was logged since the last real one
        self._bad_state = ""  # the last reason a UavState was refused, logged once per reason
        self.states_rejected = 0  # positions not published (null or beyond the wire limits)
        self._last_result = ""
        self._step = ""
        self._next_status = 0.0
        self._not_external_since: float | None = None
        self._disarmed_since: float | None = None
        self._sp_base = 0.0  # setpoint ages count from here while none has arrived since it
        # A setpoint is held (open loop) once a newer one was due: from then on it fades to zero by stale_s.
        self._hold_s = RESEND_AFTER / scenario.rates.guidance_hz
        self._timeout_pending: Pending | None = None  # the PARAM_SET of the vehicle's own setpoint-loss timeout
        self._timeout_done = self.cfg.setpoint_timeout_s == 0  # 0: leave the vehicle's own value
        self._next_open = 0.0
        self._alive = False
        self.period = 1.0 / scenario.rates.setpoint_hz
        self._last_send = -math.inf  # monotonic time of the last SET_POSITION_TARGET_LOCAL_NED
        self._last_forward = -math.inf  # ... of the last one forwarded at once for a fresh setpoint
        self.forwarded = 0  # setpoints forwarded on arrival
        self.resent = 0  # setpoints sent by the tick (resends and the non-flying phases' stream)

    # ------------------------------------------------------------------ telemetry -> Zenoh
    def _on_position(self, t) -> None:
        if null_position(t.lat_deg, t.lon_deg):  # ArduPilot before its EKF has an origin: not a position
            self.pos = (math.nan, math.nan, math.nan)
            self.states_rejected += 1
            if not self._null_logged:
                self._null_logged = True
                self.log.info("uav %d: GLOBAL_POSITION_INT has lat = lon = 0 (no fix or EKF origin yet): "
                              "not published until a real position arrives", self.id)
            return
        if self._null_logged:
            self._null_logged = False
            self.log.info("uav %d: real positions now", self.id)
        n, e, d = global_to_swarm(t.lat_deg, t.lon_deg, t.alt_amsl_m, self.origin)
        self.pos = (n, e, d)
        if self.lc.phase in ("connecting", "link_lost") or not self._alive:
            return
        vn, ve, vd = self.rot.to_swarm(t.vn, t.ve, t.vd)
        try:
            # Stamped when the telemetry arrived: a position read late (a busy loop) is as old as that.
            st = wire.UavState(t=t.pos_rx_wall, id=self.id, x=n, y=e, z=d, vx=vn, vy=ve, vz=vd,
                               mode=t.mode, armed=t.armed, rx_t=t.pos_rx_wall)
        except ValueError as exc:  # absurd telemetry (NaN, beyond limits): not for guidance
            self.states_rejected += 1
            if str(exc) != self._bad_state:  # once per reason, not at the telemetry rate
                self._bad_state = str(exc)
                self.log.warning("uav %d: telemetry not published: %s (logged once until it changes)", self.id, exc)
            return
        self._bad_state = ""
        self.io.publish_state(st)
        self.states_published += 1

    def publish_status(self) -> None:
        t = self.link.telem
        self.io.publish_status(wire.VehicleStatus(t=time.time(), id=self.id, phase=self.lc.phase,
                                                  detail=self.lc.detail, mode=t.mode, armed=t.armed))
        self._next_status = self.clock() + 1.0

    def _on_change(self, old: str, new: str, detail: str) -> None:
        self.link.cancel_pending()
        self._pending, self._attempt, self._attempt_t, self._last_result, self._step = None, 0, 0.0, "", ""
        self._not_external_since = None
        if new in ("waiting_position", "connecting", "link_lost"):  # a new start: its reasons are news again
            self._reasons_logged = set()
        if old in STREAMING and new not in STREAMING and self.link.is_open:
            self._send_zero(self.clock())  # before the stream stops: ArduPilot would fly on for GUID_TIMEOUT
        self.publish_status()

    # ------------------------------------------------------------------ the tick
    def request_stop(self) -> None:
        if not self.stop_requested:
            self.stop_requested, self.stop_t = True, self.clock()

    def tick(self, now: float) -> None:
        if self.done:
            return
        link, t, ph = self.link, self.link.telem, self.lc.phase
        if not link.is_open:
            self._open(now)
        else:
            self._tick_open(now, link, t, ph)
        # Every path, the opening tick too: its phase may not last to the next tick (a
        # heartbeat already waiting), and a link that cannot open still shows why.
        if now >= self._next_status:
            self.publish_status()

    def _tick_open(self, now: float, link: Link, t: Telemetry, ph: str) -> None:
        """One tick of an open link: its checks, the phase's step, the setpoint stream."""
        link.service(now)
        if self.stop_requested:
            self._stop_step(now)
        elif ph not in ("connecting", "link_lost") and now - t.last_rx > self.cfg.link_timeout_s:
            # Any valid message shows the link is up, not only a heartbeat: at 1 Hz, a lossy link drops
            # three in a row often enough while positions at the telemetry rate still arrive (docs/faults.md).
            self._link_lost(f"no message from the vehicle for {now - t.last_rx:.1f} s")
        else:
            if t.reboots > self._reboots_seen:
                self._reboots_seen = t.reboots
                self._restart("vehicle rebooted (time_boot_ms went back)")
            elif ph in AIRBORNE and ph != "taking_off" and not t.armed and not (
                    ph == "failsafe" and self.cfg.lost_action == "land"):
                self._disarmed_since = self._disarmed_since or now
                if now - self._disarmed_since > 1.0:
                    self._restart("disarmed unexpectedly")
            else:
                self._disarmed_since = None
            self._PHASE_STEPS[self.lc.phase](self, now)
        self._stream(now)

    def _open(self, now: float) -> None:
        if now < self._next_open:
            return
        try:
            self.link.open()
        except (OSError, ConnectionError, RuntimeError) as exc:
            self._next_open = now + 2.0
            self.lc.detail = f"cannot open {self.spec.url}: {exc}"
            if now - self.started > self.cfg.connect_timeout_s:
                self.lc.to("error", self.lc.detail)
                self.done = True

    def _restart(self, reason: str) -> None:
        self.restarts += 1
        self._guided_resets = 0
        if self.restarts > self.cfg.max_restarts:
            self.lc.to("error", f"{reason}; gave up after {self.cfg.max_restarts} restarts")
        else:
            self.lc.to("waiting_position", reason)

    def _link_lost(self, reason: str) -> None:
        self.io.drop_alive(self.id)
        self._alive = False
        self.lc.to("link_lost", reason)

    def _go_alive(self) -> None:
        self.io.declare_alive(self.id)
        self._alive = True

    # ------------------------------------------------------------------ commands with bounded retries
    def _command(self, now: float, start, confirmed: bool, what: str, *, not_ready: frozenset = frozenset(),
                 retry_s: float = 0.0, wait_s: float | None = None) -> str | None:
        """Drive one command to confirmation: None while waiting, "ok", or the failure text.

        Attempts are spaced by ``command_timeout_s`` (a fast refusal does not spend the next
        attempt at once), at most ``command_attempts`` of them. A result in ``not_ready`` is
        retried every ``retry_s`` instead; with ``wait_s`` the bound is the phase's age
        (``wait_s`` seconds), not a count. Any other denial is final at once.
        """
        if confirmed:
            return "ok"
        p = self._pending
        spacing = self.cfg.command_timeout_s
        if p is not None and p.done and not p.ok:
            self._last_result = p.result
            if p.result in not_ready:
                spacing = retry_s
            elif p.result in _FINAL_DENIALS:
                texts = self.link.telem.texts_since(self._attempt_t)
                return f"{what} denied: {p.result}" + (f" ({'; '.join(texts[-3:])})" if texts else "")
        if p is not None and now - self._attempt_t < spacing:
            return None
        if wait_s is not None:
            if self.lc.age() > wait_s:
                return f"{what}: not ready after {wait_s:g} s ({self._attempt} attempts): {self._reason() or 'no answer'}"
        elif self._attempt >= self.cfg.command_attempts:
            why = self._last_result or ("acknowledged but not seen in the heartbeat" if p and p.ok else "no answer")
            return f"{what} failed after {self._attempt} attempts: {why}"
        self._attempt += 1
        self._attempt_t = now
        self._pending = start()
        if self._attempt > 1:
            self.log.debug("uav %d: %s: attempt %d (%s)", self.id, what, self._attempt, self._last_result or "unconfirmed")
        return None

    def _reason(self) -> str:
        """The last refusal and the STATUSTEXTs (WARNING or worse) that came with it: why the vehicle is not ready."""
        texts = self.link.telem.texts_since(self._attempt_t)
        return self._last_result + (f": {'; '.join(texts[-3:])}" if texts else "") if self._last_result else "; ".join(texts[-3:])

    def _not_ready_note(self, now: float, what: str) -> None:
        """Show why a not-ready vehicle refused (phase detail on every retry, the log once per new reason)."""
        p = self._pending
        if p is None or not p.done or p.ok or now - p.t_done < 0.3:  # the STATUSTEXTs follow the ACK
            return
        reason = self._reason()
        detail = (f"{what} refused, not ready: {reason} (attempt {self._attempt}, retry every "
                  f"{self.cfg.arm_retry_s:g} s, error after {self.cfg.arm_timeout_s:g} s)")
        if reason not in self._reasons_logged:
            self._reasons_logged.add(reason)
            self.log.warning("uav %d: %s refused, not ready yet: %s; retrying every %g s for up to %g s", self.id, what,
                             reason, self.cfg.arm_retry_s, self.cfg.arm_timeout_s)
        if detail != self.lc.detail:
            self.lc.detail = detail
            self.publish_status()

    def _left_guided(self, before: str) -> bool:
        """ArduPilot only: the vehicle is no longer in GUIDED (its RC mode channel can switch it at start-up, and
        ArduCopter takes off only in GUIDED): back to configuring to set it again, a bounded number of times."""
        t = self.link.telem
        if t.autopilot != "ardupilot" or t.external:
            return False
        self._guided_resets += 1
        if self._guided_resets > self.cfg.command_attempts:
            self.lc.to("error", f"vehicle keeps leaving GUIDED (mode {t.mode}) before {before}, "
                                f"{self.cfg.command_attempts} times: check its RC mode channel (FLTMODE_CH, FLTMODEn)")
            return True
        self.log.warning("uav %d: vehicle left GUIDED (mode %s) before %s: setting GUIDED again (%d of %d)", self.id,
                         t.mode, before, self._guided_resets, self.cfg.command_attempts)
        self.lc.to("configuring", f"vehicle left GUIDED (mode {t.mode}) before {before}: setting it again")
        return True

    # ------------------------------------------------------------------ phases
    def _phase_connecting(self, now: float) -> None:
        t = self.link.telem
        if t.hb_count > 0 and now - t.hb_rx < self.cfg.link_timeout_s:
            self._go_alive()
            self.lc.to("waiting_position", f"heartbeat from sysid {t.sysid} ({t.autopilot})")
        elif now - self.started > self.cfg.connect_timeout_s:
            self.lc.to("error", f"no heartbeat on {self.spec.url} within {self.cfg.connect_timeout_s:g} s")

    def _phase_link_lost(self, now: float) -> None:
        t = self.link.telem
        if now - t.hb_rx < 1.0:
            self._go_alive()
            self.lc.to("waiting_position", "heartbeat back")

    def _phase_waiting_position(self, now: float) -> None:
        """Wait for a real position (a fix, not ArduPilot's zeros before its EKF origin); then fix the home."""
        t = self.link.telem
        ready, why = position_fix(t.autopilot, t.lat_deg, t.lon_deg, t.fix_type, t.ekf_flags, t.home)
        if now - t.pos_rx > 2.0:
            ready, why = False, ("no GLOBAL_POSITION_INT yet" if t.pos_count == 0 else
                                 f"no GLOBAL_POSITION_INT for {now - t.pos_rx:.1f} s")
        if not ready:
            detail = f"waiting for a position fix: {why}"
            if detail != self.lc.detail:
                if why not in self._reasons_logged:
                    self._reasons_logged.add(why)
                    self.log.info("uav %d: %s", self.id, detail)
                self.lc.detail = detail
                self.publish_status()
            if self.lc.age() > self.cfg.position_timeout_s:
                self.lc.to("error", f"no position fix within {self.cfg.position_timeout_s:g} s: {why}")
            return
        home = t.home or (t.lat_deg, t.lon_deg, t.alt_amsl_m - t.rel_alt_m)
        self.rot.set_home(home[0], home[1])
        self.home_above_origin = -global_to_swarm(home[0], home[1], home[2], self.origin)[2]
        self.takeoff_rel, bad = takeoff_altitude(self.spec.altitude_m, self.home_above_origin, self.cfg.max_takeoff_alt_m)
        src = "HOME_POSITION" if t.home else "position less relative_alt"
        if bad:
            self.lc.to("error", f"{bad} (home from {src})")
        elif t.armed and t.rel_alt_m > 1.0:
            self.lc.to("pre_offboard", f"already airborne at {t.rel_alt_m:.1f} m")
        else:
            self.lc.to("configuring", f"{why}; home ({src}) {self.home_above_origin:+.2f} m about the origin; "
                                      f"take-off to {self.takeoff_rel:.2f} m")

    def _setpoint_timeout_set(self) -> bool:
        """Set the vehicle's own setpoint-loss timeout (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT) to
        ``bridge.setpoint_timeout_s``, once per vehicle: True when done (set, or refused: then it keeps its own).

        One PARAM_SET, which the link resends until PARAM_VALUE echoes the value (bounded); a phase change
        cancels it, and it starts again when ``configuring`` comes back.
        """
        if self._timeout_done:
            return True
        p = self._timeout_pending
        if p is None or (p.done and p.result == "CANCELLED"):
            self._timeout_pending = self.link.set_setpoint_timeout(self.cfg.setpoint_timeout_s)
            return False
        if not p.done:
            return False
        self._timeout_done = True
        if p.ok:
            self.log.info("uav %d: %s = %g s (bridge.setpoint_timeout_s): the vehicle stops this long after its "
                          "last setpoint", self.id, p.what.removeprefix("set "), self.cfg.setpoint_timeout_s)
        else:
            self.log.warning("uav %d: %s to %g s (bridge.setpoint_timeout_s) failed: %s; the vehicle keeps its own "
                             "timeout", self.id, p.what, self.cfg.setpoint_timeout_s, p.result)
        return True

    def _phase_configuring(self, now: float) -> None:
        if not self._setpoint_timeout_set():
            return
        p = self._pending
        t = self.link.telem
        if t.autopilot == "ardupilot":
            # The switch to GUIDED, confirmed by a heartbeat after the command (the ACK alone would let a start-up
            # RC flip back to STABILIZE go unseen); refused with FAILED while the EKF has no position yet.
            seen = t.external and self._attempt > 0 and t.hb_rx > self._attempt_t
            r = self._command(now, lambda: self.link.prepare_takeoff(self.takeoff_rel), seen, "set GUIDED",
                              not_ready=NOT_READY, retry_s=self.cfg.arm_retry_s, wait_s=self.cfg.arm_timeout_s)
        else:
            r = self._command(now, lambda: self.link.prepare_takeoff(self.takeoff_rel), bool(p and p.ok),
                              "set take-off altitude")
        if r == "ok":
            self.lc.to("arming")
        elif r:
            self.lc.to("error", r)
        else:
            self._not_ready_note(now, "set GUIDED")

    def _phase_arming(self, now: float) -> None:
        t = self.link.telem
        if not t.armed and self._left_guided("arming"):
            return
        p = self._pending
        if p is not None and p.done and not p.ok:
            self._arm_refused_t = now
        elif p is None and now - self._arm_refused_t < self.cfg.arm_retry_s:
            return  # back from a GUIDED re-set: the spacing of arm retries still holds
        r = self._command(now, self.link.arm, t.armed, "arm", not_ready=ARM_NOT_READY, retry_s=self.cfg.arm_retry_s,
                          wait_s=self.cfg.arm_timeout_s)
        if r == "ok":
            self.lc.to("taking_off", f"to {self.takeoff_rel:.2f} m above home")
        elif r:
            self.lc.to("error", r)
        else:
            self._not_ready_note(now, "arm")

    def _phase_taking_off(self, now: float) -> None:
        t = self.link.telem
        if self._step != "climbing":
            p = self._pending
            # A climb confirms the take-off too: its ACK may be lost, and a resend to a climbing vehicle is refused.
            climbing = t.rel_alt_m > min(0.3, 0.5 * self.takeoff_rel)
            if not climbing and self._left_guided("take-off"):  # ArduCopter refuses NAV_TAKEOFF outside GUIDED
                return
            r = self._command(now, lambda: self.link.takeoff(self.takeoff_rel), bool(p and p.ok) or climbing, "take-off")
            if r == "ok":
                self._step = "climbing"
            elif r:
                self.lc.to("error", r)
            return
        if t.rel_alt_m >= self.takeoff_rel - self.cfg.takeoff_tolerance_m:
            self.lc.to("pre_offboard", f"at {t.rel_alt_m:.2f} m")
        elif not t.armed and self.lc.age() > 2.0:
            self.lc.to("error", "disarmed during take-off")
        elif self.lc.age() > self.cfg.takeoff_timeout_s:
            self.lc.to("error", f"take-off: {t.rel_alt_m:.2f} of {self.takeoff_rel:.2f} m after {self.cfg.takeoff_timeout_s:g} s")

    def _phase_pre_offboard(self, now: float) -> None:
        if self.lc.age() >= self.cfg.pre_offboard_s:
            self.lc.to("entering_offboard", self.link.telem.external_mode)

    def _phase_entering_offboard(self, now: float) -> None:
        t = self.link.telem
        r = self._command(now, self.link.start_external, t.external, f"enter {t.external_mode}")
        if r == "ok":
            self._offboard_tries = 0
            self._sp_base = now
            self._fly_or_hover(now)
        elif r and self._offboard_tries < self.cfg.offboard_retries:
            # PX4 refuses OFFBOARD when the setpoint stream had a gap (a stalled tick with
            # hundreds of vehicles is enough): stream again for pre_offboard_s, then retry.
            self._offboard_tries += 1
            self.log.warning("uav %d: %s; streaming again before retry %d of %d", self.id, r,
                             self._offboard_tries, self.cfg.offboard_retries)
            self.lc.to("pre_offboard", f"retry {self._offboard_tries} after: {r}")
        elif r:
            self.lc.to("error", r)

    def _setpoint_age(self, now: float, sp) -> float:
        """Seconds since the latest setpoint's receipt (or since ``_sp_base``, if it is older)."""
        return now - (self._sp_base if sp is None or sp.rx < self._sp_base else sp.rx)

    def _decision(self, now: float):
        age = self._setpoint_age(now, self.io.setpoints.get(self.id))
        return guidance_decision(age, self.io.guidance_alive(), self.cfg.stale_s, self.cfg.lost_s)

    def _fly_or_hover(self, now: float) -> None:
        d = self._decision(now)
        if d.action == "fly":
            self.lc.to("flying", "setpoints fresh")
        elif d.action == "hover":
            self.lc.to("hover", d.reason)
        else:
            self.lc.to("failsafe", f"{d.reason}: {self.cfg.lost_action}")

    def _left_mode(self, now: float) -> bool:
        t = self.link.telem
        if t.external:
            self._not_external_since = None
            return False
        self._not_external_since = self._not_external_since or now
        if now - self._not_external_since > 1.0:
            self.lc.to("pre_offboard", f"vehicle left {t.external_mode} (mode {t.mode}): re-entering")
            return True
        return False

    def _phase_flying(self, now: float) -> None:
        if not self._left_mode(now):
            self._fly_or_hover(now)

    def _phase_failsafe(self, now: float) -> None:
        t = self.link.telem
        if self._step != "acted":
            p = self._pending
            r = self._command(now, lambda: self.link.end_action(self.cfg.lost_action), bool(p and p.ok), self.cfg.lost_action)
            if r == "ok":
                self._step = "acted"
            elif r:
                self.lc.detail = f"{self.lc.detail}; {r}"
                self._step = "acted"
                self.log.error("uav %d: failsafe action: %s", self.id, r)
        if self.cfg.lost_action == "land" and not t.armed:
            self.lc.to("landed", "failsafe land complete")
            return
        if self._decision(now).action == "fly":
            self.lc.to("pre_offboard", "setpoints back: resuming")

    def _phase_idle(self, now: float) -> None:
        """landed, error and stopping (whose steps are the controlled stop's): nothing to do."""

    # The phase steps, one per lifecycle phase (adapters.lifecycle.PHASES): the tick calls the current one.
    _PHASE_STEPS: dict[str, Callable[["VehicleBridge", float], None]] = {
        "connecting": _phase_connecting,
        "waiting_position": _phase_waiting_position,
        "configuring": _phase_configuring,
        "arming": _phase_arming,
        "taking_off": _phase_taking_off,
        "pre_offboard": _phase_pre_offboard,
        "entering_offboard": _phase_entering_offboard,
        "flying": _phase_flying,
        "hover": _phase_flying,
        "failsafe": _phase_failsafe,
        "stopping": _phase_idle,
        "landed": _phase_idle,
        "link_lost": _phase_link_lost,
        "error": _phase_idle,
    }

    # ------------------------------------------------------------------ controlled stop
    def _stop_step(self, now: float) -> None:
        t, ph = self.link.telem, self.lc.phase
        end = self.cfg.end_action
        if now - self.stop_t > self.cfg.stop_timeout_s:
            self._finish(f"stop timed out after {self.cfg.stop_timeout_s:g} s ({self.lc.detail})")
            return
        if ph != "stopping":
            if ph not in AIRBORNE or now - t.last_rx > self.cfg.link_timeout_s:
                self._finish("stopped")
                return
            hover = ph in ("pre_offboard", "entering_offboard", "flying", "hover") and t.external and self.cfg.stop_hover_s > 0
            self.lc.to("stopping", f"hover {self.cfg.stop_hover_s:g} s, then {end}" if hover else end)
            self._step = "hover" if hover else "act"
            return
        if self._step == "hover":
            if self.lc.age() >= self.cfg.stop_hover_s:
                self._step = "act"
            return
        if self._step == "act":
            p = self._pending
            r = self._command(now, lambda: self.link.end_action(end), bool(p and p.ok), end)
            if r == "ok":
                self.link.stop_streaming()
                self._step = "acked"
                self.lc.detail = f"{end} acknowledged"
                self.publish_status()
            elif r:
                self._finish(r)
            return
        if end != "land":
            self._finish(f"{end} acknowledged")
        elif not t.armed or t.rel_alt_m < 0.2:
            self.lc.to("landed", "land acknowledged; on the ground")
            self._finish("landed")

    def _finish(self, detail: str) -> None:
        if detail and self.lc.phase not in ("landed",):
            self.lc.detail = detail
        self.log.info("uav %d: stop done in phase %s: %s", self.id, self.lc.phase, detail)
        self.publish_status()
        self.io.drop_alive(self.id)
        self._alive = False
        self.done = True

    # ------------------------------------------------------------------ setpoint stream
    def forward(self, now: float) -> bool:
        """A fresh setpoint arrived: send it now if this vehicle streams guidance (``flying``)."""
        if self.done or self.stop_requested or self.lc.phase != "flying" or not self.link.is_open:
            return False
        self._send(now)
        self._last_forward = now
        self.forwarded += 1
        return True

    def _stream(self, now: float) -> None:
        ph = self.lc.phase
        if ph == "stopping":
            # Zero velocity while hovering and until the end action is acknowledged, not silence
            # (ArduPilot would fly on with the last velocity for GUID_TIMEOUT).
            if self._step not in ("hover", "act") or not self.link.telem.external:
                return
        elif ph == "failsafe":
            if self._step == "acted" or not self.link.telem.external:  # zero until the lost action is acknowledged
                return
        elif ph not in STREAMING:
            return
        if now - self._last_forward < RESEND_AFTER * self.period or now - self._last_send < RESEND_MIN * self.period:
            return  # the daemon's own stream is flowing (forwarded at once), or this vehicle was just sent to
        self._send(now)
        self.resent += 1

    def _send_zero(self, now: float) -> None:
        """One zero-velocity setpoint now (vn = ve = vd = 0): what the vehicle keeps once the stream stops."""
        self.link.send_velocity(0.0, 0.0, 0.0)
        self._last_send = now

    def _send(self, now: float) -> None:
        ph = self.lc.phase
        if ph == "failsafe" or (ph == "stopping" and self._step == "act"):
            self._send_zero(now)
            return
        vx = vy = 0.0
        if ph == "flying":
            sp = self.io.setpoints.get(self.id)
            if sp is not None:
                k = held_setpoint_scale(self._setpoint_age(now, sp), self._hold_s, self.cfg.stale_s)
                vx, vy = k * sp.vx, k * sp.vy
        alt = -self.pos[2]
        vd = altitude_hold(alt, self.spec.altitude_m, self.cfg.altitude_kp, self.cfg.vz_max_mps) if math.isfinite(alt) else 0.0
        vn, ve, vd0 = self.rot.to_vehicle(vx, vy, 0.0)
        self.link.send_velocity(vn, ve, vd0 + vd)
        self._last_send = now
