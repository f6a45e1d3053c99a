"""The lifecycle table, the guidance decision, the held setpoint's fade and altitude hold (pure)."""

import pytest

from adapters.lifecycle import (
    PHASES,
    TRANSITIONS,
    IllegalTransition,
    Lifecycle,
    altitude_hold,
    guidance_decision,
    held_setpoint_scale,
)

CONTRACT = ["connecting", "waiting_position", "configuring", "arming", "taking_off", "pre_offboard",
            "entering_offboard", "flying", "hover", "failsafe", "stopping", "landed", "link_lost", "error"]


def test_phase_names_are_the_contract():
    assert list(PHASES) == CONTRACT
    assert set(TRANSITIONS) == set(CONTRACT)


def test_nominal_path_and_log():
    t = [0.0]
    seen = []
    lc = Lifecycle(7, on_change=lambda a, b, d: seen.append((a, b)), clock=lambda: t[0])
    path = ["waiting_position", "configuring", "arming", "taking_off", "pre_offboard", "entering_offboard",
            "flying", "hover", "flying", "failsafe", "pre_offboard", "entering_offboard", "flying", "stopping", "landed"]
    for i, p in enumerate(path):
        t[0] = float(i)
        lc.to(p, f"step {i}")
    assert lc.phase == "landed"
    assert [b for _, b in seen] == path
    assert lc.history[-1] == (float(len(path) - 1), "landed", f"step {len(path) - 1}")
    t[0] += 2.5
    assert lc.age() == pytest.approx(2.5)


@pytest.mark.parametrize("a, b", [("connecting", "flying"), ("arming", "flying"), ("landed", "flying"),
                                  ("configuring", "taking_off"), ("stopping", "flying")])
def test_illegal_transitions_raise(a, b):
    lc = Lifecycle(1, phase=a)
    with pytest.raises(IllegalTransition):
        lc.to(b)


def test_every_phase_can_fail_and_lose_its_link():
    for p in CONTRACT:
        if p != "error":
            assert "error" in TRANSITIONS[p]
        if p != "link_lost":
            assert "link_lost" in TRANSITIONS[p]


def test_guidance_decision():
    assert guidance_decision(0.1, True, 0.5, 2.0).action == "fly"
    assert guidance_decision(0.1, None, 0.5, 2.0).action == "fly"  # no token ever seen: only age counts
    d = guidance_decision(0.7, True, 0.5, 2.0)
    assert d.action == "hover" and "stale_s" in d.reason
    d = guidance_decision(2.5, True, 0.5, 2.0)
    assert d.action == "lost" and "lost_s" in d.reason
    d = guidance_decision(0.1, False, 0.5, 2.0)  # tokens seen, all gone: lost at once
    assert d.action == "lost" and "liveliness" in d.reason
    assert guidance_decision(float("inf"), None, 0.5, 2.0).action == "lost"


def test_altitude_hold():
    assert altitude_hold(10.0, 10.0) == 0.0
    assert altitude_hold(9.5, 10.0, kp=1.0) == pytest.approx(-0.5)  # too low: climb (down velocity negative)
    assert altitude_hold(10.2, 10.0, kp=2.0) == pytest.approx(0.4)
    assert altitude_hold(0.0, 10.0, vz_max=1.5) == -1.5  # limited
    assert altitude_hold(30.0, 10.0, vz_max=1.5) == 1.5


def test_a_held_setpoint_fades_linearly_to_zero_by_stale_s():
    """Full until a newer setpoint was due (hold_s), then linear to zero at stale_s, where hover takes over:
    a vehicle closing on a neighbour when guidance went silent no longer closes at full speed for stale_s
    (docs/faults.md, the partition)."""
    hold, stale = 0.06, 0.5
    assert held_setpoint_scale(0.0, hold, stale) == 1.0
    assert held_setpoint_scale(hold, hold, stale) == 1.0  # the daemon's own period (with jitter): untouched
    assert held_setpoint_scale((hold + stale) / 2, hold, stale) == pytest.approx(0.5)
    assert held_setpoint_scale(0.39, hold, stale) == pytest.approx(0.25)
    assert held_setpoint_scale(stale, hold, stale) == 0.0
    assert held_setpoint_scale(5.0, hold, stale) == 0.0
    ages = [k * 0.01 for k in range(60)]
    scales = [held_setpoint_scale(a, hold, stale) for a in ages]
    assert all(b <= a for a, b in zip(scales, scales[1:]))  # never back up while it is held
    # A daemon period at or beyond stale_s leaves nothing to fade: the full setpoint until it is stale.
    assert held_setpoint_scale(0.49, 0.6, stale) == 1.0 and held_setpoint_scale(0.51, 0.6, stale) == 0.0
