"""The vehicle's phase table against the lifecycle's phases (no I/O)."""

from __future__ import annotations

from adapters.lifecycle import PHASES
from adapters.vehicle import VehicleBridge


def test_every_lifecycle_phase_has_exactly_one_step():
    assert sorted(VehicleBridge._PHASE_STEPS) == sorted(PHASES)
    assert all(callable(step) for step in VehicleBridge._PHASE_STEPS.values())
