"""One bridged vehicle: its link, lifecycle, failsafes, telemetry to Zenoh and setpoints to MAVLink.

One tick of one vehicle reads top to bottom::

    link.service()          resend commands, heartbeat to the vehicle
    link checks             heartbeat age -> link_lost; reboot or unexpected disarm -> restart
    phase step              the lifecycle (adapters.lifecycle): commands, confirmations, failsafes
    stream                  SET_POSITION_TARGET_LOCAL_NED, unless a fresh one was forwarded within RESEND_AFTER periods
    status                  VehicleStatus on every transition and at 1 Hz

Each GLOBAL_POSITION_INT becomes a UavState in the swarm frame (guidance.contracts.frames) as
it arrives. See docs/bridge.md (Lifecycle, Streams).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable

from adapters.lifecycle import AIRBORNE, Lifecycle, altitude_hold, guidance_decision
from adapters.links import Link, Pending, Telemetry
from adapters.roster import VehicleSpec
from adapters.zenoh_io import ZenohIO
from guidance.contracts import wire
from guidance.contracts.frames import GeoOrigin, NedRotation, global_to_swarm

__all__ = ["VehicleBridge", "RESEND_AFTER", "RESEND_MIN"]

# The tick resends the latest setpoint to a vehicle when no fresh one was forwarded to it for
# RESEND_AFTER setpoint periods (the daemon's own stream, with up to 0.2 period of jitter,
# then needs no resend), and at most once per RESEND_MIN periods (so a resend stream runs
# at the tick rate). Worst gap at the vehicle: about (1 + RESEND_AFTER) periods.
RESEND_AFTER = 1.2
RESEND_MIN = 0.75

# Results after which retrying the same command is pointless: report them at once.
_FINAL_DENIALS = {"MAV_RESULT_DENIED", "MAV_RESULT_UNSUPPORTED", "COMMAND_DENIED", "UNSUPPORTED",
                  "COMMAND_DENIED_NOT_LANDED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN"}


class VehicleBridge:
    """One vehicle: its link, lifecycle, failsafes and streams."""

    def __init__(self, spec: VehicleSpec, link: Link, scenario, io: ZenohIO) -> None:
        self.spec, self.link, self.io = spec, link, io
        self.id = spec.uav_id
        self.cfg = scenario.bridge
        self.origin = GeoOrigin.from_scenario(scenario)
        self.rot = NedRotation(self.origin)
        self.lc = Lifecycle(self.id, on_change=self._on_change)
        self.log = logging.getLogger(f"adapters.bridge.{self.id}")
        link.on_position = self._on_position
        self.started = time.monotonic()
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
        self._last_result = ""
        self._step = ""
        self._next_status = 0.0
        self._not_external_since: float | None = None
        self._disarmed_since: float | None = None
        self._sp_base = 0.0  # setpoint ages count from here while none has arrived since it
        self._next_open = 0.0
        self._alive = False
        self.period = 1.0 / scenario.rates.setpoint_hz
        self._last_send = -math.inf  # monotonic time of the last SET_POSITION_TARGET_LOCAL_NED
        self._last_forward = -math.inf  # ... of the last one forwarded at once for a fresh setpoint
        self.forwarded = 0  # setpoints forwarded on arrival
        self.resent = 0  # setpoints sent by the tick (resends and the non-flying phases' stream)

    # ------------------------------------------------------------------ telemetry -> Zenoh
    def _on_position(self, t) -> None:
        n, e, d = global_to_swarm(t.lat_deg, t.lon_deg, t.alt_amsl_m, self.origin)
        self.pos = (n, e, d)
        if self.lc.phase in ("connecting", "link_lost") or not self._alive:
            return
        vn, ve, vd = self.rot.to_swarm(t.vn, t.ve, t.vd)
        try:
            st = wire.UavState(t=time.time(), id=self.id, x=n, y=e, z=d, vx=vn, vy=ve, vz=vd,
                               mode=t.mode, armed=t.armed, rx_t=t.pos_rx_wall)
        except ValueError as exc:  # absurd telemetry (NaN, beyond limits): not for guidance
            self.log.warning("uav %d: telemetry not published: %s", self.id, exc)
            return
        self.io.publish_state(st)
        self.states_published += 1

    def publish_status(self) -> None:
        t = self.link.telem
        self.io.publish_status(wire.VehicleStatus(t=time.time(), id=self.id, phase=self.lc.phase,
                                                  detail=self.lc.detail, mode=t.mode, armed=t.armed))
        self._next_status = time.monotonic() + 1.0

    def _on_change(self, old: str, new: str, detail: str) -> None:
        self.link.cancel_pending()
        self._pending, self._attempt, self._attempt_t, self._last_result, self._step = None, 0, 0.0, "", ""
        self._not_external_since = None
        self.publish_status()

    # ------------------------------------------------------------------ the tick
    def request_stop(self) -> None:
        if not self.stop_requested:
            self.stop_requested, self.stop_t = True, time.monotonic()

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
        elif ph not in ("connecting", "link_lost") and now - t.hb_rx > self.cfg.link_timeout_s:
            self._link_lost(f"no heartbeat for {now - t.hb_rx:.1f} s")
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
    def _command(self, now: float, start, confirmed: bool, what: str) -> str | None:
        """Drive one command to confirmation: None while waiting, "ok", or the failure text."""
        if confirmed:
            return "ok"
        p = self._pending
        if p is not None and p.done and not p.ok:
            self._last_result = p.result
            if p.result in _FINAL_DENIALS:
                return f"{what} denied: {p.result}"
        retry = p is None or (p.done and not p.ok) or now - self._attempt_t > self.cfg.command_timeout_s
        if retry:
            if self._attempt >= self.cfg.command_attempts:
                why = self._last_result or ("acknowledged but not seen in the heartbeat" if p and p.ok else "no answer")
                return f"{what} failed after {self._attempt} attempts: {why}"
            self._attempt += 1
            self._attempt_t = now
            self._pending = start()
            if self._attempt > 1:
                self.log.info("uav %d: %s: attempt %d (%s)", self.id, what, self._attempt, self._last_result or "unconfirmed")
        return None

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
        t = self.link.telem
        if now - t.pos_rx > 2.0:
            if self.lc.age() > self.cfg.position_timeout_s:
                self.lc.to("error", f"no GLOBAL_POSITION_INT within {self.cfg.position_timeout_s:g} s")
            return
        home = t.home or (t.lat_deg, t.lon_deg, t.alt_amsl_m - t.rel_alt_m)
        self.rot.set_home(home[0], home[1])
        self.home_above_origin = -global_to_swarm(home[0], home[1], home[2], self.origin)[2]
        self.takeoff_rel = max(1.0, self.spec.altitude_m - self.home_above_origin)
        if t.armed and t.rel_alt_m > 1.0:
            self.lc.to("pre_offboard", f"already airborne at {t.rel_alt_m:.1f} m")
        else:
            self.lc.to("configuring", f"home {self.home_above_origin:+.2f} m about the origin; take-off to {self.takeoff_rel:.2f} m")

    def _phase_configuring(self, now: float) -> None:
        p = self._pending
        # ArduPilot's preparation is the switch to GUIDED, which the heartbeat confirms even if the ACK is lost.
        seen = self.link.telem.autopilot == "ardupilot" and self.link.telem.external and self._attempt > 0
        r = self._command(now, lambda: self.link.prepare_takeoff(self.takeoff_rel), bool(p and p.ok) or seen, "set take-off altitude")
        if r == "ok":
            self.lc.to("arming")
        elif r:
            self.lc.to("error", r)

    def _phase_arming(self, now: float) -> None:
        r = self._command(now, self.link.arm, self.link.telem.armed, "arm")
        if r == "ok":
            self.lc.to("taking_off", f"to {self.takeoff_rel:.2f} m above home")
        elif r:
            self.lc.to("error", r)

    def _phase_taking_off(self, now: float) -> None:
        t = self.link.telem
        if self._step != "climbing":
            p = self._pending
            # A climb confirms the take-off too: its ACK may be lost, and a resend to a climbing vehicle is refused.
            climbing = t.rel_alt_m > min(0.3, 0.5 * self.takeoff_rel)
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

    def _decision(self, now: float):
        sp = self.io.setpoints.get(self.id)
        base = self._sp_base if sp is None or sp.rx < self._sp_base else sp.rx
        return guidance_decision(now - base, self.io.guidance_alive(), self.cfg.stale_s, self.cfg.lost_s)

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
            if ph not in AIRBORNE or now - t.hb_rx > self.cfg.link_timeout_s:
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
            if self._step != "hover":
                return
        elif ph not in ("pre_offboard", "entering_offboard", "flying", "hover"):
            return
        if now - self._last_forward < RESEND_AFTER * self.period or now - self._last_send < RESEND_MIN * self.period:
            return  # the daemon's own stream is flowing (forwarded at once), or this vehicle was just sent to
        self._send(now)
        self.resent += 1

    def _send(self, now: float) -> None:
        ph = self.lc.phase
        vx = vy = 0.0
        if ph == "flying":
            sp = self.io.setpoints.get(self.id)
            if sp is not None:
                vx, vy = sp.vx, sp.vy
        alt = -self.pos[2]
        vd = altitude_hold(alt, self.spec.altitude_m, self.cfg.altitude_kp, self.cfg.vz_max_mps) if math.isfinite(alt) else 0.0
        vn, ve, vd0 = self.rot.to_vehicle(vx, vy, 0.0)
        self.link.send_velocity(vn, ve, vd0 + vd)
        self._last_send = now
