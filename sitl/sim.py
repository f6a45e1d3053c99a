"""The stand-in's event loop: N simulated vehicles, each its own MAVLink system on its own sockets.

One thread, one epoll loop (Linux) over every vehicle's sockets, and a
fixed-rate tick that steps the whole fleet's kinematics (``sitl.fleet``, vectorised) and
sends the telemetry that is due. Per-vehicle Python runs only for packets: a received
command or setpoint writes one row of the fleet's arrays, and each telemetry packet is one
``struct.pack`` plus a C CRC (``sitl.mavcodec``).

Links (PX4 SITL's scheme, configurable): vehicle i binds an ephemeral UDP port on the
loopback (or all interfaces for a non-loopback host) and sends its API link to
``host:port_base + i``; with ``gcs_port`` set, a second socket per vehicle sends the GCS
link to ``host:gcs_port`` (one port shared by all). Replies go to the fixed destination,
as PX4's ``mavlink start -o`` does. System id: ``sysid_base + i``, wrapped into 1..255
past 255 (docs/sitl.md says why that is safe on per-vehicle ports, and why the shared GCS
link is then only given to vehicles with a unique system id).

Clocks: the sim clock advances by wall time x ``speed_up`` per tick, but by at most three
tick periods, so an overloaded loop shows as a real-time factor below 1 rather than as
jumps. Every MAVLink time stamp (time_boot_ms, time_usec) and every timeout (COM_OF_LOSS_T,
GUID_TIMEOUT, auto-disarm) is on the sim clock; added link latency is on the wall clock.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import select
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from guidance.contracts.frames import AnchoredGeodesy, GeoOrigin, swarm_to_geodetic
from guidance.contracts.mavcodec import _CRC_BYTES, Signer, _crc16, frame, msg_type, parse, verify_signature
from guidance.contracts.scenario import Scenario, ScenarioError, SitlFault
from sitl import autopilot as ap
from sitl.autopilot import MAV_RESULT, Mode
from sitl.fleet import PARAM_KEYS, SP_NONE, SP_POS, SP_POSVEL, SP_VEL, Fleet

__all__ = ["SitlConfig", "Simulator", "STREAMS", "sysid_for"]

log = logging.getLogger("sitl")

# Telemetry streams: (name, message id). Column s of the interval arrays is STREAMS[s].
STREAMS = (
    ("heartbeat", 0),
    ("global_position_int", 33),
    ("local_position_ned", 32),
    ("attitude", 30),
    ("sys_status", 1),
    ("extended_sys_state", 245),
    ("gps_raw_int", 24),
    ("home_position", 242),
)
STREAM_OF_MSG = {mid: s for s, (_, mid) in enumerate(STREAMS)}
S_HB, S_GPI, S_LPN, S_ATT, S_SYS, S_EXT, S_GPS, S_HOME = range(len(STREAMS))
# ArduPilot REQUEST_DATA_STREAM groups -> our streams (MAV_DATA_STREAM_*).
AP_STREAM_GROUPS = {
    0: (S_GPI, S_LPN, S_ATT, S_SYS, S_EXT, S_GPS),  # ALL
    2: (S_SYS, S_EXT, S_GPS),  # EXTENDED_STATUS
    6: (S_GPI, S_LPN),  # POSITION
    10: (S_ATT,),  # EXTRA1
}

# Messages that need a valid signature when signing is on (the rest may be unsigned).
SIGNED_ONLY = frozenset({76, 75, 84, 11, 23, 66})

MT = {mid: msg_type(mid) for mid in (0, 1, 24, 30, 32, 33, 77, 148, 242, 245, 22, 244, 253, 111)}
for _mid, _fields in ((33, ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")),
                      (32, ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz")),
                      (30, ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")),
                      (0, ("custom_mode", "type", "autopilot", "base_mode", "system_status", "mavlink_version"))):
    assert MT[_mid].fields == _fields, (_mid, MT[_mid].fields)  # the hot paths below pack in this order
MT_SPT = msg_type(84)
_SPT_EXTRA = MT_SPT.extra_byte
_SPT_SIZE = MT_SPT.layout.size
_SPT_UNPACK = MT_SPT.layout.unpack
# The same layout as a numpy record, to read a tick's worth of setpoint payloads in one go.
_SPT_DTYPE = np.dtype([(name, {"I": "<u4", "f": "<f4", "H": "<u2", "B": "u1"}[code])
                       for name, code in zip(MT_SPT.fields, MT_SPT.layout.format.lstrip("<"))])
assert _SPT_DTYPE.itemsize == _SPT_SIZE
assert MT_SPT.fields[:16] == ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate",
                              "type_mask", "target_system", "target_component", "coordinate_frame")
MT_CMD_LONG = msg_type(76)
MT_CMD_INT = msg_type(75)

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, AHRS, prearm check.
SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000 | 0x10000000
SENSOR_GPS = 0x20
HEALTH_ALL = 0x3FFFFFFF
SENSOR_PREARM = 0x10000000
CAPABILITIES = 2 | 8 | 128 | 8192  # PARAM_FLOAT, COMMAND_INT, SET_POSITION_TARGET_LOCAL_NED, MAVLINK2
SW_VERSION = {0: (1 << 24) | (15 << 16) | (0 << 8) | 255, 1: (4 << 24) | (5 << 16) | (0 << 8) | 255}

MASK_POS_IGNORE, MASK_VEL_IGNORE, MASK_ACC_IGNORE, MASK_FORCE, MASK_YAW_IGNORE, MASK_YAW_RATE_IGNORE = (
    0x7, 0x38, 0x1C0, 0x200, 0x400, 0x800)
ACCEPTED_MASKS = {  # (frame, mask & 0x3FF) -> setpoint kind; everything else is rejected and counted
    (1, 0x1C7): SP_VEL,  # LOCAL_NED velocity
    (1, 0x1F8): SP_POS,  # LOCAL_NED position
    (1, 0x1C0): SP_POSVEL,  # LOCAL_NED position + velocity
    (8, 0x1C7): SP_VEL,  # BODY_NED velocity
}


_HDR = struct.Struct("<BBBBBBHB")  # a MAVLink 2 header after the start byte: len incompat compat seq sysid compid msgid
MAX_DATAGRAM = 1400  # bytes of packets bundled into one UDP datagram (below an Ethernet MTU)
_EXTERNAL = int(Mode.EXTERNAL)
_EXT_PAYLOAD = {ls: MT[245].pack_kw(vtol_state=0, landed_state=ls) for ls in range(5)}


def sysid_for(sysid_base: int, i: int) -> int:
    """System id of vehicle i: sysid_base + i, wrapped into 1..255 (0 is broadcast)."""
    return (sysid_base - 1 + i) % 255 + 1


@dataclass
class SitlConfig:
    """Everything the simulator needs, resolved from a scenario and command-line overrides."""

    count: int
    uav_ids: list[int]
    homes: np.ndarray  # (n, 2) swarm frame, m
    origin: GeoOrigin
    flavours: list[str]
    host: str = "127.0.0.1"
    port_base: int = 14540
    sysid_base: int = 1
    gcs_port: int = 0
    speed_up: float = 1.0
    tick_hz: float = 100.0
    rates_hz: dict[str, float] = field(default_factory=dict)
    signing_key: bytes | None = None
    loss_up: float = 0.0
    loss_down: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0
    faults: list[SitlFault] = field(default_factory=list)
    tlog: str | None = None
    tau_s: float = 0.3
    accel_max: float = 4.0
    speed_max: float = 12.0

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides) -> "SitlConfig":
        """The scenario's values, then any non-None override (same names as the fields)."""
        v, s = scenario.vehicles, scenario.sitl
        ids = scenario.uav_ids()
        entry = {e.id: e.autopilot for e in v.entries if e.autopilot}
        flavour_all = overrides.pop("autopilot", None)
        flavours = [flavour_all or entry.get(uid, v.autopilot) for uid in ids]
        tele = scenario.rates.telemetry_hz
        rates = {
            "heartbeat": s.heartbeat_hz,
            "global_position_int": tele if s.position_hz is None else s.position_hz,
            "local_position_ned": tele if s.position_hz is None else s.position_hz,
            "attitude": tele if s.attitude_hz is None else s.attitude_hz,
            "sys_status": s.status_hz,
            "extended_sys_state": s.status_hz,
            "gps_raw_int": s.gps_hz,
            "home_position": s.home_hz,
        }
        key_hex = overrides.pop("signing_key", None) or v.signing_key
        cfg = cls(
            count=scenario.count,
            uav_ids=ids,
            homes=scenario.initial_positions(),
            origin=GeoOrigin.from_scenario(scenario),
            flavours=flavours,
            host=v.host,
            port_base=v.port_base,
            sysid_base=v.sysid_base,
            gcs_port=v.gcs_port,
            speed_up=s.speed_up,
            tick_hz=s.tick_hz,
            rates_hz=rates,
            signing_key=(key_hex if isinstance(key_hex, bytes) else parse_key(key_hex, scenario.path or scenario.name))
            if key_hex else None,
            loss_up=s.loss_up,
            loss_down=s.loss_down,
            latency_s=s.latency_ms / 1000.0,
            jitter_s=s.jitter_ms / 1000.0,
            seed=s.seed,
            faults=list(s.faults),
            tau_s=scenario.kinematics.tau_s,
            accel_max=scenario.kinematics.accel_max_mps2,
            speed_max=scenario.kinematics.speed_max_mps,
        )
        for k, val in overrides.items():
            if val is None:
                continue
            if not hasattr(cfg, k):
                raise TypeError(f"SitlConfig has no field {k!r}")
            setattr(cfg, k, val)
        if cfg.port_base + cfg.count - 1 > 65535:
            raise ScenarioError(f"{scenario.path or scenario.name}: port_base {cfg.port_base} + {cfg.count} vehicles "
                                "runs past port 65535")
        known = set(ids)
        for f in cfg.faults:
            bad = [x for x in f.ids if x not in known]
            if bad:
                raise ScenarioError(f"{scenario.path or scenario.name}: sitl.faults: UAV ids {bad} are not in the swarm "
                                    f"(ids {ids[0]}..{ids[-1]})")
        return cfg


def parse_key(text: str, where: str = "signing key") -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ScenarioError(f"{where}: signing key: expected 64 hex characters (32 bytes)")
    return key


class _Tlog:
    """A .tlog: each record is an 8-byte big-endian microsecond Unix time and one packet."""

    _stamp = struct.Struct(">Q")

    def __init__(self, path: str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb", buffering=1 << 20)

    def write(self, packet: bytes) -> None:
        self._f.write(self._stamp.pack(int(time.time() * 1e6)) + packet)

    def close(self) -> None:
        self._f.close()


class Simulator:
    """The fleet, its sockets and its loop. ``open()``, then ``run()``; ``close()`` on every path.

    Counters are in ``self.stats`` (a dict), per-vehicle rejected setpoints in
    ``self.rejected``. ``self.sim_now`` is the sim clock (s) and ``rtf()`` the real-time
    factor so far.
    """

    def __init__(self, cfg: SitlConfig) -> None:
        self.cfg = cfg
        n = self.n = cfg.count
        self.sysids = [sysid_for(cfg.sysid_base, i) for i in range(n)]
        self.flavour = np.array([ap.FLAVOUR_CODES[f] for f in cfg.flavours], dtype=np.int8)
        self.flavour_l = self.flavour.tolist()
        home = np.zeros((n, 3))
        home[:, :2] = cfg.homes[:n]
        self.home_geo = swarm_to_geodetic(home[:, 0], home[:, 1], home[:, 2], cfg.origin)  # (n, 3)
        # Parameters: stored per vehicle in the autopilot's units; the SI copy drives the fleet.
        self.param_values: list[dict[str, float]] = []
        si = {k: np.zeros(n) for k in PARAM_KEYS}
        defaults_si = {"takeoff_alt": 2.5, "setpoint_timeout": 1.0, "disarm_land": 2.0, "disarm_preflight": 10.0,
                       "speed_max": cfg.speed_max, "accel_max": cfg.accel_max, "climb_rate": 3.0, "land_speed": 0.7}
        for i in range(n):
            fl = ap.FLAVOURS[cfg.flavours[i]]
            values = {}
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
            self.param_values.append(values)
        self.fleet = Fleet(home, self.flavour, cfg.tau_s, si)
        self.fleet.prime()
        self.geo = AnchoredGeodesy(cfg.origin, home)
        self._sys_payload: dict[bool, bytes] = {}
        self._hb_payload: dict[tuple, bytes] = {}
        self._home_payload: dict[int, bytes] = {}
        # Streams: interval (sim s, inf = off) and next due time per vehicle and stream.
        default = np.array([1.0 / cfg.rates_hz.get(name, 0) if cfg.rates_hz.get(name, 0) > 0 else np.inf
                            for name, _ in STREAMS])
        self.default_interval = default
        self.interval = np.tile(default, (n, 1))
        rng = np.random.default_rng(cfg.seed)
        # Phases: spread over each stream's period across the fleet, but on a per-vehicle grid of
        # the fastest stream's period, so that one vehicle's streams fall due in the same tick and
        # go out in one datagram (as PX4 bundles what one mavlink iteration sends).
        finite = np.isfinite(default)
        base_iv = default[finite].min() if finite.any() else 1.0
        grid = rng.uniform(0, base_iv, (n, 1))
        steps = np.floor(rng.uniform(0, 1, (n, len(STREAMS))) * np.where(finite, default / base_iv, 0.0))
        self.next_due = np.where(finite, grid + steps * base_iv, np.inf)
        # A heartbeat at once, so clients discover every vehicle immediately (then on its grid phase).
        if finite[S_HB]:
            self.next_due[:, S_HB] -= default[S_HB]
        else:
            self.next_due[:, S_HB] = 0.0
        self.boot_time = np.zeros(n)  # sim time of each vehicle's (re)boot
        self.gps_lost_until = np.zeros(n)
        self.silent_until = np.zeros(n)
        self.silent_l = [False] * n
        self.gps_ok_l = [True] * n
        self.rejected = np.zeros(n, dtype=np.int64)
        self._last_reject_text = np.full(n, -np.inf)
        self.stats = {k: 0 for k in ("tx", "rx", "tx_dropped", "rx_dropped", "ignored_other_sysid", "rejected_setpoints",
                                     "setpoints", "commands", "bad_signature", "unsigned_rejected", "send_errors",
                                     "ticks", "late_ticks")}
        self.rng = random.Random(cfg.seed)
        self.sim_now = 0.0
        self._faults = sorted(cfg.faults, key=lambda f: f.at_s)
        self._fault_next = 0
        self._delayed: list = []  # heap of (due wall, n, kind, ...)
        self._delay_seq = 0
        self._last_due: dict = {}
        self._sig_streams: dict = {}
        self.tlog = _Tlog(cfg.tlog) if cfg.tlog else None
        self.sel: select.epoll | None = None
        self.socks: list[socket.socket] = []
        self.api_sock: list[socket.socket] = []
        self.gcs_sock: list[socket.socket | None] = []
        self.api_dest: list[tuple[str, int]] = []
        self.gcs_dest: tuple[str, int] | None = None
        self.seq = [[0] * n, [0] * n]  # per link (0 API, 1 GCS)
        self.signers: list[list[Signer | None]] = [[None] * n, [None] * n]
        self._stop = False
        self._plain = False
        self._fast_rx = False
        # Outgoing datagrams being filled this loop iteration: per link, per vehicle; sent by
        # _flush_out() at the end of the tick and after each batch of received packets.
        self._obuf: list[list[bytearray]] = [[bytearray() for _ in range(n)], [bytearray() for _ in range(n)]]
        self._odirty: list[int] = []  # link * n + i of each non-empty buffer, in order
        self._ocount = [[0] * n, [0] * n]  # packets in each buffer
        # Accepted setpoints since the last tick, applied to the fleet's arrays in one step
        # (_apply_setpoints) before anything else reads them: i -> the (padded) payload.
        self._sp_pending: dict[int, bytes] = {}
        self._wall0 = 0.0
        self._handlers: dict[int, Callable] = {
            84: self._on_setpoint, 76: self._on_command_long, 75: self._on_command_int, 11: self._on_set_mode,
            21: self._on_param_list, 20: self._on_param_read, 23: self._on_param_set, 66: self._on_data_stream,
            111: self._on_timesync,
        }

    # ------------------------------------------------------------------ sockets
    def open(self) -> None:
        cfg = self.cfg
        bind_host = "127.0.0.1" if cfg.host.startswith("127.") or cfg.host == "localhost" else "0.0.0.0"
        # epoll straight, not selectors: one wake-up can report hundreds of sockets and the
        # selectors wrapper costs a few microseconds per ready socket.
        self.sel = select.epoll()
        self._fds: dict[int, tuple[socket.socket, tuple[int, int]]] = {}
        gcs_ok = set()
        if cfg.gcs_port:
            seen = set()
            for i, s in enumerate(self.sysids):
                if s not in seen:
                    seen.add(s)
                    gcs_ok.add(i)
            if len(gcs_ok) < self.n:
                log.warning("%d vehicles but only %d distinct system ids: vehicles past index %d get no GCS link",
                            self.n, len(gcs_ok), max(gcs_ok))
            self.gcs_dest = (cfg.host, cfg.gcs_port)
        try:
            for i in range(self.n):
                s = self._udp(bind_host)
                self.api_sock.append(s)
                self.api_dest.append((cfg.host, cfg.port_base + i))
                self._fds[s.fileno()] = (s, (i, 0))
                g = None
                if i in gcs_ok:
                    g = self._udp(bind_host)
                    self._fds[g.fileno()] = (g, (i, 1))
                self.gcs_sock.append(g)
                if cfg.signing_key:
                    self.signers[0][i] = Signer(cfg.signing_key, 0)
                    self.signers[1][i] = Signer(cfg.signing_key, 1)
        except OSError:
            self.close()
            raise
        for fd in self._fds:
            self.sel.register(fd, select.EPOLLIN)
        self._plain = not (cfg.gcs_port or cfg.signing_key or cfg.tlog or cfg.loss_up or cfg.latency_s or cfg.jitter_s)
        self._fast_rx = not (cfg.signing_key or cfg.tlog or cfg.loss_down or cfg.latency_s or cfg.jitter_s)

    def _udp(self, host: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socks.append(s)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
        s.bind((host, 0))
        s.setblocking(False)
        return s

    def local_ports(self) -> list[int]:
        return [s.getsockname()[1] for s in self.api_sock]

    def close(self) -> None:
        if self.sel is not None:
            self.sel.close()
            self.sel = None
        for s in self.socks:
            s.close()
        self.socks.clear()
        if self.tlog:
            self.tlog.close()
            self.tlog = None

    def stop(self) -> None:
        """Ask run() to return (safe from a signal handler or another thread)."""
        self._stop = True

    # ------------------------------------------------------------------ loop
    def rtf(self) -> float:
        wall = time.monotonic() - self._wall0 if self._wall0 else 0.0
        return self.sim_now / (wall * self.cfg.speed_up) if wall > 0 else 1.0

    def run(self, duration_s: float | None = None, on_tick: Callable[["Simulator"], None] | None = None) -> None:
        """Serve until stop() (or ``duration_s`` of wall time); ``on_tick`` runs after each tick."""
        assert self.sel is not None, "open() first"
        period = 1.0 / self.cfg.tick_hz
        max_dt = 3.0 * period * self.cfg.speed_up
        wall0 = self._wall0 = time.monotonic()
        last = wall0
        next_tick = wall0
        sel = self.sel
        while not self._stop:
            now = time.monotonic()
            if duration_s is not None and now - wall0 >= duration_s:
                break
            timeout = next_tick - now
            if self._delayed:
                timeout = min(timeout, self._delayed[0][0] - now)
            events = sel.poll(max(timeout, 0.0))
            if events:
                self._on_events(events)
            if self._delayed:
                self._flush_delayed(time.monotonic())
            if self._odirty:
                self._flush_out()  # replies to what came in
            now = time.monotonic()
            if now >= next_tick:
                dt = min((now - last) * self.cfg.speed_up, max_dt)
                last = now
                self._apply_setpoints()  # at the sim time they arrived
                self.sim_now += dt
                self._tick(dt)
                self.stats["ticks"] += 1
                next_tick += period
                if next_tick < now:  # overloaded: do not try to catch up in a burst
                    self.stats["late_ticks"] += 1
                    next_tick = now + period
                if on_tick is not None:
                    on_tick(self)

    def _tick(self, dt: float) -> None:
        now = self.sim_now
        self._apply_setpoints()
        self._run_faults(now)
        events = self.fleet.step(now, dt)
        for kind, idx in events.items():
            self.next_due[idx, S_HB] = now  # mode or arming changed: heartbeat at once
            if kind in ("offboard_lost", "auto_disarm", "guided_timeout"):
                text = {"offboard_lost": "Failsafe: offboard signal lost, switching to Hold",
                        "auto_disarm": "Disarmed by auto disarm",
                        "guided_timeout": "Guided: velocity command timed out, stopping"}[kind]
                for i in idx.tolist():
                    log.info("uav %d: %s", self.cfg.uav_ids[i], text)
                    self._statustext(i, 4, text)
        self._send_due(now)
        self._flush_out()

    # ------------------------------------------------------------------ faults
    def _run_faults(self, now: float) -> None:
        while self._fault_next < len(self._faults) and self._faults[self._fault_next].at_s <= now:
            f = self._faults[self._fault_next]
            self._fault_next += 1
            idx = self._fault_index(f.ids)
            log.info("fault %s on %s for %.1f s", f.kind, f.ids or "every vehicle", f.for_s)
            if f.kind == "silence":
                self.silent_until[idx] = np.maximum(self.silent_until[idx], now + f.for_s)
            elif f.kind == "gps_loss":
                self.gps_lost_until[idx] = np.maximum(self.gps_lost_until[idx], now + f.for_s)
            else:
                self.reboot(idx, f.for_s)
        silent = self.silent_until > now
        self.silent_l = silent.tolist()
        self.gps_ok_l = (self.gps_lost_until <= now).tolist()

    def _fault_index(self, ids: list[int]) -> np.ndarray:
        if not ids:
            return np.arange(self.n)
        pos = {u: k for k, u in enumerate(self.cfg.uav_ids)}
        return np.array([pos[u] for u in ids], dtype=np.int64)

    def reboot(self, idx: np.ndarray, down_s: float) -> None:
        """Reboot vehicles: silent for down_s, then on the ground where they were, disarmed, new boot.

        A vehicle that was flying comes down where it was (a reboot in flight is a crash);
        home and the local origin stay as they were. Parameters persist; message intervals
        set by clients are forgotten, as on a real autopilot.
        """
        self._apply_setpoints()
        f = self.fleet
        now = self.sim_now
        idx = np.asarray(idx, dtype=np.int64)
        self.silent_until[idx] = np.maximum(self.silent_until[idx], now + down_s)
        for i in idx.tolist():
            self.silent_l[i] = down_s > 0
        f.armed[idx] = False
        f.mode[idx] = Mode.IDLE
        f.mode_code[idx] = 0
        f.pos[idx, 2] = f.home[idx, 2]
        f.vel[idx] = 0.0
        f.acc[idx] = 0.0
        f.sp_kind[idx] = SP_NONE
        f.sp_time[idx] = -np.inf
        f.sp_yaw[idx] = np.nan
        f.sp_yaw_rate[idx] = np.nan
        f.hold_pos[idx] = f.pos[idx]
        f.prime()
        self.boot_time[idx] = now + down_s
        self.interval[idx] = self.default_interval
        self.next_due[idx] = now + down_s
        for i in idx.tolist():
            self.seq[0][i] = 0
            self.seq[1][i] = 0

    # ------------------------------------------------------------------ sending
    # Everything a vehicle sends on a link within one loop iteration (a tick's telemetry, the
    # replies to a batch of received packets) goes out as one datagram of whole MAVLink
    # packets, as PX4 does over UDP. _queue() adds a framed packet; _flush_out() sends.
    def _emit(self, i: int, mt, payload: bytes, link: int = -1) -> None:
        """Send one message from vehicle i on its links (or one link), through the link faults."""
        if self.silent_l[i]:
            return
        if self._plain and link <= 0:  # the hot path: API link only, no faults, no signing, no log
            seqs = self.seq[0]
            s = seqs[i]
            seqs[i] = (s + 1) & 0xFF
            self._queue(0, i, frame(mt, payload, s, self.sysids[i], 1))
            return
        sysid = self.sysids[i]
        cfg = self.cfg
        for ln in ((0, 1) if link < 0 else (link,)):
            sock = self.api_sock[i] if ln == 0 else self.gcs_sock[i]
            if sock is None:
                continue
            seqs = self.seq[ln]
            pkt = frame(mt, payload, seqs[i], sysid, 1, self.signers[ln][i])
            seqs[i] = (seqs[i] + 1) & 0xFF
            if self.tlog:
                self.tlog.write(pkt)
            if cfg.loss_up and self.rng.random() < cfg.loss_up:
                self.stats["tx_dropped"] += 1
                continue
            self._queue(ln, i, pkt)

    def _emit_many(self, mt, ii: list[int], payloads) -> None:
        """One message of type mt from each vehicle ii[k] with payload payloads[k], on every link."""
        if not self._plain:
            emit = self._emit
            for i, pl in zip(ii, payloads):
                emit(i, mt, pl)
            return
        hdr = _HDR.pack
        plen, lo, hi, extra = mt.layout.size, mt.id & 0xFFFF, mt.id >> 16, mt.extra_byte
        limit = MAX_DATAGRAM - 12 - plen
        silent, seqs, sysids = self.silent_l, self.seq[0], self.sysids
        bufs, counts, dirty = self._obuf[0], self._ocount[0], self._odirty
        crc, crc_bytes = _crc16, _CRC_BYTES
        for i, pl in zip(ii, payloads):
            if silent[i]:
                continue
            s = seqs[i]
            seqs[i] = (s + 1) & 0xFF
            body = hdr(plen, 0, 0, s, sysids[i], 1, lo, hi) + pl
            buf = bufs[i]
            if not buf:
                dirty.append(i)
            elif len(buf) > limit:
                self._send_buf(0, i)
            buf += b"\xfd"
            buf += body
            buf += crc_bytes[crc(extra, crc(body))]
            counts[i] += 1

    def _queue(self, link: int, i: int, pkt: bytes) -> None:
        buf = self._obuf[link][i]
        if not buf:
            self._odirty.append(link * self.n + i)
        elif len(buf) + len(pkt) > MAX_DATAGRAM:
            self._send_buf(link, i)  # still listed in _odirty, for what comes next
        buf += pkt
        self._ocount[link][i] += 1

    def _send_buf(self, link: int, i: int) -> None:
        buf = self._obuf[link][i]
        count = self._ocount[link][i]
        self._ocount[link][i] = 0
        data = bytes(buf)
        buf.clear()
        sock, dest = (self.api_sock[i], self.api_dest[i]) if link == 0 else (self.gcs_sock[i], self.gcs_dest)
        if self.cfg.latency_s or self.cfg.jitter_s:
            self._delay(("tx", sock, data, dest, count), sock)
        else:
            self._sendto(sock, data, dest, count)

    def _flush_out(self) -> None:
        """Send every datagram filled so far."""
        dirty = self._odirty
        if not dirty:
            return
        self._odirty = []
        if not self._plain:
            n = self.n
            for k in dirty:
                link, i = divmod(k, n)
                if self._obuf[link][i]:
                    self._send_buf(link, i)
            return
        bufs, counts, socks, dests = self._obuf[0], self._ocount[0], self.api_sock, self.api_dest
        sent = failed = 0
        for i in dirty:
            buf = bufs[i]
            if not buf:
                continue
            c = counts[i]
            counts[i] = 0
            try:
                socks[i].sendto(buf, dests[i])
                sent += c
            except OSError:
                failed += c
            buf.clear()
        self.stats["tx"] += sent
        if failed:
            self.stats["send_errors"] += failed

    def _sendto(self, sock: socket.socket, pkt: bytes, dest, count: int = 1) -> None:
        try:
            sock.sendto(pkt, dest)
            self.stats["tx"] += count
        except OSError:
            self.stats["send_errors"] += count

    def _delay(self, item: tuple, key) -> None:
        cfg = self.cfg
        now = time.monotonic()
        due = now + cfg.latency_s + (self.rng.uniform(0, cfg.jitter_s) if cfg.jitter_s else 0.0)
        due = max(due, self._last_due.get(key, 0.0))  # jitter never reorders a link
        self._last_due[key] = due
        self._delay_seq += 1
        heapq.heappush(self._delayed, (due, self._delay_seq, item))

    def _flush_delayed(self, now: float) -> None:
        q = self._delayed
        while q and q[0][0] <= now:
            _, _, item = heapq.heappop(q)
            if item[0] == "tx":
                self._sendto(item[1], item[2], item[3], item[4])
            else:
                _, i, link, data = item
                if not self.silent_l[i]:
                    self._on_datagram(i, link, data)

    def _send_due(self, now: float) -> None:
        due_any = self.next_due <= now
        if not due_any.any():
            return
        cols = np.flatnonzero(due_any.any(axis=0))
        for s in cols.tolist():
            idx = np.flatnonzero(due_any[:, s])
            iv = self.interval[idx, s]
            nxt = self.next_due[idx, s] + iv
            self.next_due[idx, s] = np.where(nxt < now, now + iv, nxt)
            self._send_stream(s, idx, now)

    def _send_stream(self, s: int, idx: np.ndarray, now: float) -> None:
        f = self.fleet
        boot_ms = np.minimum(np.maximum(((now - self.boot_time[idx]) * 1000.0).astype(np.int64), 0), 2**32 - 1)
        if s in (S_GPI, S_LPN):
            ok = ~(self.gps_lost_until[idx] > now)  # no position without GPS
            if not ok.all():
                idx, boot_ms = idx[ok], boot_ms[ok]
                if idx.size == 0:
                    return
        boot_ms = boot_ms.tolist()
        ii = idx.tolist()
        if s == S_GPI:
            p, v = f.pos[idx], f.vel[idx]
            geo = self.geo.geodetic(idx, p)
            lat = np.round(geo[:, 0] * 1e7).astype(np.int64).tolist()
            lon = np.round(geo[:, 1] * 1e7).astype(np.int64).tolist()
            alt = np.round(geo[:, 2] * 1000).astype(np.int64).tolist()
            rel = np.round((f.home[idx, 2] - p[:, 2]) * 1000).astype(np.int64).tolist()
            vcm = np.minimum(np.maximum(np.round(v * 100), -32768), 32767).astype(np.int64).T.tolist()
            hdg = (np.round(np.degrees(f.yaw[idx]) * 100).astype(np.int64) % 36000).tolist()
            mt = MT[33]
            self._emit_many(mt, ii, map(mt.layout.pack, boot_ms, lat, lon, alt, rel, vcm[0], vcm[1], vcm[2], hdg))
        elif s == S_LPN:
            rel = (f.pos[idx] - f.home[idx]).T.tolist()
            v = f.vel[idx].T.tolist()
            mt = MT[32]
            self._emit_many(mt, ii, map(mt.layout.pack, boot_ms, rel[0], rel[1], rel[2], v[0], v[1], v[2]))
        elif s == S_ATT:
            a = f.acc[idx]
            yaw_a = f.yaw[idx]
            c, sn = np.cos(yaw_a), np.sin(yaw_a)
            fwd = c * a[:, 0] + sn * a[:, 1]
            right = -sn * a[:, 0] + c * a[:, 1]
            roll = np.arctan2(right, 9.80665).tolist()  # tilt that makes the horizontal acceleration
            pitch = (-np.arctan2(fwd, 9.80665)).tolist()
            yaw = yaw_a.tolist()
            yr = f.sp_yaw_rate[idx]
            rate = np.where(np.isfinite(yr) & (f.mode[idx] == _EXTERNAL), yr, 0.0).tolist()
            zeros = [0.0] * len(ii)
            mt = MT[30]
            self._emit_many(mt, ii, map(mt.layout.pack, boot_ms, roll, pitch, yaw, zeros, zeros, rate))
        elif s == S_HB:
            self._heartbeats(ii, idx)
        elif s == S_SYS:
            self._emit_many(MT[1], ii, [self._sys_status_payload(self.gps_ok_l[i]) for i in ii])
        elif s == S_EXT:
            ls = f.landed_state()[idx].tolist()
            mt = MT[245]
            self._emit_many(mt, ii, [_EXT_PAYLOAD[x] for x in ls])
        elif s == S_GPS:
            p, v = f.pos[idx], f.vel[idx]
            geo = self.geo.geodetic(idx, p)
            lat = np.round(geo[:, 0] * 1e7).astype(np.int64).tolist()
            lon = np.round(geo[:, 1] * 1e7).astype(np.int64).tolist()
            alt = np.round(geo[:, 2] * 1000).astype(np.int64).tolist()
            gs = np.round(np.hypot(v[:, 0], v[:, 1]) * 100).astype(np.int64).tolist()
            cog = (np.round(np.degrees(np.arctan2(v[:, 1], v[:, 0])) * 100).astype(np.int64) % 36000).tolist()
            usec = (np.maximum(now - self.boot_time[idx], 0) * 1e6).astype(np.int64).tolist()
            mt = MT[24]
            pls = []
            for k, i in enumerate(ii):
                if self.gps_ok_l[i]:
                    pl = mt.pack_kw(time_usec=usec[k], lat=lat[k], lon=lon[k], alt=alt[k], eph=80, epv=120, vel=gs[k],
                                    cog=cog[k], fix_type=3, satellites_visible=12)
                else:
                    pl = mt.pack_kw(time_usec=usec[k], eph=65535, epv=65535, vel=65535, cog=65535, fix_type=1)
                pls.append(pl)
            self._emit_many(mt, ii, pls)
        elif s == S_HOME:
            self._emit_many(MT[242], ii, [self._home_pl(i) for i in ii])

    def _heartbeats(self, ii: list[int], idx: np.ndarray) -> None:
        """HEARTBEAT of vehicles ii (= idx); the payload is cached by everything it depends on."""
        f = self.fleet
        cache = self._hb_payload
        keys = zip([self.flavour_l[i] for i in ii], f.mode[idx].tolist(), f.mode_code[idx].tolist(),
                   f.in_air()[idx].tolist(), f.armed[idx].tolist(), [self.gps_ok_l[i] for i in ii])
        pls = []
        for key in keys:
            pl = cache.get(key)
            if pl is None:
                fl, mode, code, in_air, armed, gps_ok = key
                base, custom = ap.heartbeat_mode(fl, mode, code, in_air)
                if armed:
                    base |= ap.MAV_MODE_FLAG_SAFETY_ARMED
                status = 4 if armed else 3  # MAV_STATE_ACTIVE / STANDBY
                if not gps_ok and armed:
                    status = 5  # CRITICAL
                autopilot = ap.FLAVOURS["px4" if fl == 0 else "ardupilot"].autopilot
                pl = cache[key] = MT[0].layout.pack(custom, 2, autopilot, base, status, 3)
            pls.append(pl)
        self._emit_many(MT[0], ii, pls)

    def _heartbeat(self, i: int) -> None:
        self._heartbeats([i], np.array([i]))

    def _sys_status_payload(self, ok: bool) -> bytes:
        # Health bits of sensors that are not present are set too (nothing is failing there), so
        # that a GCS does not read a missing geofence as a breach.
        pl = self._sys_payload.get(ok)
        if pl is None:
            health = HEALTH_ALL if ok else HEALTH_ALL & ~SENSOR_GPS & ~SENSOR_PREARM
            pl = self._sys_payload[ok] = MT[1].pack_kw(
                onboard_control_sensors_present=SENSORS, onboard_control_sensors_enabled=SENSORS,
                onboard_control_sensors_health=health, load=200, voltage_battery=16200, current_battery=-1,
                battery_remaining=100)
        return pl

    def _sys_status(self, i: int) -> None:
        self._emit(i, MT[1], self._sys_status_payload(self.gps_ok_l[i]))

    def _home_pl(self, i: int) -> bytes:
        pl = self._home_payload.get(i)
        if pl is None:  # home never moves: pack it once (time_usec 0: unknown)
            g = self.home_geo[i]
            pl = self._home_payload[i] = MT[242].pack_kw(
                latitude=int(round(g[0] * 1e7)), longitude=int(round(g[1] * 1e7)), altitude=int(round(g[2] * 1000)),
                x=0.0, y=0.0, z=0.0, q=[1.0, 0.0, 0.0, 0.0])
        return pl

    def _home(self, i: int, link: int) -> None:
        self._emit(i, MT[242], self._home_pl(i), link)

    def _autopilot_version(self, i: int, link: int) -> None:
        fl = self.flavour_l[i]
        self._emit(i, MT[148], MT[148].pack_kw(capabilities=CAPABILITIES, uid=0x5157_0000_0000 + i,
                                               flight_sw_version=SW_VERSION[fl], vendor_id=0x1209, product_id=0x5741,
                                               uid2=list((i + 1).to_bytes(18, "little"))), link)

    def _statustext(self, i: int, severity: int, text: str) -> None:
        self._emit(i, MT[253], MT[253].pack_kw(severity=severity, text=text.encode()[:50]))

    def _ack(self, i: int, link: int, command: int, result: int, pkt) -> None:
        self._emit(i, MT[77], MT[77].pack_kw(command=command, result=int(result), target_system=pkt.sysid,
                                             target_component=pkt.compid), link)

    def _param_value(self, i: int, link: int, name: str, index: int) -> None:
        values = self.param_values[i]
        self._emit(i, MT[22], MT[22].pack_kw(param_id=name.encode(), param_value=values[name], param_type=9,
                                             param_count=len(values), param_index=index), link)

    # ------------------------------------------------------------------ receiving
    def _on_events(self, events: list[tuple[int, int]]) -> None:
        """Read the sockets epoll reported ready, one datagram each.

        epoll is level-triggered, so the next poll reports a socket again while more are
        queued: bounded (one busy socket cannot starve the tick), and no failing recv is spent
        on finding a queue empty.
        """
        fds, silent, stats = self._fds, self.silent_l, self.stats
        fast = self._fast_rx
        setpoint, crc = self._setpoint, _crc16
        for fd, _ in events:
            sock, (i, link) = fds[fd]
            try:
                buf = sock.recv(2048)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # ICMP port unreachable reported on the socket, and the like
                stats["send_errors"] += 1
                continue
            if silent[i]:
                stats["rx_dropped"] += 1
                continue
            if fast:
                # The common case, a datagram holding one unsigned SET_POSITION_TARGET_LOCAL_NED,
                # without building a Packet (parse() takes every other case, with the same checks).
                n = len(buf)
                if (n >= 12 and buf[0] == 0xFD and buf[7] == 84 and n == buf[1] + 12 and not buf[2] and not buf[8]
                        and not buf[9] and crc(_SPT_EXTRA, crc(buf[1:n - 2])) == buf[n - 2] | (buf[n - 1] << 8)):
                    stats["rx"] += 1
                    setpoint(i, buf[10:n - 2])
                else:
                    self._on_datagram(i, link, buf)
                continue
            cfg = self.cfg
            if cfg.loss_down and self.rng.random() < cfg.loss_down:
                stats["rx_dropped"] += 1
                continue
            if cfg.latency_s or cfg.jitter_s:
                self._delay(("rx", i, link, buf), (i, link))
                continue
            self._on_datagram(i, link, buf)

    def _on_datagram(self, i: int, link: int, buf: bytes) -> None:
        key = self.cfg.signing_key
        for pkt in parse(buf):
            self.stats["rx"] += 1
            if self.tlog:
                self.tlog.write(pkt.raw)
            if key is not None:
                if pkt.signed:
                    ok, link_id, ts = verify_signature(pkt, key)
                    stream = (link, pkt.sysid, pkt.compid, link_id)
                    if not ok or ts <= self._sig_streams.get((i,) + stream, -1):
                        self.stats["bad_signature"] += 1
                        continue
                    self._sig_streams[(i,) + stream] = ts
                elif pkt.msgid in SIGNED_ONLY:
                    self.stats["unsigned_rejected"] += 1
                    continue
            if pkt.msgid == 84:
                self._setpoint(i, pkt.payload)
                continue
            h = self._handlers.get(pkt.msgid)
            if h is not None:
                if self._sp_pending:
                    self._apply_setpoints()  # a command sees every setpoint that came before it
                h(i, link, pkt)

    def _for_me(self, i: int, target_system: int, target_component: int | None = None) -> bool:
        if target_system != 0 and target_system != self.sysids[i]:
            self.stats["ignored_other_sysid"] += 1
            return False
        return target_component is None or target_component in (0, 1)

    def _on_setpoint(self, i: int, link: int, pkt) -> None:
        self._setpoint(i, pkt.payload)

    def _setpoint(self, i: int, payload: bytes) -> None:
        """Check one SET_POSITION_TARGET_LOCAL_NED; an accepted one waits in _sp_pending for the tick."""
        size = len(payload)
        if size != _SPT_SIZE:  # zero-trimmed (MAVLink 2): the missing bytes are zeros
            payload = payload[:_SPT_SIZE] if size > _SPT_SIZE else payload + bytes(_SPT_SIZE - size)
        (_, x, y, z, vx, vy, vz, _afx, _afy, _afz, yaw, yaw_rate, mask, tsys, tcomp, frame_) = _SPT_UNPACK(payload)
        if tsys != 0 and tsys != self.sysids[i]:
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
            if self.sim_now - self._last_reject_text[i] >= 1.0:
                self._last_reject_text[i] = self.sim_now
                self._statustext(i, 4, f"setpoint rejected: frame {frame_} type_mask 0x{mask:04X}")
            return
        if self.flavour_l[i] == 1:
            f = self.fleet
            if f.mode[i] == Mode.TAKEOFF:
                f.mode[i] = Mode.EXTERNAL  # a GUIDED target ends the GUIDED takeoff, as on ArduPilot
            elif f.mode[i] != Mode.EXTERNAL:
                return  # ArduPilot ignores targets outside GUIDED
        self.stats["setpoints"] += 1
        pend = self._sp_pending
        if i in pend:  # a second one before the tick: the first goes in first, as one by one
            self._apply_setpoints()
            pend = self._sp_pending
        pend[i] = payload

    def _apply_setpoints(self) -> None:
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
        f.sp_yaw_rate[idx] = np.where(((mask & MASK_YAW_RATE_IGNORE) == 0) & np.isfinite(rate), rate, np.nan)
        f.sp_time[idx] = self.sim_now

    def _on_command_long(self, i: int, link: int, pkt) -> None:
        p1, p2, p3, p4, p5, p6, p7, cmd, tsys, tcomp, _conf = MT_CMD_LONG.unpack(pkt.payload)
        if self._for_me(i, tsys, tcomp):
            self._command(i, link, pkt, cmd, (p1, p2, p3, p4, p5, p6, p7))

    def _on_command_int(self, i: int, link: int, pkt) -> None:
        p1, p2, p3, p4, x, y, z, cmd, tsys, tcomp = MT_CMD_INT.unpack(pkt.payload)[:10]
        if self._for_me(i, tsys, tcomp):
            self._command(i, link, pkt, cmd, (p1, p2, p3, p4, float(x), float(y), z))

    def _on_set_mode(self, i: int, link: int, pkt) -> None:
        custom, tsys, base = msg_type(11).unpack(pkt.payload)
        if not self._for_me(i, tsys):
            return
        if self.flavour_l[i] == 0:
            p2, p3 = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        else:
            p2, p3 = custom, 0
        result = self._set_mode(i, float(base | 1), float(p2), float(p3))
        self._ack(i, link, 11, result, pkt)
        if result == MAV_RESULT.ACCEPTED:
            self.next_due[i, S_HB] = self.sim_now

    def _refuse(self, i: int) -> int:
        return ap.FLAVOURS[self.cfg.flavours[i]].refuse_result

    def _command(self, i: int, link: int, pkt, cmd: int, p: tuple) -> None:
        self.stats["commands"] += 1
        f = self.fleet
        now = self.sim_now
        px4 = self.flavour_l[i] == 0
        armed = bool(f.armed[i])
        in_air = f.in_air_one(i)
        gps_ok = self.gps_ok_l[i]
        result = MAV_RESULT.UNSUPPORTED
        after: Callable[[], None] | None = None
        if cmd == 400:  # COMPONENT_ARM_DISARM
            if p[0] >= 0.5:
                if armed:
                    result = MAV_RESULT.ACCEPTED
                elif not gps_ok or (not px4 and f.mode[i] in (Mode.LAND, Mode.RTL)):
                    result = self._refuse(i) if not px4 else MAV_RESULT.DENIED
                else:
                    f.arm(i, True, now)
                    result = MAV_RESULT.ACCEPTED
            else:
                if in_air and int(p[1]) != 21196:
                    result = MAV_RESULT.DENIED if px4 else MAV_RESULT.FAILED
                else:
                    f.arm(i, False, now)
                    if px4 and f.mode[i] in (Mode.LAND, Mode.TAKEOFF, Mode.RTL):
                        f.set_mode(i, Mode.IDLE, now)
                    result = MAV_RESULT.ACCEPTED
        elif cmd == 22:  # NAV_TAKEOFF
            alt = p[6]
            if not armed or not gps_ok:
                result = self._refuse(i)
            elif px4:
                rel = alt - self.home_geo[i, 2] if math.isfinite(alt) else f.params["takeoff_alt"][i]
                if rel <= 0:
                    result = MAV_RESULT.DENIED
                else:
                    f.takeoff(i, rel, now)
                    result = MAV_RESULT.ACCEPTED
            else:
                rel = alt if math.isfinite(alt) and alt > 0 else f.params["takeoff_alt"][i]
                if f.mode[i] != Mode.EXTERNAL or in_air or rel <= 0:
                    result = MAV_RESULT.FAILED  # ArduPilot: takeoff only in GUIDED, from the ground
                else:
                    f.takeoff(i, rel, now)
                    result = MAV_RESULT.ACCEPTED
        elif cmd == 21:  # NAV_LAND
            if armed:
                self._clear_setpoint_if_ap(i)
                f.set_mode(i, Mode.LAND, now, ap.AP_LAND)
                result = MAV_RESULT.ACCEPTED
            else:
                result = self._refuse(i)
        elif cmd == 20:  # NAV_RETURN_TO_LAUNCH
            if armed and in_air and gps_ok:
                self._clear_setpoint_if_ap(i)
                f.set_mode(i, Mode.RTL, now, ap.AP_RTL)
                result = MAV_RESULT.ACCEPTED
            else:
                result = self._refuse(i)
        elif cmd == 176:  # DO_SET_MODE
            result = self._set_mode(i, p[0], p[1], p[2])
        elif cmd == 512:  # REQUEST_MESSAGE
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            if mid in (148, 242) or mid in STREAM_OF_MSG:
                result = MAV_RESULT.ACCEPTED
                after = lambda: self._send_one(i, mid, link)  # noqa: E731
            else:
                result = MAV_RESULT.UNSUPPORTED
        elif cmd == 520:  # REQUEST_AUTOPILOT_CAPABILITIES
            result = MAV_RESULT.ACCEPTED
            after = lambda: self._autopilot_version(i, link)  # noqa: E731
        elif cmd == 511:  # SET_MESSAGE_INTERVAL
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            s = STREAM_OF_MSG.get(mid)
            if s is None:
                result = MAV_RESULT.DENIED if px4 else MAV_RESULT.FAILED
            else:
                us = p[1]
                if us == -1:
                    iv = math.inf
                elif us == 0 or not math.isfinite(us):
                    iv = self.default_interval[s]
                elif us > 0:
                    iv = max(us / 1e6, 1.0 / self.cfg.tick_hz)
                else:
                    iv = None
                if iv is None:
                    result = MAV_RESULT.DENIED
                else:
                    self.interval[i, s] = iv
                    self.next_due[i, s] = now if math.isfinite(iv) else math.inf
                    result = MAV_RESULT.ACCEPTED
        elif cmd == 510:  # GET_MESSAGE_INTERVAL
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            s = STREAM_OF_MSG.get(mid)
            iv = self.interval[i, s] if s is not None else None
            us = 0 if iv is None else (-1 if not math.isfinite(iv) else int(iv * 1e6))
            result = MAV_RESULT.ACCEPTED
            after = lambda: self._emit(i, MT[244], MT[244].pack_kw(message_id=mid, interval_us=us), link)  # noqa: E731
        elif cmd == 246:  # PREFLIGHT_REBOOT_SHUTDOWN
            if int(p[0]) == 1:
                if armed:
                    result = MAV_RESULT.DENIED if px4 else MAV_RESULT.FAILED
                else:
                    result = MAV_RESULT.ACCEPTED
                    after = lambda: self.reboot(np.array([i]), 1.0)  # noqa: E731
            else:
                result = MAV_RESULT.UNSUPPORTED
        elif cmd == 178:  # DO_CHANGE_SPEED: p2 speed (m/s), -1 no change
            if math.isfinite(p[1]) and p[1] > 0:
                f.params["speed_max"][i] = p[1]
                result = MAV_RESULT.ACCEPTED
            else:
                result = MAV_RESULT.ACCEPTED if p[1] == -1 else MAV_RESULT.DENIED
        self._ack(i, link, cmd, result, pkt)
        if result == MAV_RESULT.ACCEPTED and cmd in (400, 22, 21, 20, 176):
            self.next_due[i, S_HB] = now  # show the new mode or arming state at the next tick
        if after is not None:
            after()

    def _clear_setpoint_if_ap(self, i: int) -> None:
        if self.flavour_l[i] == 1:
            self.fleet.sp_kind[i] = SP_NONE

    def _set_mode(self, i: int, p1: float, p2: float, p3: float) -> int:
        f = self.fleet
        now = self.sim_now
        px4 = self.flavour_l[i] == 0
        decoded = ap.decode_set_mode(self.flavour_l[i], p1, p2, p3)
        if decoded is None:
            return MAV_RESULT.DENIED
        what, code = decoded
        gps_ok = self.gps_ok_l[i]
        armed = bool(f.armed[i])
        if what == "unsupported":
            return MAV_RESULT.UNSUPPORTED
        if what == "mission":
            return MAV_RESULT.DENIED  # no mission uploaded
        if what == "external":
            if not gps_ok:
                return MAV_RESULT.DENIED if px4 else MAV_RESULT.FAILED
            if px4:
                # PX4 engages OFFBOARD only while the setpoint stream is alive.
                if f.sp_kind[i] == SP_NONE or now - f.sp_time[i] > f.params["setpoint_timeout"][i]:
                    return MAV_RESULT.DENIED
            elif f.mode[i] != Mode.EXTERNAL:
                f.sp_kind[i] = SP_NONE  # ArduPilot: entering GUIDED holds until a target comes
            if f.mode[i] != Mode.EXTERNAL:
                f.set_mode(i, Mode.EXTERNAL, now, code)
            return MAV_RESULT.ACCEPTED
        if what == "takeoff":
            if not armed or not gps_ok:
                return MAV_RESULT.DENIED
            f.takeoff(i, f.params["takeoff_alt"][i], now)
            return MAV_RESULT.ACCEPTED
        if what in ("hold", "rtl") and not gps_ok:
            return MAV_RESULT.DENIED if px4 else MAV_RESULT.FAILED
        mode = {"hold": Mode.HOLD, "land": Mode.LAND, "rtl": Mode.RTL, "idle": Mode.IDLE}[what]
        if what == "hold" and not f.in_air_one(i) and not armed:
            mode = Mode.IDLE if px4 else Mode.HOLD
        self._clear_setpoint_if_ap(i)
        f.set_mode(i, mode, now, code)
        return MAV_RESULT.ACCEPTED

    def _send_one(self, i: int, mid: int, link: int) -> None:
        if mid == 148:
            self._autopilot_version(i, link)
        elif mid == 242:
            self._home(i, link)
        else:
            self._send_stream(STREAM_OF_MSG[mid], np.array([i]), self.sim_now)

    # ------------------------------------------------------------------ parameters
    def _param_names(self, i: int) -> list[str]:
        return list(self.param_values[i])

    def _on_param_list(self, i: int, link: int, pkt) -> None:
        tsys, tcomp = msg_type(21).unpack(pkt.payload)
        if self._for_me(i, tsys, tcomp):
            for k, name in enumerate(self._param_names(i)):
                self._param_value(i, link, name, k)

    def _on_param_read(self, i: int, link: int, pkt) -> None:
        index, tsys, tcomp, pid = msg_type(20).unpack(pkt.payload)
        if not self._for_me(i, tsys, tcomp):
            return
        names = self._param_names(i)
        if index >= 0:
            if index < len(names):
                self._param_value(i, link, names[index], index)
            return
        name = pid.split(b"\0", 1)[0].decode(errors="replace")
        if name in self.param_values[i]:
            self._param_value(i, link, name, names.index(name))
        # an unknown name gets no answer, as on PX4 and ArduPilot

    def _on_param_set(self, i: int, link: int, pkt) -> None:
        value, tsys, tcomp, pid, _ptype = msg_type(23).unpack(pkt.payload)
        if not self._for_me(i, tsys, tcomp):
            return
        name = pid.split(b"\0", 1)[0].decode(errors="replace")
        fl = ap.FLAVOURS[self.cfg.flavours[i]]
        prm = fl.param(name)
        if prm is None or not math.isfinite(value):
            return
        if prm.key and (value * prm.to_si < 0 or (prm.key in ("speed_max", "accel_max", "climb_rate", "land_speed",
                                                              "setpoint_timeout") and value <= 0)):
            # out of range: the autopilot keeps the old value and reports it
            self._param_value(i, link, name, self._param_names(i).index(name))
            return
        self.param_values[i][name] = float(value)
        if prm.key:
            self.fleet.params[prm.key][i] = value * prm.to_si
        self._param_value(i, link, name, self._param_names(i).index(name))

    def _on_data_stream(self, i: int, link: int, pkt) -> None:
        rate, tsys, tcomp, stream_id, start = msg_type(66).unpack(pkt.payload)
        if self.flavour_l[i] != 1 or not self._for_me(i, tsys, tcomp):
            return  # PX4 ignores REQUEST_DATA_STREAM
        cols = AP_STREAM_GROUPS.get(stream_id, ())
        for s in cols:
            if start and rate > 0:
                self.interval[i, s] = 1.0 / rate
                self.next_due[i, s] = self.sim_now
            else:
                self.interval[i, s] = math.inf
                self.next_due[i, s] = math.inf

    def _on_timesync(self, i: int, link: int, pkt) -> None:
        tc1, ts1 = msg_type(111).unpack(pkt.payload)[:2]
        if tc1 == 0:
            now_ns = int((self.sim_now - self.boot_time[i]) * 1e9)
            self._emit(i, MT[111], MT[111].pack_kw(tc1=now_ns, ts1=ts1, target_system=pkt.sysid,
                                                   target_component=pkt.compid), link)

    # ------------------------------------------------------------------ status for people
    def status_lines(self) -> list[str]:
        """One line per vehicle: id, sysid, flavour, its port and its destination, home."""
        lines = []
        ports = self.local_ports()
        for i in range(self.n):
            g = self.home_geo[i]
            gcs = f" gcs {self.gcs_sock[i].getsockname()[1]}->{self.cfg.gcs_port}" if self.gcs_sock[i] else ""
            lines.append(f"uav {self.cfg.uav_ids[i]:>4} sysid {self.sysids[i]:>3} {self.cfg.flavours[i]:<9} "
                         f"udp {ports[i]}->{self.api_dest[i][0]}:{self.api_dest[i][1]}{gcs} "
                         f"home {g[0]:.7f},{g[1]:.7f},{g[2]:.1f}")
        return lines

    def summary(self) -> str:
        f = self.fleet
        ext = int(np.count_nonzero(f.mode == Mode.EXTERNAL))
        return (f"t={self.sim_now:7.1f}s rtf={self.rtf():.3f} armed {int(f.armed.sum())}/{self.n} "
                f"in-air {int(f.in_air().sum())} ext {ext} rx {self.stats['rx']} tx {self.stats['tx']} "
                f"setpoints {self.stats['setpoints']} rejected {self.stats['rejected_setpoints']} "
                f"late-ticks {self.stats['late_ticks']}")


def print_flush(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
