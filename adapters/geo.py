"""The bridge's frame conversions, built on ``guidance.frames`` (pymap3d, WGS-84).

- Position: GLOBAL_POSITION_INT (lat, lon, AMSL altitude) converted about the swarm
  origin gives every vehicle's position in one frame, whatever its own home is.
- Local positions: a vehicle's LOCAL_POSITION_NED is about its home; with the home's
  geodetic position it converts to the same swarm position (``local_to_swarm``).
- Velocity: the swarm frame is the tangent plane at the origin and a vehicle's LOCAL_NED
  is the tangent plane at its home. The two differ by a rotation of about distance / R
  (1.6e-4 rad per km), applied exactly by ``NedRotation`` (swarm -> vehicle and back).
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d

from guidance.frames import GeoOrigin, geodetic_to_swarm, swarm_to_geodetic

__all__ = ["GeoOrigin", "global_to_swarm", "local_to_swarm", "NedRotation", "altitude_above_origin"]


_WGS84_A, _WGS84_B = 6378137.0, 6356752.31424518  # pymap3d's "wgs84"
_B2_A2 = (_WGS84_B / _WGS84_A) ** 2
_origin_cache: dict[tuple[float, float, float], tuple[float, ...]] = {}


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """pymap3d.geodetic2ecef (WGS-84, radians), on Python floats."""
    clat, slat = math.cos(lat), math.sin(lat)
    n = _WGS84_A * _WGS84_A / math.hypot(_WGS84_A * clat, _WGS84_B * slat)
    return (n + alt) * clat * math.cos(lon), (n + alt) * clat * math.sin(lon), (n * _B2_A2 + alt) * slat


def _origin_terms(origin: GeoOrigin) -> tuple[float, ...]:
    key = (origin.lat_deg, origin.lon_deg, origin.alt_m)
    c = _origin_cache.get(key)
    if c is None:
        lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        c = _origin_cache[key] = _ecef(lat0, lon0, origin.alt_m) + (
            math.cos(lon0), math.sin(lon0), math.cos(lat0), math.sin(lat0))
    return c


def global_to_swarm(lat_deg: float, lon_deg: float, alt_amsl_m: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """Swarm-frame (north, east, down) in metres of a geodetic point.

    pymap3d.geodetic2ned (what ``guidance.frames.geodetic_to_swarm`` calls) step by step on
    Python floats, with the origin's terms computed once: about 2 us instead of 60 (this runs
    for every GLOBAL_POSITION_INT); equal to it within 1e-6 m (tests/adapters/test_geo.py).
    """
    x0, y0, z0, clon0, slon0, clat0, slat0 = _origin_terms(origin)
    x, y, z = _ecef(math.radians(lat_deg), math.radians(lon_deg), alt_amsl_m)
    u, v, w = x - x0, y - y0, z - z0
    t = clon0 * u + slon0 * v
    east = -slon0 * u + clon0 * v
    up = clat0 * t + slat0 * w
    north = -slat0 * t + clat0 * w
    return north, east, -up


def local_to_swarm(local_ned, home_lat_deg: float, home_lon_deg: float, home_alt_m: float, origin: GeoOrigin) -> np.ndarray:
    """Swarm-frame NED of a point given in a vehicle's local NED about its home."""
    n, e, d = np.asarray(local_ned, dtype=np.float64)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, home_lat_deg, home_lon_deg, home_alt_m)
    return geodetic_to_swarm(lat, lon, alt, origin)


def altitude_above_origin(down_m: float) -> float:
    """Altitude (m, up) of a swarm-frame down coordinate."""
    return -down_m


def _ned_to_ecef_matrix(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Columns: the north, east, down unit vectors at (lat, lon) in ECEF."""
    cols = []
    for e, n, u in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)):
        cols.append(pymap3d.enu2uvw(e, n, u, lat_deg, lon_deg))
    return np.array(cols, dtype=np.float64).T


class NedRotation:
    """Rotate vectors between the swarm frame (NED at the origin) and a vehicle's NED at its home.

    v_vehicle = R_home^T R_origin v_swarm, with R the NED-to-ECEF matrix of each tangent plane.
    """

    def __init__(self, origin: GeoOrigin, home_lat_deg: float | None = None, home_lon_deg: float | None = None) -> None:
        self.origin = origin
        self.set_home(origin.lat_deg if home_lat_deg is None else home_lat_deg,
                      origin.lon_deg if home_lon_deg is None else home_lon_deg)

    def set_home(self, lat_deg: float, lon_deg: float) -> None:
        r_origin = _ned_to_ecef_matrix(self.origin.lat_deg, self.origin.lon_deg)
        r_home = _ned_to_ecef_matrix(lat_deg, lon_deg)
        self.m = r_home.T @ r_origin  # swarm -> vehicle
        self.angle_rad = math.acos(max(-1.0, min(1.0, (np.trace(self.m) - 1.0) / 2.0)))
        self._rows = tuple(tuple(float(x) for x in row) for row in self.m)  # for the scalar paths below
        self._cols = tuple(tuple(float(x) for x in row) for row in self.m.T)

    # Per setpoint and per telemetry sample: 3x3 on Python floats (a numpy matmul costs ~8 us).
    def to_vehicle(self, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = self._rows
        return a0 * vn + a1 * ve + a2 * vd, b0 * vn + b1 * ve + b2 * vd, c0 * vn + c1 * ve + c2 * vd

    def to_swarm(self, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = self._cols
        return a0 * vn + a1 * ve + a2 * vd, b0 * vn + b1 * ve + b2 * vd, c0 * vn + c1 * ve + c2 * vd


def swarm_point_to_geodetic(n: float, e: float, d: float, origin: GeoOrigin) -> tuple[float, float, float]:
    lat, lon, alt = swarm_to_geodetic(n, e, d, origin)
    return float(lat), float(lon), float(alt)
