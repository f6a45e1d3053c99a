"""Swarm-frame NED to geodetic for many vehicles per tick, exact to well under a millimetre.

pymap3d's ned2geodetic is exact but iterative (about 1 ms a call whatever the array
size), too slow to call for every telemetry batch of a thousand vehicles. Each vehicle
keeps an *anchor*: a point converted exactly with pymap3d (guidance.frames), and the
Jacobian of the exact map there (central differences, also pymap3d). Between anchors,
geodetic = anchor_geo + J (p - anchor); the error is second order, about d^2 / R, so
re-anchoring whenever a vehicle is more than ``reanchor_m`` (50 m) from its anchor keeps
it below 0.5 mm (tests/sitl/test_units.py checks it against pymap3d).
"""

from __future__ import annotations

import numpy as np

from guidance.frames import GeoOrigin, swarm_to_geodetic

__all__ = ["AnchoredGeodesy"]

_H = 1.0  # m, finite-difference step


class AnchoredGeodesy:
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
