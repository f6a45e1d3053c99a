"""Writers of real track files for the tests: .tlog (pymavlink's encoder), DataFlash .bin
and PX4 ULog (both written from their documented binary layouts; pyulog has no writer of
a new log), plus a known truth to compare against.

DataFlash: every message is 0xA3 0x95, a type byte and the packed fields; FMT (type
128: Type B, Length B, Name 4s, Format 16s, Columns 64s) defines each other type.
ULog (docs.px4.io, "ULog File Format"): a 16-byte header ('ULog' 0x01 0x12 0x35,
version, start timestamp in us), then messages of uint16 size + uint8 type: 'B' flag
bits, 'F' formats, 'A' subscriptions, 'D' data.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from guidance.contracts.frames import GeoOrigin, swarm_to_geodetic

ORIGIN = GeoOrigin(47.397742, 8.545594, 488.0)  # the scenario schema's default origin


def circle_truth(t: np.ndarray, radius: float = 20.0, speed: float = 4.0, center=(5.0, -3.0)):
    """Position (K, 2) and velocity (K, 2) on a counter-clockwise circle, swarm frame."""
    w = speed / radius
    a = w * np.asarray(t, dtype=np.float64)
    pos = np.asarray(center) + radius * np.stack([np.cos(a), np.sin(a)], axis=-1)
    vel = radius * w * np.stack([-np.sin(a), np.cos(a)], axis=-1)
    return pos, vel


def geodetic(pos: np.ndarray, alt_up: float = 20.0, origin: GeoOrigin = ORIGIN) -> np.ndarray:
    """(K, 3) lat, lon, alt AMSL of swarm-frame positions (K, 2) flown alt_up above the origin."""
    return swarm_to_geodetic(pos[:, 0], pos[:, 1], np.full(pos.shape[0], -alt_up), origin).reshape(-1, 3)


def write_tlog(path: Path, samples: list[tuple[float, int, np.ndarray, np.ndarray]],
               heartbeat_every: int = 5, origin: GeoOrigin = ORIGIN) -> Path:
    """A .tlog of GLOBAL_POSITION_INT: samples are (unix time s, sysid, pos (2,), vel (2,))."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    links: dict[int, object] = {}
    with open(path, "wb") as f:
        for k, (t, sysid, pos, vel) in enumerate(samples):
            mav = links.get(sysid)
            if mav is None:
                mav = links[sysid] = mav2.MAVLink(None, srcSystem=sysid, srcComponent=1)
            lat, lon, alt = geodetic(np.asarray(pos, dtype=np.float64).reshape(1, 2), origin=origin)[0]
            stamp = struct.pack(">Q", int(round(t * 1e6)))
            if heartbeat_every and k % heartbeat_every == 0:
                hb = mav2.MAVLink_heartbeat_message(2, 12, 0x81, 0, 4, 3)
                f.write(stamp + hb.pack(mav))
            msg = mav2.MAVLink_global_position_int_message(
                int(t * 1000) & 0xFFFFFFFF, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                20000, int(round(vel[0] * 100)), int(round(vel[1] * 100)), 0, 0)
            f.write(stamp + msg.pack(mav))
    return path


def _df_fmt(type_id: int, name: str, fmt: str, columns: str, length: int) -> bytes:
    return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode())


def write_dataflash(path: Path, t: np.ndarray, pos: np.ndarray, kind: str = "POS", vel: np.ndarray | None = None,
                    fix: np.ndarray | None = None, origin: GeoOrigin = ORIGIN) -> Path:
    """A DataFlash .bin with POS (TimeUS, Lat, Lng, Alt, ...) or GPS messages at times t (s)."""
    geo = geodetic(pos, origin=origin)
    out = bytearray()
    if kind == "POS":
        body = struct.Struct("<Qiifff")
        out += _df_fmt(100, "POS", "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt", 3 + body.size)
        for k in range(t.size):
            lat, lon, alt = geo[k]
            out += b"\xa3\x95" + bytes([100]) + body.pack(int(t[k] * 1e6), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                          alt, 20.0, 20.0)
    else:
        # ArduPilot's GPS layout: TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U
        body = struct.Struct("<QBBIHBhiiiffffB")
        out += _df_fmt(101, "GPS", "QBBIHBcLLeffffB", "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
                       3 + body.size)
        for k in range(t.size):
            lat, lon, alt = geo[k]
            vn, ve = vel[k] if vel is not None else (0.0, 0.0)
            spd = math.hypot(vn, ve)
            crs = math.degrees(math.atan2(ve, vn)) % 360.0
            status = 3 if fix is None else int(fix[k])
            out += b"\xa3\x95" + bytes([101]) + body.pack(int(t[k] * 1e6), 0, status, int(t[k] * 1000) % 604800000, 2300,
                                                          12, 80, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                          int(round(alt * 100)), spd, crs, 0.0, 0.0, 1)
    path.write_bytes(bytes(out))
    return path


def _ulog_msg(kind: bytes, data: bytes) -> bytes:
    return struct.pack("<HB", len(data), kind[0]) + data


def write_ulog(path: Path, t: np.ndarray, pos: np.ndarray,
               vel: np.ndarray | None = None, origin: GeoOrigin = ORIGIN) -> Path:
    """A minimal PX4 ULog with one topic, vehicle_global_position (timestamp us, lat, lon, alt[, vel_n, vel_e])."""
    geo = geodetic(pos, origin=origin)
    fields = "uint64_t timestamp;double lat;double lon;float alt;"
    row = struct.Struct("<Qddf")
    if vel is not None:
        fields += "float vel_n;float vel_e;"
        row = struct.Struct("<Qddfff")
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", int(t[0] * 1e6)))
    out += _ulog_msg(b"B", bytes(8) + bytes(8) + struct.pack("<QQQ", 0, 0, 0))
    out += _ulog_msg(b"F", f"vehicle_global_position:{fields}".encode())
    key = b"char[3] sys_name"
    out += _ulog_msg(b"I", bytes([len(key)]) + key + b"PX4")
    out += _ulog_msg(b"A", struct.pack("<BH", 0, 0) + b"vehicle_global_position")
    for k in range(t.size):
        lat, lon, alt = geo[k]
        values = [int(t[k] * 1e6), lat, lon, alt]
        if vel is not None:
            values += [float(vel[k, 0]), float(vel[k, 1])]
        out += _ulog_msg(b"D", struct.pack("<H", 0) + row.pack(*values))
    path.write_bytes(bytes(out))
    return path
