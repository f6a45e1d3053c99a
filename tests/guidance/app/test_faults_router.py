"""The Zenoh router restarted mid-flight, in ``up`` (the router lives in up's process) and as a standalone
``swarm-guidance router`` SIGKILLed and started again: every part reconnects by itself.

Zenoh clients retry their connect endpoint (guidance/runtime/zenoh_session.py: retry from
200 ms up to 1 s); puts made while the router is away are lost silently
(docs/zenoh.md). Required: no part exits, every vehicle flies on fresh setpoints again,
none is lost, and the loss window in the log is bounded (measured, not assumed).
"""

from __future__ import annotations

import time
from pathlib import Path

from bench.fault_campaign import ProcessStack, fault_figures, fly, kill_restart
from bench.soak import scenario_copy
from guidance.app.up import LocalStack
from tests.support.wait import wait_until

DOWN_S = 2.0


def _small(tmp: Path):
    # swarm-20's law and rates with 5 of its vehicles at 5 m: a short bring-up, the same fault
    return scenario_copy("swarm-20", tmp, duration_s=12.0, count=5, altitude_m=5.0)


def test_router_in_up_restarted_every_part_reconnects(tmp_path: Path) -> None:
    sc = _small(tmp_path)
    stack = LocalStack(sc, tmp_path / "run")
    stack.parts["bridge"].argv.extend(["--end-action", "hold"])  # judged in flight, not on landing
    try:
        stack.start()
        v = stack.view
        assert wait_until(lambda: v.world_running, 90, 0.1), f"never flying: {v.phases}"
        assert wait_until(lambda: v.world_st > 3.0, 20, 0.05)
        start = time.time()
        stack.restart_router(DOWN_S)
        back = time.time()
        assert wait_until(lambda: v.world_st > 8.0 and all(p == "flying" for p in v.phases.values()), 20, 0.1), \
            v.phases
        assert not stack.crashed()
    finally:
        stack.shutdown()
    assert not stack.crashed(), {n: p.tail() for n, p in stack.parts.items()}
    fig = fault_figures("router in up", stack.run_log, sc, start, back, after_s=4.0)
    assert fig.vehicles_lost == 0 and fig.recover_s is not None and fig.recover_s < 12.0, fig
    assert fig.samples_lost["state"]["max_gap_s"] < DOWN_S + 10.0, fig  # the loss window, bounded


def test_standalone_router_killed_and_restarted_every_part_reconnects(tmp_path: Path) -> None:
    sc = _small(tmp_path)
    run = ProcessStack(sc, tmp_path / "run", extra={"bridge": ["--end-action", "hold"]})
    start, back, exited, rcs = fly(run, 3.0, lambda r: kill_restart(r, "router-a", DOWN_S), 90.0)
    assert not exited and all(rc == 0 for rc in rcs.values()), (rcs, {n: run.parts[n].tail() for n in exited})
    fig = fault_figures("standalone router", run.run_log, sc, start, back, after_s=4.0)
    assert fig.vehicles_lost == 0 and fig.recover_s is not None and fig.recover_s < 12.0, fig
    gap = fig.samples_lost["state"]["max_gap_s"]
    assert gap < (back - start) + 10.0, fig  # the loss window: the router's absence plus the reconnects
