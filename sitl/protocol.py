"""The stand-in's MAVLink protocol: received messages by a table of handlers, commands by a ``MAV_CMD`` table.

ACKs, parameters, SET_MODE and setpoints in; what each flavour accepts and refuses is in
docs/sitl.md (flavours, commands, setpoints).
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Callable

import numpy as np

from guidance.contracts.mavcodec import Packet, msg_type, param_int
from sitl import autopilot as ap
from sitl.autopilot import MAV_RESULT, Mode
from sitl.config import SitlConfig
from sitl.fleet import PARAM_KEYS, SP_NONE, SP_POS, SP_POSVEL, SP_VEL, YAW_RATE_MAX, Fleet
from sitl.telemetry import AP_STREAM_GROUPS, STREAM_OF_MSG, Telemetry
from sitl.transport import Transport
from sitl.vehicles import Vehicles

__all__ = ["MAV_CMD", "MavlinkProtocol", "initial_params"]

MT = {mid: msg_type(mid) for mid in (11, 20, 21, 22, 23, 66, 75, 76, 77, 111, 244)}
MT_SPT = msg_type(84)
_SPT_SIZE = MT_SPT.layout.size
_SPT_UNPACK = MT_SPT.layout.unpack
# The same layout as a numpy record, to read a tick's worth of setpoint payloads in one go.
_SPT_DTYPE = np.dtype([(name, {"I": "<u4", "f": "<f4", "H": "<u2", "B": "u1"}[code])
                       for name, code in zip(MT_SPT.fields, MT_SPT.layout.format.lstrip("<"))])
assert _SPT_DTYPE.itemsize == _SPT_SIZE
assert MT_SPT.fields[:16] == ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate",
                              "type_mask", "target_system", "target_component", "coordinate_frame")

MASK_POS_IGNORE, MASK_VEL_IGNORE, MASK_ACC_IGNORE, MASK_FORCE, MASK_YAW_IGNORE, MASK_YAW_RATE_IGNORE = (
    0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800)
ACCEPTED_MASKS = {  # (frame, mask & 0x3FF) -> setpoint kind; everything else is rejected and counted
    (1, 0x1C7): SP_VEL,  # LOCAL_NED velocity
    (1, 0x1F8): SP_POS,  # LOCAL_NED position
    (1, 0x1C0): SP_POSVEL,  # LOCAL_NED position + velocity
    (8, 0x1C7): SP_VEL,  # BODY_NED velocity
}
# Parameters whose SI value must be above zero (PARAM_SET of 0 or less keeps the old value).
_POSITIVE = frozenset({"speed_max", "accel_max", "climb_rate", "land_speed", "setpoint_timeout"})
# Upper bounds of the SI values (PARAM_SET and DO_CHANGE_SPEED beyond them keep the old value):
# physical bounds well above any multicopter's (the stand-in's default speed limit is 12 m/s), so
# that no hostile value can fling a vehicle beyond what the telemetry's int32 fields hold.
_SI_MAX = {"speed_max": 50.0, "accel_max": 100.0, "climb_rate": 20.0, "land_speed": 20.0, "takeoff_alt": 1.0e4,
           "rtl_alt": 1.0e4}


class MAV_CMD(IntEnum):  # noqa: N801 (MAVLink's own name)
    """The MAV_CMD ids the stand-in handles (any other gets MAV_RESULT_UNSUPPORTED)."""

    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    DO_CHANGE_SPEED = 178
    PREFLIGHT_REBOOT_SHUTDOWN = 246
    COMPONENT_ARM_DISARM = 400
    GET_MESSAGE_INTERVAL = 510
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520


# Accepted, these change the mode or arming state: the next tick sends a HEARTBEAT that shows it.
SHOWN_IN_HEARTBEAT = frozenset({MAV_CMD.COMPONENT_ARM_DISARM, MAV_CMD.NAV_TAKEOFF, MAV_CMD.NAV_LAND,
                                MAV_CMD.NAV_RETURN_TO_LAUNCH, MAV_CMD.DO_SET_MODE})

# A command handler's answer: the MAV_RESULT to ACK, and what to send after the ACK (or None).
Reply = tuple[int, "Callable[[], None] | None"]


def initial_params(cfg: SitlConfig) -> tuple[list[dict[str, float]], dict[str, np.ndarray]]:
    """Each vehicle's parameters in its autopilot's units, and the SI arrays (n,) that drive the fleet."""
    n = cfg.count
    si = {k: np.zeros(n) for k in PARAM_KEYS}
    defaults_si = {"takeoff_alt": 2.5, "setpoint_timeout": 1.0, "disarm_land": 2.0, "disarm_preflight": 10.0,
                   "speed_max": cfg.speed_max, "accel_max": 0.0, "climb_rate": 3.0, "land_speed": 0.7, "rtl_alt": 0.0}
    accels = cfg.accels()  # [kinematics] accel_max_mps2, else each flavour's measured value
    values_all = []
    for i in range(n):
        fl = ap.FLAVOURS[cfg.flavours[i]]
        values = {}
        defaults_si["accel_max"] = float(accels[i])
        for k, val in defaults_si.items():
            si[k][i] = val
        if fl.name == "ardupilot":
            si["disarm_land"][i] = 1.0  # ArduPilot disarms about a second after the land detector fires
        for p in fl.params:
            val = p.default
            if p.key in ("speed_max", "accel_max"):
                val = defaults_si[p.key] / p.to_si  # from [kinematics]
            values[p.name] = float(val)
            if p.key:
                si[p.key][i] = val * p.to_si
        values_all.append(values)
    return values_all, si


class MavlinkProtocol:
    """What each vehicle does with what it receives. The transport's ``Receiver``.

    ``messages`` maps a message id to its handler, ``commands`` a MAV_CMD to its handler
    (``Reply``). Accepted setpoints wait in a buffer that ``apply_setpoints()`` writes into
    the fleet's arrays in one step (the loop calls it each tick; any other message calls it
    first, so a command sees every setpoint that came before it).
    """

    def __init__(self, vehicles: Vehicles, fleet: Fleet, transport: Transport, telemetry: Telemetry,
                 params: list[dict[str, float]], reboot: Callable[[np.ndarray, float], None],
                 stats: dict[str, int], tick_hz: float) -> None:
        n = vehicles.n
        self.v = vehicles
        self.fleet = fleet
        self.out = transport
        self.telemetry = telemetry
        self.param_values = params
        self._reboot = reboot
        self.stats = stats
        self.min_interval_s = 1.0 / tick_hz
        self.rejected = np.zeros(n, dtype=np.int64)
        self._sender_comp = 0  # compid of the sender of the command being handled
        self._last_reject_text = np.full(n, -np.inf)
        # Accepted setpoints since the last apply: i -> the (padded) payload.
        self._sp_pending: dict[int, bytes] = {}
        self.messages: dict[int, Callable[[int, int, Packet], None]] = {
            76: self._on_command_long, 75: self._on_command_int, 11: self._on_set_mode,
            21: self._on_param_list, 20: self._on_param_read, 23: self._on_param_set, 66: self._on_data_stream,
            111: self._on_timesync,
        }
        self.commands: dict[int, Callable[[int, int, tuple], Reply]] = {
            MAV_CMD.COMPONENT_ARM_DISARM: self._arm_disarm,
            MAV_CMD.NAV_TAKEOFF: self._takeoff,
            MAV_CMD.NAV_LAND: self._land,
            MAV_CMD.NAV_RETURN_TO_LAUNCH: self._return_to_launch,
            MAV_CMD.DO_SET_MODE: self._do_set_mode,
            MAV_CMD.REQUEST_MESSAGE: self._request_message,
            MAV_CMD.REQUEST_AUTOPILOT_CAPABILITIES: self._request_capabilities,
            MAV_CMD.SET_MESSAGE_INTERVAL: self._set_message_interval,
            MAV_CMD.GET_MESSAGE_INTERVAL: self._get_message_interval,
            MAV_CMD.PREFLIGHT_REBOOT_SHUTDOWN: self._reboot_shutdown,
            MAV_CMD.DO_CHANGE_SPEED: self._change_speed,
        }

    # ------------------------------------------------------------------ the Receiver interface
    def on_packet(self, i: int, link: int, pkt: Packet) -> None:
        """Handle a received message for vehicle i (unknown message ids are ignored)."""
        h = self.messages.get(pkt.msgid)
        if h is not None:
            if self._sp_pending:
                self.apply_setpoints()  # a command sees every setpoint that came before it
            h(i, link, pkt)

    def on_setpoint(self, i: int, payload: bytes) -> None:
        """Check one SET_POSITION_TARGET_LOCAL_NED; an accepted one waits for ``apply_setpoints``."""
        size = len(payload)
        if size != _SPT_SIZE:  # zero-trimmed (MAVLink 2): the missing bytes are zeros
            payload = payload[:_SPT_SIZE] if size > _SPT_SIZE else payload + bytes(_SPT_SIZE - size)
        (_, x, y, z, vx, vy, vz, _afx, _afy, _afz, yaw, yaw_rate, mask, tsys, tcomp, frame_) = _SPT_UNPACK(payload)
        if tsys != 0 and tsys != self.v.sysids[i]:
            self.stats["ignored_other_sysid"] += 1
            return
        if tcomp != 0 and tcomp != 1:
            return
        kind = ACCEPTED_MASKS.get((frame_, mask & 0x3FF))
        finite = True
        if kind == SP_VEL or kind == SP_POSVEL:
            finite = math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)
        if kind == SP_POS or kind == SP_POSVEL:
            finite = finite and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
        if kind is None or not finite:
            self.rejected[i] += 1
            self.stats["rejected_setpoints"] += 1
            now = self.v.now
            if now - self._last_reject_text[i] >= 1.0:
                self._last_reject_text[i] = now
                self.telemetry.statustext(i, 4, f"setpoint rejected: frame {frame_} type_mask 0x{mask:04X}")
            return
        if self.v.flavour_l[i] == 1:
            f = self.fleet
            if f.mode[i] == Mode.TAKEOFF:
                f.mode[i] = Mode.EXTERNAL  # a GUIDED target ends the GUIDED takeoff, as on ArduPilot
            elif f.mode[i] != Mode.EXTERNAL:
                return  # ArduPilot ignores targets outside GUIDED
        self.stats["setpoints"] += 1
        pend = self._sp_pending
        if i in pend:  # a second one before the tick: the first goes in first, as one by one
            self.apply_setpoints()
            pend = self._sp_pending
        pend[i] = payload

    # ------------------------------------------------------------------ setpoints into the fleet
    def apply_setpoints(self) -> None:
        """Write the setpoints accepted since the last call into the fleet's arrays, in one step."""
        pend = self._sp_pending
        if not pend:
            return
        self._sp_pending = {}
        f = self.fleet
        idx = np.fromiter(pend, dtype=np.int64, count=len(pend))
        a = np.frombuffer(b"".join(pend.values()), dtype=_SPT_DTYPE)
        mask, frame_ = a["type_mask"], a["coordinate_frame"]
        low = mask & 0x3FF
        kind = np.zeros(len(idx), dtype=np.int8)
        for (fr, m), k in ACCEPTED_MASKS.items():  # every one here was accepted, so each gets a kind
            kind[(frame_ == fr) & (low == m)] = k
        f.sp_kind[idx] = kind
        f.sp_body[idx] = frame_ == 8
        hv, hp = kind != SP_POS, kind != SP_VEL
        vel = np.stack((a["vx"], a["vy"], a["vz"]), axis=1).astype(np.float64)
        if hv.all():
            f.sp_vel[idx] = vel
        elif hv.any():
            f.sp_vel[idx[hv]] = vel[hv]
        if hp.any():
            j = idx[hp]
            f.sp_pos[j] = f.home[j] + np.stack((a["x"], a["y"], a["z"]), axis=1).astype(np.float64)[hp]
        yaw, rate = a["yaw"].astype(np.float64), a["yaw_rate"].astype(np.float64)
        f.sp_yaw[idx] = np.where(((mask & MASK_YAW_IGNORE) == 0) & np.isfinite(yaw), yaw, np.nan)
        # A yaw rate is bounded to the rate the fleet turns toward a commanded yaw (a hostile 1e38 rad/s
        # would spin the heading to noise).
        rate = np.minimum(np.maximum(rate, -YAW_RATE_MAX), YAW_RATE_MAX)
        f.sp_yaw_rate[idx] = np.where(((mask & MASK_YAW_RATE_IGNORE) == 0) & np.isfinite(rate), rate, np.nan)
        f.sp_time[idx] = self.v.now

    # ------------------------------------------------------------------ helpers
    def _for_me(self, i: int, target_system: int, target_component: int | None = None) -> bool:
        if target_system != 0 and target_system != self.v.sysids[i]:
            self.stats["ignored_other_sysid"] += 1
            return False
        return target_component is None or target_component in (0, 1)

    def _ack(self, i: int, link: int, command: int, result: int, pkt: Packet) -> None:
        self.out.emit(i, MT[77], MT[77].pack_kw(command=command, result=int(result), target_system=pkt.sysid,
                                                target_component=pkt.compid), link)

    def _refuse(self, i: int) -> int:
        return ap.FLAVOURS[self.v.flavours[i]].refuse_result

    def _clear_setpoint_if_ap(self, i: int) -> None:
        if self.v.flavour_l[i] == 1:
            self.fleet.sp_kind[i] = SP_NONE

    # ------------------------------------------------------------------ commands
    def _on_command_long(self, i: int, link: int, pkt: Packet) -> None:
        p1, p2, p3, p4, p5, p6, p7, cmd, tsys, tcomp, _conf = MT[76].unpack(pkt.payload)
        if self._for_me(i, tsys, tcomp):
            self.command(i, link, pkt, cmd, (p1, p2, p3, p4, p5, p6, p7))

    def _on_command_int(self, i: int, link: int, pkt: Packet) -> None:
        p1, p2, p3, p4, x, y, z, cmd, tsys, tcomp = MT[75].unpack(pkt.payload)[:10]
        if self._for_me(i, tsys, tcomp):
            self.command(i, link, pkt, cmd, (p1, p2, p3, p4, float(x), float(y), z))

    def command(self, i: int, link: int, pkt: Packet, cmd: int, p: tuple) -> None:
        """Run command ``cmd`` (params p1..p7 as ``p``) on vehicle i and ACK it on ``link`` to ``pkt``'s sender."""
        self.stats["commands"] += 1
        self._sender_comp = pkt.compid
        handler = self.commands.get(cmd)
        result, after = handler(i, link, p) if handler is not None else (MAV_RESULT.UNSUPPORTED, None)
        self._ack(i, link, cmd, result, pkt)
        if result == MAV_RESULT.ACCEPTED and cmd in SHOWN_IN_HEARTBEAT:
            self.telemetry.heartbeat_now(i, self.v.now)
        if after is not None:
            after()

    def _arm_disarm(self, i: int, link: int, p: tuple) -> Reply:
        f, now = self.fleet, self.v.now
        px4 = self.v.flavour_l[i] == 0
        if p[0] >= 0.5:
            if f.armed[i]:
                return MAV_RESULT.ACCEPTED, None
            if not self.v.ready[i]:
                # Warming up (or no GPS): the pre-arm checks fail, and say why before the ACK.
                fl = self.v.flavour_l[i]
                for text in ap.arm_refusal_texts(fl, self.v.gps_ok[i] if px4 else self.v.has_fix[i], int(f.mode[i])):
                    self.telemetry.statustext(i, ap.SEVERITY_CRITICAL, text)
                return ap.FLAVOURS[self.v.flavours[i]].arm_refused, None
            if not px4 and f.mode[i] in (Mode.LAND, Mode.RTL, Mode.RTL_LAND):
                return self._refuse(i), None
            f.arm(i, True, now)
            return MAV_RESULT.ACCEPTED, self._px4_text(i, ap.SEVERITY_INFO, "Armed by external command")
        if f.in_air_one(i) and param_int(p[1]) != 21196:  # 21196: force
            if px4:  # Commander::disarm: not landed -> TRANSITION_DENIED -> TEMPORARILY_REJECTED
                self.telemetry.statustext(i, ap.SEVERITY_CRITICAL, "Disarming denied: not landed")
                return MAV_RESULT.TEMPORARILY_REJECTED, None
            return MAV_RESULT.FAILED, None
        f.arm(i, False, now)
        if px4 and f.mode[i] in (Mode.LAND, Mode.TAKEOFF, Mode.RTL, Mode.RTL_LAND):
            f.set_mode(i, Mode.IDLE, now)
        return MAV_RESULT.ACCEPTED, self._px4_text(i, ap.SEVERITY_INFO, "Disarmed by external command")

    def _px4_text(self, i: int, severity: int, text: str) -> "Callable[[], None] | None":
        """A STATUSTEXT to send after the ACK, on PX4 only (its mavlink_log_info/critical texts)."""
        if self.v.flavour_l[i] != 0:
            return None
        return lambda: self.telemetry.statustext(i, severity, text)

    def _px4_rejected(self, i: int, mode_name: str) -> int:
        """PX4's answer to a mode it cannot enter now: TEMPORARILY_REJECTED, and Commander::printRejectMode's text.

        PX4 (Commander.cpp) prints "Switching to <mode> is currently not available" when the request
        comes from component 190 (MAV_COMP_ID_MISSIONPLANNER, a GCS); it answers the same either way.
        """
        if self._sender_comp == 190:
            self.telemetry.statustext(i, ap.SEVERITY_CRITICAL, f"Switching to {mode_name} is currently not available")
        return MAV_RESULT.TEMPORARILY_REJECTED

    def _takeoff(self, i: int, link: int, p: tuple) -> Reply:
        f, now = self.fleet, self.v.now
        alt = p[6]
        if self.v.flavour_l[i] == 0 and not self.v.gps_ok[i]:
            return self._px4_rejected(i, "Takeoff"), None
        if self.v.flavour_l[i] == 1 and (not f.armed[i] or not self.v.gps_ok[i]):
            return MAV_RESULT.FAILED, None
        if self.v.flavour_l[i] == 0:  # PX4: p7 AMSL, NaN: MIS_TAKEOFF_ALT; armed or not (Commander: a mode change)
            # navigator takeoff.cpp: NaN -> current altitude + MIS_TAKEOFF_ALT ("Using default takeoff
            # altitude"); a target below the vehicle is clamped to where it is ("Already higher than
            # takeoff altitude"): ACCEPTED, AUTO.TAKEOFF, no climb (on the ground: auto-disarm later).
            # The navigator's texts follow Commander's ACK.
            if math.isfinite(alt):
                rel = alt - self.v.home_geo[i, 2]
                text = None
                if self.v.home_geo[i, 2] + f.home[i, 2] - f.pos[i, 2] > alt:  # below the vehicle, AMSL
                    text = (ap.SEVERITY_CRITICAL, "Already higher than takeoff altitude")
            else:
                rel = f.params["takeoff_alt"][i] + (f.home[i, 2] - f.pos[i, 2])
                text = (ap.SEVERITY_INFO, f"Using default takeoff altitude: {f.params['takeoff_alt'][i]:.1f} m")
            f.takeoff(i, rel, now)
            return MAV_RESULT.ACCEPTED, (lambda: self.telemetry.statustext(i, *text)) if text else None
        # ArduPilot: p7 relative; NaN: PILOT_TKOFF_ALT. Mode::do_user_takeoff refuses a target not above
        # the vehicle ("can't takeoff downwards"), so p7 = 0 on the ground is FAILED.
        # Modes with a user takeoff (Mode::has_user_takeoff): GUIDED and, of the modelled ones, LOITER.
        rel = alt if math.isfinite(alt) else f.params["takeoff_alt"][i]
        loiter = f.mode[i] == Mode.HOLD and f.mode_code[i] == ap.AP_LOITER
        if not (f.mode[i] == Mode.EXTERNAL or loiter) or f.in_air_one(i) or rel <= 0:
            return MAV_RESULT.FAILED, None  # ArduPilot: from the ground, in a mode with a user takeoff
        f.takeoff(i, rel, now, ap.AP_LOITER if loiter else 0)
        return MAV_RESULT.ACCEPTED, None

    def _land(self, i: int, link: int, p: tuple) -> Reply:
        if not self.fleet.armed[i]:
            return (self._px4_rejected(i, "Land") if self.v.flavour_l[i] == 0 else self._refuse(i)), None
        self._clear_setpoint_if_ap(i)
        self.fleet.set_mode(i, Mode.LAND, self.v.now, ap.AP_LAND)
        return MAV_RESULT.ACCEPTED, self._px4_text(i, ap.SEVERITY_INFO, "Landing at current position")

    def _return_to_launch(self, i: int, link: int, p: tuple) -> Reply:
        f = self.fleet
        if not (f.armed[i] and f.in_air_one(i) and self.v.gps_ok[i]):
            return (self._px4_rejected(i, "Return") if self.v.flavour_l[i] == 0 else self._refuse(i)), None
        self._clear_setpoint_if_ap(i)
        f.set_mode(i, Mode.RTL, self.v.now, ap.AP_RTL)
        return MAV_RESULT.ACCEPTED, self._px4_text(i, ap.SEVERITY_INFO, "Returning to launch")

    def _do_set_mode(self, i: int, link: int, p: tuple) -> Reply:
        return self.set_mode(i, p[0], p[1], p[2]), None

    def _request_message(self, i: int, link: int, p: tuple) -> Reply:
        mid = param_int(p[0])
        if not self.telemetry.can_send(mid):
            return MAV_RESULT.UNSUPPORTED, None
        if self.v.flavour_l[i] == 0 and not (self.v.has_fix[i] if mid == 242 else self.v.gps_ok[i] or mid not in (32, 33)):
            # PX4 (MavlinkReceiver::handle_request_message_command): DENIED when the stream has
            # nothing to send (no home, no valid position). ArduPilot ACCEPTs and sends nothing.
            return MAV_RESULT.DENIED, None
        return MAV_RESULT.ACCEPTED, lambda: self.telemetry.send_message(i, mid, link)

    def _request_capabilities(self, i: int, link: int, p: tuple) -> Reply:
        return MAV_RESULT.ACCEPTED, lambda: self.telemetry.autopilot_version(i, link)

    def _set_message_interval(self, i: int, link: int, p: tuple) -> Reply:
        mid = param_int(p[0])
        s = STREAM_OF_MSG.get(mid)
        if s is None:
            return (MAV_RESULT.DENIED if self.v.flavour_l[i] == 0 else MAV_RESULT.FAILED), None
        us = p[1]  # -1: off, 0 (or NaN): the default, > 0: microseconds (at most once per tick)
        if us == -1:
            iv = math.inf
        elif us == 0 or not math.isfinite(us):
            iv = self.telemetry.default_interval[s]
        elif us > 0:
            iv = max(us / 1e6, self.min_interval_s)
        else:
            return MAV_RESULT.DENIED, None
        self.telemetry.set_interval(i, s, iv, self.v.now)
        return MAV_RESULT.ACCEPTED, None

    def _get_message_interval(self, i: int, link: int, p: tuple) -> Reply:
        mid = param_int(p[0])
        s = STREAM_OF_MSG.get(mid)
        if s is None and not 0 <= mid <= 0xFFFF:
            return MAV_RESULT.DENIED, None  # not a message id MESSAGE_INTERVAL can name (uint16)
        iv = self.telemetry.interval[i, s] if s is not None else None
        us = 0 if iv is None else (-1 if not math.isfinite(iv) else min(int(iv * 1e6), 0x7FFFFFFF))
        return MAV_RESULT.ACCEPTED, lambda: self.out.emit(
            i, MT[244], MT[244].pack_kw(message_id=mid, interval_us=us), link)

    def _reboot_shutdown(self, i: int, link: int, p: tuple) -> Reply:
        if param_int(p[0]) != 1:  # only "reboot the autopilot"
            return MAV_RESULT.UNSUPPORTED, None
        if self.fleet.armed[i]:
            return (MAV_RESULT.DENIED if self.v.flavour_l[i] == 0 else MAV_RESULT.FAILED), None
        return MAV_RESULT.ACCEPTED, lambda: self._reboot(np.array([i]), 1.0)

    def _change_speed(self, i: int, link: int, p: tuple) -> Reply:
        # p2 speed (m/s), -1 no change
        if math.isfinite(p[1]) and 0 < p[1] <= _SI_MAX["speed_max"]:
            self.fleet.params["speed_max"][i] = p[1]
            return MAV_RESULT.ACCEPTED, None
        return (MAV_RESULT.ACCEPTED if p[1] == -1 else MAV_RESULT.DENIED), None

    # ------------------------------------------------------------------ modes
    def _on_set_mode(self, i: int, link: int, pkt: Packet) -> None:
        custom, tsys, base = MT[11].unpack(pkt.payload)
        if not self._for_me(i, tsys):
            return
        self._sender_comp = pkt.compid
        if self.v.flavour_l[i] == 0:
            p2, p3 = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        else:
            p2, p3 = custom, 0
        result = self.set_mode(i, float(base | 1), float(p2), float(p3))
        self._ack(i, link, 11, result, pkt)
        if result == MAV_RESULT.ACCEPTED:
            self.telemetry.heartbeat_now(i, self.v.now)

    def set_mode(self, i: int, p1: float, p2: float, p3: float) -> int:
        """DO_SET_MODE's params (base mode, custom main, custom sub) on vehicle i; the MAV_RESULT."""
        f = self.fleet
        now = self.v.now
        px4 = self.v.flavour_l[i] == 0
        decoded = ap.decode_set_mode(self.v.flavour_l[i], p1, p2, p3)
        if decoded is None:
            return MAV_RESULT.DENIED
        what, code = decoded
        gps_ok = self.v.gps_ok[i]
        armed = bool(f.armed[i])
        if not px4 and not armed:
            gps_ok = True  # ArduCopter: any mode while disarmed (Copter::set_mode, ignore_checks)
        if what == "unsupported":
            if px4:
                if param_int(p2) == ap.PX4_MAIN_AUTO:  # an AUTO sub mode PX4 does not have
                    self.telemetry.statustext(i, ap.SEVERITY_CRITICAL, "Unsupported auto mode")
                    return MAV_RESULT.TEMPORARILY_REJECTED
                return MAV_RESULT.ACCEPTED  # an unknown main mode: nothing changes (Commander: NOT_CHANGED)
            if code not in ap.AP_COPTER_MODES:  # GCS_MAVLINK::_set_mode_common, AP_Vehicle::notify_no_such_mode
                self.telemetry.statustext(i, ap.SEVERITY_WARNING, f"No such mode {code}")
                return MAV_RESULT.FAILED
            return MAV_RESULT.UNSUPPORTED  # a real Copter mode the stand-in does not model (docs/sitl.md)
        if what == "mission":
            return self._px4_rejected(i, "Mission")  # no mission uploaded
        if what == "external":
            if not gps_ok:
                return self._px4_rejected(i, "Offboard") if px4 else MAV_RESULT.FAILED
            if px4:
                # PX4 engages OFFBOARD only while the setpoint stream is alive.
                if f.sp_kind[i] == SP_NONE or now - f.sp_time[i] > f.params["setpoint_timeout"][i]:
                    return self._px4_rejected(i, "Offboard")
            elif f.mode[i] != Mode.EXTERNAL:
                f.sp_kind[i] = SP_NONE  # ArduPilot: entering GUIDED holds until a target comes
            if f.mode[i] != Mode.EXTERNAL:
                f.set_mode(i, Mode.EXTERNAL, now, code)
            return MAV_RESULT.ACCEPTED
        if what == "takeoff":
            if not gps_ok:
                return self._px4_rejected(i, "Takeoff")
            f.takeoff(i, f.params["takeoff_alt"][i] + (f.home[i, 2] - f.pos[i, 2]), now)
            return MAV_RESULT.ACCEPTED
        if what in ("hold", "rtl") and not gps_ok:
            return self._px4_rejected(i, "Hold" if what == "hold" else "Return") if px4 else MAV_RESULT.FAILED
        mode = {"hold": Mode.HOLD, "land": Mode.LAND, "rtl": Mode.RTL, "idle": Mode.IDLE}[what]
        if what == "hold" and not f.in_air_one(i) and not armed:
            mode = Mode.IDLE if px4 else Mode.HOLD
        self._clear_setpoint_if_ap(i)
        f.set_mode(i, mode, now, code)
        return MAV_RESULT.ACCEPTED

    # ------------------------------------------------------------------ parameters
    def _param_value(self, i: int, link: int, name: str, index: int) -> None:
        values = self.param_values[i]
        self.out.emit(i, MT[22], MT[22].pack_kw(param_id=name.encode(), param_value=values[name], param_type=9,
                                                param_count=len(values), param_index=index), link)

    def _on_param_list(self, i: int, link: int, pkt: Packet) -> None:
        tsys, tcomp = MT[21].unpack(pkt.payload)
        if self._for_me(i, tsys, tcomp):
            for k, name in enumerate(list(self.param_values[i])):
                self._param_value(i, link, name, k)

    def _on_param_read(self, i: int, link: int, pkt: Packet) -> None:
        index, tsys, tcomp, pid = MT[20].unpack(pkt.payload)
        if not self._for_me(i, tsys, tcomp):
            return
        names = list(self.param_values[i])
        if index >= 0:
            if index < len(names):
                self._param_value(i, link, names[index], index)
            return
        name = pid.split(b"\0", 1)[0].decode(errors="replace")
        if name in self.param_values[i]:
            self._param_value(i, link, name, names.index(name))
        # an unknown name gets no answer, as on PX4 and ArduPilot

    def _on_param_set(self, i: int, link: int, pkt: Packet) -> None:
        value, tsys, tcomp, pid, _ptype = MT[23].unpack(pkt.payload)
        if not self._for_me(i, tsys, tcomp):
            return
        name = pid.split(b"\0", 1)[0].decode(errors="replace")
        prm = ap.FLAVOURS[self.v.flavours[i]].param(name)
        if prm is None or not math.isfinite(value):
            return
        index = list(self.param_values[i]).index(name)
        si = value * prm.to_si
        if prm.key and (si < 0 or (prm.key in _POSITIVE and value <= 0) or si > _SI_MAX.get(prm.key, math.inf)):
            # out of range: the autopilot keeps the old value and reports it
            self._param_value(i, link, name, index)
            return
        self.param_values[i][name] = float(value)
        if prm.key:
            self.fleet.params[prm.key][i] = value * prm.to_si
        self._param_value(i, link, name, index)

    # ------------------------------------------------------------------ streams, time
    def _on_data_stream(self, i: int, link: int, pkt: Packet) -> None:
        rate, tsys, tcomp, stream_id, start = MT[66].unpack(pkt.payload)
        if self.v.flavour_l[i] != 1 or not self._for_me(i, tsys, tcomp):
            return  # PX4 ignores REQUEST_DATA_STREAM
        iv = 1.0 / rate if start and rate > 0 else math.inf
        for s in AP_STREAM_GROUPS.get(stream_id, ()):
            self.telemetry.set_interval(i, s, iv, self.v.now)

    def _on_timesync(self, i: int, link: int, pkt: Packet) -> None:
        tc1, ts1 = MT[111].unpack(pkt.payload)[:2]
        if tc1 == 0:
            now_ns = int((self.v.now - self.v.boot_time[i]) * 1e9)
            self.out.emit(i, MT[111], MT[111].pack_kw(tc1=now_ns, ts1=ts1, target_system=pkt.sysid,
                                                      target_component=pkt.compid), link)
