"""The plain per-vehicle data every part of the stand-in reads: identity, home, boot, GPS, the sim clock.

The fleet's kinematic state is in ``sitl.fleet``; this is the rest (docs/sitl.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from guidance.contracts.frames import swarm_to_geodetic
from sitl import autopilot as ap
from sitl.config import SitlConfig, sysid_for

__all__ = ["Vehicles"]


@dataclass
class Vehicles:
    """Per-vehicle identity and status, vehicle i at index i.

    ``boot_time``, ``gps_lost_until`` and ``gps_ok`` are written by the faults; ``now`` (the
    sim clock, s) by the loop.
    """

    uav_ids: list[int]
    sysids: list[int]
    flavours: list[str]  # "px4" / "ardupilot"
    flavour: np.ndarray  # (n,) int8, ap.FLAVOUR_CODES
    flavour_l: list[int]  # the same as a list, for per-packet reads
    home: np.ndarray  # (n, 3) swarm frame, m
    home_geo: np.ndarray  # (n, 3) lat deg, lon deg, alt m AMSL
    boot_time: np.ndarray  # (n,) sim s of each vehicle's (re)boot
    gps_lost_until: np.ndarray  # (n,) sim s
    gps_ok: list[bool]
    now: float = 0.0

    @classmethod
    def from_config(cls, cfg: SitlConfig) -> "Vehicles":
        """Vehicles 0..count-1 of the config, booted at sim time 0 with GPS."""
        n = cfg.count
        flavour = np.array([ap.FLAVOUR_CODES[f] for f in cfg.flavours], dtype=np.int8)
        home = np.zeros((n, 3))
        home[:, :2] = cfg.homes[:n]
        return cls(
            uav_ids=cfg.uav_ids,
            sysids=[sysid_for(cfg.sysid_base, i) for i in range(n)],
            flavours=cfg.flavours,
            flavour=flavour,
            flavour_l=flavour.tolist(),
            home=home,
            home_geo=swarm_to_geodetic(home[:, 0], home[:, 1], home[:, 2], cfg.origin),
            boot_time=np.zeros(n),
            gps_lost_until=np.zeros(n),
            gps_ok=[True] * n,
        )

    @property
    def n(self) -> int:
        return len(self.sysids)
