"""The back-end interface: one vehicle's MAVLink link, whichever library drives it.

A ``Link`` is non-blocking: the bridge's loop calls ``pump()`` when data may be waiting
and ``service()`` at every tick; commands return a ``Pending`` that resolves later (on
COMMAND_ACK, on PARAM_VALUE, or on a library callback), so one thread can run many
vehicles. Two implementations: ``adapters.links.pymavlink_link.PymavlinkLink`` (default) and
``adapters.links.mavsdk_link.MavsdkLink``; ``adapters.links.make_link`` picks one by name.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from adapters.urls import LinkUrl

__all__ = ["Pending", "Telemetry", "Link", "END_ACTIONS", "STATUSTEXT_KEEP"]

END_ACTIONS = ("hold", "land", "return")
STATUSTEXT_KEEP = 16  # STATUSTEXTs kept in Telemetry.statustext


class Pending:
    """A command in flight. ``done`` once resolved; ``ok`` and ``result`` (a MAVLink result name)."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.t0 = time.monotonic()
        self.t_done = math.inf  # monotonic time of the answer
        self.done = False
        self.ok = False
        self.result = ""
        self._lock = threading.Lock()

    def resolve(self, ok: bool, result: str) -> None:
        with self._lock:
            if self.done:
                return
            self.ok, self.result, self.done = ok, result, True
            self.t_done = time.monotonic()

    @classmethod
    def resolved(cls, what: str, ok: bool = True, result: str = "MAV_RESULT_ACCEPTED") -> "Pending":
        p = cls(what)
        p.resolve(ok, result)
        return p

    def __repr__(self) -> str:
        return f"Pending({self.what}: {'done ' + self.result if self.done else 'waiting'})"


@dataclass
class Telemetry:
    """The latest of what a vehicle reported. Times are monotonic except ``pos_rx_wall`` (Unix)."""

    hb_rx: float = -math.inf
    hb_count: int = 0
    msg_rx: float = -math.inf  # the last valid message from the vehicle (its sysid, CRC, signature), heartbeat or not
    autopilot: str = ""  # "px4" or "ardupilot" once a heartbeat is seen
    sysid: int = 0
    mode: str = ""
    external: bool = False  # in PX4 OFFBOARD or ArduPilot GUIDED
    armed: bool = False
    pos_rx: float = -math.inf
    pos_rx_wall: float = 0.0
    pos_count: int = 0
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_amsl_m: float = math.nan
    rel_alt_m: float = math.nan
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    time_boot_ms: int = -1
    reboots: int = 0
    home: tuple[float, float, float] | None = None  # lat, lon, AMSL alt from HOME_POSITION (never 0, 0)
    fix_type: int = -1  # GPS_RAW_INT fix_type (3: 3-D fix); -1 until one is seen
    ekf_flags: int = -1  # EKF_STATUS_REPORT flags (ArduPilot); -1 until one is seen
    statustext: list[str] = field(default_factory=list)  # the latest STATUSTEXTs, oldest first (at most STATUSTEXT_KEEP)
    statustext_meta: list[tuple[float, int]] = field(default_factory=list)  # (monotonic receipt, MAV_SEVERITY) of each
    pos_rate_hz: float = math.nan  # GLOBAL_POSITION_INT rate measured over the last window
    rejected: int = 0  # messages dropped (bad signature, other sysid)
    extra: dict = field(default_factory=dict)

    def add_statustext(self, text: str, severity: int, now: float | None = None) -> None:
        """Record a STATUSTEXT (severity: MAV_SEVERITY, 0 emergency .. 7 debug); keeps the latest STATUSTEXT_KEEP."""
        self.statustext.append(text)
        self.statustext_meta.append((time.monotonic() if now is None else now, int(severity)))
        if len(self.statustext) > STATUSTEXT_KEEP:
            del self.statustext[0], self.statustext_meta[0]

    def texts_since(self, t0: float, max_severity: int = 4) -> list[str]:
        """STATUSTEXTs received at or after monotonic ``t0`` of severity WARNING (4) or worse, without repeats."""
        out: list[str] = []
        for text, (rx, sev) in zip(self.statustext, self.statustext_meta):
            if rx >= t0 and sev <= max_severity and text not in out:
                out.append(text)
        return out

    @property
    def last_rx(self) -> float:
        """Monotonic time of the last valid message from the vehicle (a back end may fill only ``hb_rx``)."""
        return max(self.hb_rx, self.msg_rx)

    @property
    def external_mode(self) -> str:
        """The name of the external-control mode: GUIDED on ArduPilot, OFFBOARD on PX4."""
        return "GUIDED" if self.autopilot == "ardupilot" else "OFFBOARD"


class Link:
    """What the bridge needs from a back end. Subclasses fill ``telem`` and implement the commands."""

    name = "base"
    streams_itself = False  # True: the library resends the last setpoint at its own rate (MAVSDK)

    def __init__(self, url: LinkUrl, *, sysid: int | None = None, signing_key: bytes | None = None,
                 telemetry_hz: float = 10.0) -> None:
        self.url = url
        self.want_sysid = sysid
        self.signing_key = signing_key
        self.telemetry_hz = telemetry_hz
        self.telem = Telemetry()
        self.on_position: Callable[[Telemetry], None] | None = None
        self.setpoints_sent = 0
        self.is_open = False

    # ---- lifetime
    def open(self) -> None: raise NotImplementedError
    def close(self) -> None: raise NotImplementedError
    def fileno(self) -> int | None:
        """A descriptor to select() on, or None if the library reads by itself."""
        return None
    def pump(self) -> None:
        """Read whatever arrived and update ``telem``."""
    def service(self, now: float) -> None:
        """Resend commands, time them out, send heartbeats; called every tick."""

    # ---- commands (non-blocking)
    def prepare_takeoff(self, rel_alt_m: float) -> Pending: raise NotImplementedError
    def arm(self) -> Pending: raise NotImplementedError
    def takeoff(self, rel_alt_m: float) -> Pending: raise NotImplementedError
    def start_external(self) -> Pending: raise NotImplementedError
    def end_action(self, kind: str) -> Pending: raise NotImplementedError
    def send_velocity(self, vn: float, ve: float, vd: float) -> None: raise NotImplementedError
    def set_setpoint_timeout(self, seconds: float) -> Pending:
        """Set the vehicle's own setpoint-loss timeout (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT), s."""
        return Pending.resolved(f"set the setpoint timeout ({self.name})", False, "UNSUPPORTED")
    def cancel_pending(self) -> None:
        """Forget commands still being resent: the bridge moved on (a late resend could undo the next step)."""

    def stop_streaming(self) -> None:
        """Stop any stream the library runs by itself (no-op for pymavlink)."""

