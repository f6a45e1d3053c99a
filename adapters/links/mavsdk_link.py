"""The MAVSDK back end (mavsdk 4, the ctypes binding over libcmavsdk).

One ``Mavsdk`` instance per vehicle (a ground-station component, sysid 245). Telemetry
comes from MAVSDK's subscriptions, whose callbacks only store the latest value (a slow
reader would otherwise queue without bound); ``pump()`` hands new positions to the
bridge on its own thread. Commands use the ``*_async`` calls, so nothing blocks the
bridge's loop. Offboard: ``set_velocity_ned`` with the heading held at its value when
offboard started, which MAVSDK resends by itself at 20 Hz (type_mask 0x9C7, velocity +
yaw, not 3527). MAVSDK has no MAVLink 2 signing, so a signed link needs pymavlink.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from adapters.links.base import Link, Pending
from adapters.links.rate import RateKeeper
from adapters.urls import LinkUrl

__all__ = ["MavsdkLink"]

log = logging.getLogger("adapters.mavsdk")


class MavsdkLink(Link):
    name = "mavsdk"
    streams_itself = True

    def __init__(self, url: LinkUrl, *, discover_timeout_s: float = 30.0, **kw) -> None:
        super().__init__(url, **kw)
        if self.signing_key:
            raise ValueError("the MAVSDK back end has no MAVLink 2 signing; use --backend pymavlink on signed links")
        self.discover_timeout_s = discover_timeout_s
        self._sdk = None
        self._system = None
        self._wait = None
        self._lock = threading.Lock()
        self._new_pos = False
        self._pos = None
        self._vel = (0.0, 0.0, 0.0)
        self._heading = 0.0
        self._yaw = math.nan
        self._last_v: tuple[float, float, float] | None = None
        self._last_v_t = 0.0
        self._boot = time.monotonic()
        self._pos_callbacks = 0  # every position MAVSDK delivered (the rate measure; pump() sees the latest only)
        self._texts: list[tuple[str, int, float]] = []  # STATUSTEXTs from MAVSDK's thread, for pump()
        self._fix_type = -1
        self.rates = RateKeeper(self.telemetry_hz)

    # ------------------------------------------------------------------ lifetime
    def open(self) -> None:
        from mavsdk import Configuration, Mavsdk
        from mavsdk.component_type import ComponentType

        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self._sdk.add_any_connection(self.url.mavsdk())
        self._wait = self._sdk.first_autopilot_async(self.discover_timeout_s, self._on_system)
        self.is_open = True

    def _on_system(self, system) -> None:  # MAVSDK's callback thread
        if system is None:
            log.warning("%s: no autopilot within %.0f s", self.url, self.discover_timeout_s)
            return
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self._telemetry = Telemetry(system)
        self._action = Action(system)
        self._offboard = Offboard(system)
        self._telemetry.subscribe_position(self._on_position)
        self._telemetry.subscribe_velocity_ned(self._on_velocity)
        self._telemetry.subscribe_heading(self._on_heading)
        self._telemetry.subscribe_home(self._on_home)
        self._telemetry.subscribe_status_text(self._on_status_text)
        self._telemetry.subscribe_gps_info(self._on_gps_info)
        self._system = system

    def close(self) -> None:
        sdk, self._sdk, self._system = self._sdk, None, None
        if sdk is not None:
            if self._wait is not None:
                sdk.cancel_first_autopilot(self._wait)
            sdk.destroy()
        self.is_open = False

    # ------------------------------------------------------------------ callbacks (MAVSDK's thread): store only
    def _on_position(self, p, _ud=None) -> None:
        with self._lock:
            self._pos = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, p.relative_altitude_m,
                         time.monotonic(), time.time())
            self._new_pos = True
            self._pos_callbacks += 1

    def _on_velocity(self, v, _ud=None) -> None:
        self._vel = (v.north_m_s, v.east_m_s, v.down_m_s)

    def _on_heading(self, h, _ud=None) -> None:
        self._heading = h.heading_deg

    def _on_home(self, p, _ud=None) -> None:
        if p.latitude_deg == 0 and p.longitude_deg == 0:  # "null island": no home yet, never a home
            return
        self.telem.home = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)

    def _on_status_text(self, st, _ud=None) -> None:
        # MAVSDK's StatusTextType runs DEBUG 0 .. EMERGENCY 7; MAV_SEVERITY the other way (EMERGENCY 0 .. DEBUG 7).
        with self._lock:
            self._texts.append((st.text, 7 - int(st.type), time.monotonic()))
            del self._texts[:-16]

    def _on_gps_info(self, g, _ud=None) -> None:
        self._fix_type = int(g.fix_type)  # MAVSDK's FixType numbers are GPS_RAW_INT's (3: 3-D fix)

    # ------------------------------------------------------------------ the bridge's thread
    def pump(self) -> None:
        system = self._system
        if system is None:
            return
        t = self.telem
        now = time.monotonic()
        if system.is_connected():
            if t.sysid == 0:
                from mavsdk.autopilot import Autopilot

                t.sysid = system.get_system_id()
                t.autopilot = "ardupilot" if system.autopilot_type() == Autopilot.ARDUPILOT else "px4"
            t.msg_rx = t.hb_rx = now  # MAVSDK's is_connected: a heartbeat within about 3 s
            t.hb_count += 1
            mode = self._telemetry.flight_mode()
            t.mode, t.external = mode.name, mode.name == "OFFBOARD"
            t.armed = bool(self._telemetry.armed())
        with self._lock:
            pos, new, self._new_pos = self._pos, self._new_pos, False
            texts, self._texts = self._texts, []
            n_pos = self._pos_callbacks
        for text, sev, rx in texts:
            t.add_statustext(text, sev, rx)
        t.fix_type = self._fix_type
        if t.sysid:
            why = self.rates.due(now, n_pos)
            if why:
                (log.info if self.rates.requests <= 1 or "Hz where" in why else log.debug)("%s: %s", self.url, why)
                self._telemetry.set_rate_position_async(float(self.telemetry_hz), lambda result, _ud=None: None)
            t.pos_rate_hz = self.rates.rate_hz
        if new and pos is not None:
            t.lat_deg, t.lon_deg, t.alt_amsl_m, t.rel_alt_m, t.pos_rx, t.pos_rx_wall = pos
            t.msg_rx = max(t.msg_rx, t.pos_rx)  # a position shows the link is up, heartbeat or not
            t.vn, t.ve, t.vd = self._vel
            t.pos_count += 1
            if self.on_position:
                self.on_position(t)

    def _call(self, what: str, fn, *args) -> Pending:
        p = Pending(what)
        if self._system is None:
            p.resolve(False, "NO_SYSTEM")
            return p

        def done(result, _ud=None) -> None:
            p.resolve(result.name == "SUCCESS", result.name)

        fn(*args, done)
        return p

    def prepare_takeoff(self, rel_alt_m: float) -> Pending:
        return self._call("set takeoff altitude", self._action.set_takeoff_altitude_async, float(rel_alt_m))

    def arm(self) -> Pending:
        return self._call("arm", self._action.arm_async)

    def takeoff(self, rel_alt_m: float) -> Pending:
        return self._call("takeoff", self._action.takeoff_async)

    def start_external(self) -> Pending:
        # Offboard needs a setpoint first (NO_SETPOINT_SET otherwise); the bridge has streamed one.
        if self._last_v is None:
            self.send_velocity(0.0, 0.0, 0.0)
        return self._call("offboard start", self._offboard.start_async)

    def set_setpoint_timeout(self, seconds: float) -> Pending:
        """COM_OF_LOSS_T (PX4) or GUID_TIMEOUT (ArduPilot) by MAVSDK's Param plugin, on a thread of its
        own: the binding has only the blocking ``set_param_float``."""
        name = "GUID_TIMEOUT" if self.telem.autopilot == "ardupilot" else "COM_OF_LOSS_T"
        p = Pending(f"set {name}")
        system = self._system
        if system is None:
            p.resolve(False, "NO_SYSTEM")
            return p

        def run() -> None:
            from mavsdk.plugins.param import Param, ParamError

            plugin = Param(system)
            try:
                plugin.set_param_float(name, float(seconds))
                p.resolve(True, "SUCCESS")
            except ParamError as exc:
                p.resolve(False, exc.result.name)
            finally:
                plugin.destroy()

        threading.Thread(target=run, name=f"mavsdk-param-{name}", daemon=True).start()
        return p

    def end_action(self, kind: str) -> Pending:
        self._last_v = None
        if kind == "hold":
            if self.telem.external:
                return self._call("offboard stop (hold)", self._offboard.stop_async)
            return self._call("hold", self._action.hold_async)
        if kind == "land":
            return self._call("land", self._action.land_async)
        if kind == "return":
            return self._call("return", self._action.return_to_launch_async)
        raise ValueError(f"unknown action {kind!r}")

    def send_velocity(self, vn: float, ve: float, vd: float) -> None:
        """Hand MAVSDK a new setpoint when it changed, or every 0.5 s (it resends at 20 Hz itself)."""
        if self._system is None:
            return
        from mavsdk.plugins.offboard import VelocityNedYaw

        now = time.monotonic()
        v = (round(vn, 3), round(ve, 3), round(vd, 3))
        if v == self._last_v and now - self._last_v_t < 0.5:
            return
        if self._last_v is None or math.isnan(self._yaw):
            self._yaw = self._heading
        self._last_v, self._last_v_t = v, now
        self._offboard.set_velocity_ned(VelocityNedYaw(vn, ve, vd, self._yaw))
        self.setpoints_sent += 1
