"""The closest approach between two airborne vehicles, from the stand-in's own positions.

This is the truth a collision is judged on. The run log's tracks are what telemetry said,
and over a lossy, jittery link they are late by different amounts for different vehicles
(up to the jitter), so two vehicles' logged positions at one instant can be hundreds of ms
apart in time: a separation from them is an estimate. The stand-in knows where every
vehicle is at every tick.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

__all__ = ["ClosestApproach", "closest_from_log"]

DENSE_MAX = 64  # up to this many airborne vehicles, every pair directly; beyond, a KD-tree
EVERY_TICK_MAX = 256  # beyond this many vehicles, at most SPARSE_HZ (a KD-tree per tick costs ~2 ms at 1000)
SPARSE_HZ = 20.0


class ClosestApproach:
    """The smallest 3-D distance between two airborne vehicles so far (m), when (sim s) and which (UAV ids)."""

    def __init__(self, uav_ids: list[int]) -> None:
        self.uav_ids = list(uav_ids)
        self.distance_m = math.inf
        self.at_s = math.nan
        self.pair: tuple[int, int] | None = None
        self._next_s = -math.inf
        # scipy (about 0.8 s to import) only for a fleet that can need the tree, and here,
        # at start, not in the middle of the physics loop.
        self._tree = None
        if len(self.uav_ids) > DENSE_MAX:
            from scipy.spatial import cKDTree

            self._tree = cKDTree

    def update(self, pos: np.ndarray, in_air: np.ndarray, now: float) -> None:
        """Take the vehicles' positions ``pos`` (n, 3) m at sim time ``now`` (s); ``in_air`` (n,) bool."""
        if len(self.uav_ids) > EVERY_TICK_MAX:
            if now < self._next_s:
                return
            self._next_s = now + 1.0 / SPARSE_HZ
        idx = np.flatnonzero(in_air)
        if idx.size < 2:
            return
        p = pos[idx]
        if idx.size <= DENSE_MAX:
            diff = p[:, None, :] - p[None, :, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            np.fill_diagonal(d2, np.inf)
            k = int(np.argmin(d2))
            a, b = divmod(k, idx.size)
            d = math.sqrt(float(d2.flat[k]))
        else:
            dist, nearest = self._tree(p).query(p, k=2)
            a = int(np.argmin(dist[:, 1]))
            b = int(nearest[a, 1])
            d = float(dist[a, 1])
        if d < self.distance_m:
            self.distance_m, self.at_s = d, now
            i, j = sorted((self.uav_ids[idx[a]], self.uav_ids[idx[b]]))
            self.pair = (i, j)

    def text(self) -> str:
        """``closest D m (uav I-J at t=T s)``, or ``closest -`` before two vehicles were airborne."""
        if self.pair is None:
            return "closest -"
        return f"closest {self.distance_m:.3f} m (uav {self.pair[0]}-{self.pair[1]} at t={self.at_s:.1f}s)"


_TEXT = re.compile(r"closest ([0-9.]+|inf) m \(uav (\d+)-(\d+) at t=(-?[0-9.]+)s\)")


def closest_from_log(path: str | Path) -> dict | None:
    """The last closest approach a stand-in's log (its summary lines) reports:
    ``{"distance_m", "pair", "at_sim_s"}``, or None if it reports none."""
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return None
    found = _TEXT.findall(text)
    if not found:
        return None
    d, i, j, t = found[-1]
    return {"distance_m": float(d), "pair": [int(i), int(j)], "at_sim_s": float(t)}
