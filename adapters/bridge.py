"""The bridge: each vehicle's lifecycle, telemetry to Zenoh, setpoints to MAVLink.

One ``Bridge`` runs many ``VehicleBridge``s in one thread: a selector wakes it when a
link has data or a fresh setpoint arrived on Zenoh, and a fixed-rate tick
(``rates.setpoint_hz``, default 20 Hz) steps every vehicle. A fresh setpoint for a vehicle
that is ``flying`` is forwarded at once (``VehicleBridge.forward``), not on the next tick;
the tick resends the latest setpoint only to vehicles that had no fresh one forwarded for
``RESEND_AFTER`` periods, so the stream never gaps and its rate stays the daemon's (not
double). One tick of one vehicle reads top to bottom::

    link.service()          resend commands, heartbeat to the vehicle
    link checks             heartbeat age -> link_lost; reboot or unexpected disarm -> restart
    phase step              the lifecycle (adapters.lifecycle): commands, confirmations, failsafes
    stream                  SET_POSITION_TARGET_LOCAL_NED (velocity, type_mask 3527), vz from altitude hold,
                            unless a fresh setpoint was forwarded within RESEND_AFTER periods
    status                  VehicleStatus on every transition and at 1 Hz

Telemetry is published as it arrives: each GLOBAL_POSITION_INT becomes a UavState in the
swarm frame (adapters.geo) on ``{prefix}/state/{id}``. See docs/bridge.md.
"""

from __future__ import annotations

import logging
import math
import os
import selectors
import threading
import time
from collections import Counter
from dataclasses import dataclass

from adapters.lifecycle import AIRBORNE, Lifecycle, altitude_hold, guidance_decision
from adapters.links import Link, Pending, make_link
from adapters.urls import LinkUrl, default_url, parse_url
from adapters.zenoh_io import ZenohIO
from guidance.contracts import wire
from guidance.contracts.frames import GeoOrigin, NedRotation, global_to_swarm

__all__ = ["VehicleSpec", "vehicles_from_scenario", "VehicleBridge", "Bridge", "RESEND_AFTER", "RESEND_MIN"]

log = logging.getLogger("adapters.bridge")

# Results after which retrying the same command is pointless: report them at once.
# The tick resends the latest setpoint to a vehicle when no fresh one was forwarded to it for
# RESEND_AFTER setpoint periods (the daemon's own stream, with up to 0.2 period of jitter,
# then needs no resend), and at most once per RESEND_MIN periods (so a resend stream runs
# at the tick rate). Worst gap at the vehicle: about (1 + RESEND_AFTER) periods.
RESEND_AFTER = 1.2
RESEND_MIN = 0.75

_FINAL_DENIALS = {"MAV_RESULT_DENIED", "MAV_RESULT_UNSUPPORTED", "COMMAND_DENIED", "UNSUPPORTED",
                  "COMMAND_DENIED_NOT_LANDED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN"}


@dataclass(frozen=True)
class VehicleSpec:
    """One bridged vehicle: UAV id, swarm index, link, back end, and its flight altitude above the origin."""

    uav_id: int
    index: int
    url: LinkUrl
    backend: str = "pymavlink"
    sysid: int | None = None
    signing_key: bytes | None = None
    altitude_m: float = 10.0
    autopilot: str | None = None


def vehicles_from_scenario(scenario, extra: list[tuple[int, str]] | None = None, backend: str | None = None) -> list[VehicleSpec]:
    """The vehicles to bridge: the scenario's UAVs on their default URLs, ``[[vehicles.entries]]``
    overriding by id, then ``extra`` (``--vehicle ID=URL``) overriding or adding by id."""
    v = scenario.vehicles
    ids = scenario.uav_ids()
    alts = list(scenario.altitudes())
    entries = {e.id: e for e in v.entries}
    extra_map = dict(extra or [])
    all_ids = list(ids) + [i for i in list(entries) + list(extra_map) if i not in ids]
    all_ids = list(dict.fromkeys(all_ids))
    specs = []
    for uid in all_ids:
        index = uid - scenario.swarm.id_base
        e = entries.get(uid)
        url = default_url(v.host, v.port_base, index) if 0 <= index else None
        if e is not None and e.url:
            url = parse_url(e.url)
        if uid in extra_map:
            url = parse_url(extra_map[uid])
        if url is None:
            raise ValueError(f"vehicle {uid}: no URL (give one with --vehicle {uid}=URL)")
        key_hex = (e.signing_key if e and e.signing_key else None) or v.signing_key
        alt = alts[index] if 0 <= index < len(alts) else scenario.swarm.altitude_m + scenario.swarm.altitude_step_m * max(index, 0)
        specs.append(VehicleSpec(
            uav_id=uid, index=index, url=url,
            backend=backend or (e.backend if e and e.backend else None) or scenario.bridge.backend,
            sysid=e.sysid if e else None,
            signing_key=bytes.fromhex(key_hex) if key_hex else None,
            altitude_m=float(alt),
            autopilot=(e.autopilot if e else None) or v.autopilot,
        ))
    return specs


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
            return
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
            getattr(self, "_phase_" + self.lc.phase)(now)
        self._stream(now)
        if now >= self._next_status:
            self.publish_status()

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
            self.lc.to("entering_offboard", "OFFBOARD" if self.link.telem.autopilot == "px4" else "GUIDED")

    def _phase_entering_offboard(self, now: float) -> None:
        t = self.link.telem
        r = self._command(now, self.link.start_external, t.external, f"enter {'GUIDED' if t.autopilot == 'ardupilot' else 'OFFBOARD'}")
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
            self.lc.to("pre_offboard", f"vehicle left {'GUIDED' if t.autopilot == 'ardupilot' else 'OFFBOARD'} (mode {t.mode}): re-entering")
            return True
        return False

    def _phase_flying(self, now: float) -> None:
        if not self._left_mode(now):
            self._fly_or_hover(now)

    _phase_hover = _phase_flying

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

    def _phase_landed(self, now: float) -> None:
        pass

    def _phase_error(self, now: float) -> None:
        pass

    _phase_stopping = _phase_landed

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


class Bridge:
    """Many vehicles in one thread: a selector for their links and a fixed-rate tick."""

    def __init__(self, scenario, specs: list[VehicleSpec], session, *, name: str | None = None,
                 quiet_streams: bool = False) -> None:
        """quiet_streams: ask pymavlink-linked vehicles to stop the streams the bridge never reads
        (``adapters.pymavlink_link.QUIET_STREAMS``: LOCAL_POSITION_NED, ATTITUDE)."""
        self.scenario = scenario
        self.period = 1.0 / scenario.rates.setpoint_hz
        self.io = ZenohIO(session, scenario.prefix, [s.uav_id for s in specs])
        self.name = name or f"pid{os.getpid()}"

        def link(s: VehicleSpec) -> Link:
            kw = dict(sysid=s.sysid, signing_key=s.signing_key, telemetry_hz=scenario.rates.telemetry_hz)
            if quiet_streams and s.backend == "pymavlink":
                from adapters.links.pymavlink_link import QUIET_STREAMS

                kw["quiet_streams"] = QUIET_STREAMS
            return make_link(s.backend, s.url, **kw)

        self.vehicles = [VehicleBridge(s, link(s), scenario, self.io) for s in specs]
        self.by_id = {v.id: v for v in self.vehicles}
        self.ticks = 0
        self.overruns = 0
        self.tick_time_max = 0.0
        self.wakeups = 0
        # Zenoh receipt -> MAVLink sent, per forwarded setpoint, since the last metrics (for the metrics)
        self._fwd_delay: list[float] = []

    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        """Run until ``stop`` is set (then stop every vehicle in a controlled way) or ``duration_s`` passes."""
        sel = selectors.DefaultSelector()
        sel.register(self.io.wake_fd(), selectors.EVENT_READ, None)  # data None: fresh setpoints
        registered: dict[VehicleBridge, int] = {}
        t0 = time.monotonic()
        cpu0 = time.process_time()
        next_tick = t0
        next_metrics = t0 + 5.0
        win = (t0, cpu0, 0)
        stopping = False
        try:
            while True:
                if not stopping and (stop.is_set() or (duration_s is not None and time.monotonic() - t0 > duration_s)):
                    stopping = True
                    log.info("stopping %d vehicles (end action %s)", len(self.vehicles), self.scenario.bridge.end_action)
                    for v in self.vehicles:
                        v.request_stop()
                if stopping and all(v.done for v in self.vehicles):
                    break
                timeout = max(0.0, next_tick - time.monotonic())
                fresh = False
                for key, _ in sel.select(timeout):
                    if key.data is None:
                        fresh = True
                    else:
                        key.data.link.pump()
                if fresh:
                    self._forward_fresh()
                now = time.monotonic()
                if now < next_tick:
                    continue
                io = self.io
                for v in self.vehicles:
                    if io.fresh_pending():  # a long tick (many vehicles) must not hold fresh setpoints back
                        self._forward_fresh()
                    v.link.pump()
                    v.tick(now)
                    fd = v.link.fileno()
                    if registered.get(v) != fd:
                        if v in registered:
                            try:
                                sel.unregister(registered.pop(v))
                            except (KeyError, ValueError, OSError):
                                pass
                        if fd is not None:
                            sel.register(fd, selectors.EVENT_READ, v)
                            registered[v] = fd
                elapsed = time.monotonic() - now
                self.tick_time_max = max(self.tick_time_max, elapsed)
                self.ticks += 1
                next_tick += self.period
                if next_tick < time.monotonic():
                    self.overruns += 1
                    next_tick = time.monotonic() + self.period
                if now >= next_metrics:
                    win = self._metrics(win)
                    next_metrics = now + 5.0
        finally:
            self._metrics(win, final=True, t0=t0, cpu0=cpu0)
            sel.close()
            for v in self.vehicles:
                v.link.close()
            self.io.close()
        return 1 if any(v.lc.phase == "error" for v in self.vehicles) else 0

    def _forward_fresh(self) -> None:
        """Send the fresh setpoints now (this thread owns the links; Zenoh's threads only noted the ids)."""
        self.wakeups += 1
        now = time.monotonic()
        by_id, setpoints, sent_rx = self.by_id, self.io.setpoints, []
        for uid in sorted(self.io.take_fresh()):  # ascending ids: the order the daemon computed them in
            v = by_id.get(uid)
            if v is not None and v.forward(now):
                sp = setpoints.get(uid)
                if sp is not None:
                    sent_rx.append(sp.rx)
        if sent_rx:
            done = time.monotonic()
            delays = self._fwd_delay
            if len(delays) < 200_000:  # bounded between metrics
                delays.extend(done - rx for rx in sent_rx)

    def _metrics(self, win, final: bool = False, t0: float = 0.0, cpu0: float = 0.0):
        now, cpu = time.monotonic(), time.process_time()
        sent = sum(v.link.setpoints_sent for v in self.vehicles)
        w0, c0, s0 = (t0, cpu0, 0) if final else win
        dt = max(now - w0, 1e-9)
        n = max(len(self.vehicles), 1)
        values = {
            "vehicles": len(self.vehicles),
            "cpu_pct": round(100.0 * (cpu - c0) / dt, 2),
            "cpu_pct_per_vehicle": round(100.0 * (cpu - c0) / dt / n, 3),
            "setpoint_hz_per_vehicle": round((sent - s0) / dt / n, 2),
            "setpoints_sent": sent,
            "setpoints_forwarded": sum(v.forwarded for v in self.vehicles),  # at once, on arrival
            "setpoints_resent": sum(v.resent for v in self.vehicles),  # by the tick
            "ticks": self.ticks,
            "overruns": self.overruns,
            "tick_ms_max": round(1000 * self.tick_time_max, 3),
            "setpoints_received": self.io.received,
            "drops": dict(self.io.drops),
            "phases": dict(Counter(v.lc.phase for v in self.vehicles)),
        }
        if self._fwd_delay:  # Zenoh receipt to the setpoint's sendto (ms), forwarded ones since the last metrics
            d = sorted(self._fwd_delay)
            for q in (50, 99, 100):
                values[f"forward_delay_ms_{'max' if q == 100 else f'p{q}'}"] = round(1000.0 * d[min(len(d) - 1, int(q / 100.0 * len(d)))], 3)
        self._fwd_delay = []
        self.io.publish_metrics(self.name, values)
        (log.info if final else log.debug)("metrics: %s", values)
        return (now, cpu, sent)
