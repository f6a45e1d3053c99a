"""Frames: geodetic (WGS-84), the swarm frame, and each vehicle's local NED.

The swarm frame is the local tangent plane at the scenario's geodetic origin, in metres,
x north, y east (and z down in 3-D, as MAVLink's LOCAL_NED), so a swarm-frame vector *is*
a NED vector at the origin. Each vehicle reports LOCAL_POSITION_NED about its own home;
GLOBAL_POSITION_INT converted about the swarm origin gives every vehicle's position in one
frame. Conversions are pymap3d's (geodetic <-> NED on the WGS-84 ellipsoid), vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = ["GeoOrigin", "geodetic_to_swarm", "swarm_to_geodetic", "enu_to_ned", "ned_to_enu"]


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
