"""Shipped scenarios flown low, for the live tests.

The law is planar: the flight altitude changes nothing it computes, but every live run
climbs to it and, when it ends, lands from it at the stand-in's landing speed (PX4's
MPC_LAND_SPEED, 0.7 m/s): 14 s of each run from 10 m, 21 s from 15 m. The live tests fly a
copy of the shipped scenario at TEST_ALTITUDE_M instead (measured: `up paper-4.2a` 37 s,
the copy at 3 m 23 s), as the bridge's own tests fly at 2.5 m.
"""

from __future__ import annotations

from pathlib import Path

from bench.soak import scenario_copy
from guidance.contracts.scenario import Scenario

TEST_ALTITUDE_M = 3.0  # m: above the stand-in's take-off altitude (MIS_TAKEOFF_ALT 2.5 m)


def flown_low(name: str, dir: Path, duration_s: float | None = None, extra_toml: str = "", **keys: float) -> Scenario:
    """Scenario ``name`` copied into ``dir`` with ``altitude_m = TEST_ALTITUDE_M`` (and ``bench.soak.scenario_copy``'s edits)."""
    return scenario_copy(name, dir, duration_s=duration_s, extra_toml=extra_toml, altitude_m=TEST_ALTITUDE_M, **keys)
