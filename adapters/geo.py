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


def global_to_swarm(lat_deg: float, lon_deg: float, alt_amsl_m: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """Swarm-frame (north, east, down) in metres of a geodetic point."""
    n, e, d = geodetic_to_swarm(lat_deg, lon_deg, alt_amsl_m, origin)
    return float(n), float(e), float(d)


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

    def to_vehicle(self, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        a, b, c = self.m @ np.array((vn, ve, vd))
        return float(a), float(b), float(c)

    def to_swarm(self, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
        a, b, c = self.m.T @ np.array((vn, ve, vd))
        return float(a), float(b), float(c)


def swarm_point_to_geodetic(n: float, e: float, d: float, origin: GeoOrigin) -> tuple[float, float, float]:
    lat, lon, alt = swarm_to_geodetic(n, e, d, origin)
    return float(lat), float(lon), float(alt)
