"""The vehicle's phase table against the lifecycle's phases, and its setpoint stream when guidance goes silent.

The stream test drives ``VehicleBridge`` on a fake clock against the scripted vehicle of
tests/adapters/test_readiness.py (which records every SET_POSITION_TARGET_LOCAL_NED it is sent).
"""

from __future__ import annotations

import math

import pytest

from adapters.lifecycle import PHASES
from adapters.vehicle import RESEND_AFTER, VehicleBridge
from guidance.contracts.scenario import load_scenario
from tests.adapters.test_readiness import STEP, Clock, ScriptedVehicle, make_bridge, origin_home, run


def test_every_lifecycle_phase_has_exactly_one_step():
    assert sorted(VehicleBridge._PHASE_STEPS) == sorted(PHASES)
    assert all(callable(step) for step in VehicleBridge._PHASE_STEPS.values())


class Sp:
    """A setpoint as the Zenoh side stores it (swarm-frame m/s, monotonic receipt)."""

    def __init__(self, vx: float, vy: float, rx: float) -> None:
        self.vx, self.vy, self.rx = vx, vy, rx


def test_a_held_setpoint_fades_to_zero_by_stale_s_then_hover():
    """Guidance silent mid-flight: the last setpoint goes out at full speed only until a newer one was due
    (1.2 daemon periods, 24 ms at paper-4.2a's 50 Hz), then fades linearly to zero at stale_s, where the
    vehicle hovers; before the fix it was held at full speed for stale_s, which closed UAV 9 from 1.95 m to
    0.43 m on UAV 14 in a partition (docs/faults.md)."""
    clock = Clock()
    link = ScriptedVehicle(clock, "px4", fix_at=0.5, ready_at=0.0, home=origin_home())
    vb, io = make_bridge(link, clock)
    stale, hold = vb.cfg.stale_s, RESEND_AFTER / load_scenario("paper-4.2a", count=1).rates.guidance_hz
    assert vb._hold_s == pytest.approx(hold)
    assert run(vb, link, clock, 30.0, until="entering_offboard")[-1] == "entering_offboard"
    for _ in range(40):  # flying on fresh 2 m/s setpoints (north), forwarded on arrival
        clock.t += STEP
        io.setpoints[vb.id] = Sp(2.0, 0.0, clock.t)
        link.pump()
        vb.tick(clock.t)
        vb.forward(clock.t)
    assert vb.lc.phase == "flying"
    last = io.setpoints[vb.id].rx
    n0 = len(link.log)
    phase_at: list[tuple[float, str]] = []
    for _ in range(int(1.0 / STEP)):  # guidance silent for 1 s (lost_s is 2 s)
        clock.t += STEP
        link.pump()
        vb.tick(clock.t)
        phase_at.append((clock.t - last, vb.lc.phase))
    sent = [(s + link.t0 - last, math.hypot(a[0], a[1])) for s, what, a in link.log[n0:] if what == "SETPOINT"]
    assert len(sent) >= 15, sent  # the tick keeps streaming at 20 Hz
    speeds = [v for _, v in sent]
    assert all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:])), sent  # only ever down while held
    for age, v in sent:
        expected = 2.0 if age <= hold else max(0.0, 2.0 * (stale - age) / (stale - hold))
        assert v == pytest.approx(expected, abs=1e-6), (age, v, sent)
    mid = [v for age, v in sent if 0.2 < age < 0.35]
    assert mid and all(0.3 < v < 1.6 for v in mid), sent  # really fading, not a step
    assert all(v < 1e-9 for age, v in sent if age >= stale - 1e-9), sent
    assert all(ph == "flying" for age, ph in phase_at if age <= stale - 1e-9), phase_at
    assert phase_at[-1][1] == "hover", phase_at
    # A fresh setpoint again: full speed at once.
    clock.t += STEP
    io.setpoints[vb.id] = Sp(2.0, 0.0, clock.t)
    link.pump()
    vb.tick(clock.t)
    vb.forward(clock.t)
    assert vb.lc.phase == "flying" and link.log[-1][1] == "SETPOINT"
    assert math.hypot(*link.log[-1][2][:2]) == pytest.approx(2.0, abs=1e-6)
