"""The fault row "the stand-in's loss and latency faults at 20 % loss and 200 ms jitter: no collision".

The paper's law assumes the velocity is the command, at once. Over this link a state
reaches the daemon up to ~0.3 s late and a setpoint the vehicle as late again, so a UAV
reversing in the repelling branch toward one tracking behind it (5.5 to 6 m/s closing,
seen only inside r = 2.5 m) is steered away too late: measured with the paper law alone
(`python -m bench.fault_campaign --faults link`), the stand-in's true closest approach
was 0.12 to 0.33 m over five runs (docs/faults.md). The lag-aware cap
(`[law] lag_s`, `accel_mps2`; guidance/lag.py) set for the link, T = the vehicle's lag
0.15 s + twice the 0.2 s jitter + a tick 0.05 s = 0.6 s, bounds each closing speed by the
room it leaves: 1.61 and 1.70 m in two campaign runs. swarm-20 now has that cap in its
`[law]`; this test flies it over the faulty link and judges the stand-in's own positions (sitl/closest.py), not the
telemetry, which the jitter makes late by different amounts per vehicle.
"""

from __future__ import annotations

import time
from pathlib import Path

from bench.fault_campaign import fault_figures
from guidance.app.up import LocalStack
from sitl.closest import closest_from_log
from tests.support.scenarios import flown_low
from tests.support.wait import wait_until

LINK = ["--loss-up", "0.2", "--loss-down", "0.2", "--jitter-ms", "200", "--fault-seed", "7"]


def test_swarm_20_over_a_lossy_jittery_link_keeps_its_separation(tmp_path: Path) -> None:
    sc = flown_low("swarm-20", tmp_path, duration_s=22.0)
    assert sc.law.lag_s == 0.6 and sc.law.accel_mps2 == 10.0 and sc.run.duration_s == 22.0  # swarm-20's own cap
    stack = LocalStack(sc, tmp_path / "run")
    stack.parts["sitl"].argv.extend(LINK)
    try:
        stack.start()
        v = stack.view
        assert wait_until(lambda: v.world_running, 120, 0.1), f"never flying: {v.phases}"
        start = time.time()
        assert wait_until(lambda: v.world_started and not v.world_running, sc.run.duration_s + 40, 0.2)
        end = time.time()
        assert not stack.crashed()
    finally:
        stack.shutdown()
    assert not stack.crashed(), {n: p.tail() for n, p in stack.parts.items()}
    truth = closest_from_log(tmp_path / "run" / "sitl.log")
    assert truth is not None and truth["distance_m"] >= sc.criteria.min_separation_m, truth
    fig = fault_figures("link", stack.run_log, sc, start, end, after_s=0.0)
    assert fig.vehicles_lost == 0, fig
    st = fig.samples_lost["state"]
    assert 0.1 < st["lost"] / st["expected"] < 0.35, st  # the fault was there: about 20 % of telemetry lost
