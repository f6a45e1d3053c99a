"""Frames: geodetic (WGS-84), the swarm frame, each vehicle's local NED; the one geodesy module.

The swarm frame is the local tangent plane at the scenario's origin, metres, x north,
y east, z down (a swarm vector is a NED vector at the origin). Everything is pymap3d's
WGS-84, vectorised, plus two fast paths pinned to it in the tests: the bridge's scalar
``global_to_swarm`` and the stand-in's ``AnchoredGeodesy``. See docs/architecture.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = ["GeoOrigin", "geodetic_to_swarm", "swarm_to_geodetic", "enu_to_ned", "ned_to_enu",
           "global_to_swarm", "local_to_swarm", "NedRotation", "altitude_above_origin",
           "swarm_point_to_geodetic", "AnchoredGeodesy"]


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic origin of the swarm frame: latitude, longitude (degrees), altitude (m, AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    @classmethod
    def from_scenario(cls, scenario: object) -> "GeoOrigin":
        o = scenario.origin  # type: ignore[attr-defined]
        return cls(o.lat_deg, o.lon_deg, o.alt_m)


def geodetic_to_swarm(lat_deg, lon_deg, alt_m, origin: GeoOrigin) -> np.ndarray:
    """Swarm-frame NED position (..., 3) in metres of geodetic points (degrees, m AMSL)."""
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(n, e, d), axis=-1).astype(np.float64)


def swarm_to_geodetic(north_m, east_m, down_m, origin: GeoOrigin) -> np.ndarray:
    """Geodetic (lat deg, lon deg, alt m AMSL) (..., 3) of swarm-frame NED points (m)."""
    lat, lon, alt = pymap3d.ned2geodetic(north_m, east_m, down_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack(np.broadcast_arrays(lat, lon, alt), axis=-1).astype(np.float64)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Reorder (..., 3) east-north-up vectors to north-east-down."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Reorder (..., 3) north-east-down vectors to east-north-up."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


# ----------------------------------------------------------------------------- the bridge's scalar path
_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")  # the ellipsoid pymap3d converts on by default
_WGS84_A, _WGS84_B = _WGS84.semimajor_axis, _WGS84.semiminor_axis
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

    pymap3d.geodetic2ned (what :func:`geodetic_to_swarm` calls) step by step on
    Python floats, with the origin's terms computed once: about 2 us instead of 60 (this runs
    for every GLOBAL_POSITION_INT); equal to it within 1e-6 m (tests/guidance/contracts/test_frames.py).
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


# ----------------------------------------------------------------------------- the stand-in's batched path
_H = 1.0  # m, finite-difference step of AnchoredGeodesy's Jacobian


class AnchoredGeodesy:
    """Swarm-frame NED to geodetic for many vehicles per tick, exact to well under a millimetre.

    pymap3d's ned2geodetic is exact but iterative (about 1 ms a call whatever the array
    size), too slow to call for every telemetry batch of a thousand vehicles. Each vehicle
    keeps an *anchor*: a point converted exactly with pymap3d (:func:`swarm_to_geodetic`), and the
    Jacobian of the exact map there (central differences, also pymap3d). Between anchors,
    geodetic = anchor_geo + J (p - anchor); the error is second order, about d^2 / R, so
    re-anchoring whenever a vehicle is more than ``reanchor_m`` (50 m) from its anchor keeps
    it below 0.5 mm (tests check it against pymap3d).
    """

    def __init__(self, origin: GeoOrigin, positions: np.ndarray, reanchor_m: float = 50.0) -> None:
        self.origin = origin
        self.reanchor_m = reanchor_m
        n = positions.shape[0]
        self.anchor = np.zeros((n, 3))
        self.anchor_geo = np.zeros((n, 3))
        self.jac = np.zeros((n, 3, 3))
        self._set(np.arange(n), positions)

    def _set(self, idx: np.ndarray, p: np.ndarray) -> None:
        self.anchor[idx] = p
        self.anchor_geo[idx] = swarm_to_geodetic(p[:, 0], p[:, 1], p[:, 2], self.origin)
        for axis in range(3):
            d = np.zeros(3)
            d[axis] = _H
            hi, lo = p + d, p - d
            g = (swarm_to_geodetic(hi[:, 0], hi[:, 1], hi[:, 2], self.origin)
                 - swarm_to_geodetic(lo[:, 0], lo[:, 1], lo[:, 2], self.origin)) / (2 * _H)
            self.jac[idx, :, axis] = g

    def geodetic(self, idx: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(k, 3) latitude (deg), longitude (deg), altitude (m AMSL) of swarm-frame points p of vehicles idx."""
        d = p - self.anchor[idx]
        far = (d * d).sum(axis=1) > self.reanchor_m ** 2
        if far.any():
            self._set(idx[far], p[far])
            d = p - self.anchor[idx]
        return self.anchor_geo[idx] + np.matmul(self.jac[idx], d[:, :, None])[:, :, 0]
