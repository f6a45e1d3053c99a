"""A network partition between two hosts, as two network namespaces this test makes and removes itself.

Host A runs a router, the stand-in (and world), the bridge and the recorder; host B runs a
router connected to A's, and the daemon (bench.fault_campaign.ProcessStack). The link
between them drops every packet for 4 s mid-run (a zero-length ``pfifo`` on both veth ends:
no link-down signal, so the routers' session outlives the cut, as Zenoh's 10 s default lease
lets it), then heals. The routers then deliver what they queued, seconds late, in a burst;
before the fix the daemon took those samples as fresh (staleness on receipt) and guided the
swarm on 1 to 5 s old positions, and the bridge resumed on a setpoint 4.7 s old (measured,
docs/faults.md). Required: the vehicles hover, then hold, then resume; none is lost; the
daemon never guides on a state older than 2 stale_s by its sender's stamp (one clock: the
namespaces share the kernel's); the separation stays above the scenario's criterion through
the resume. Skipped only where namespaces cannot be made (not root, or no iproute2).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from bench.fault_campaign import NetnsPair, ProcessStack, fault_figures, fly, netns_unavailable, phase_timeline
from bench.soak import scenario_copy
from guidance.contracts import wire
from guidance.logs.runlog import read_run_log

UNAVAILABLE = netns_unavailable()


@pytest.mark.skipif(UNAVAILABLE is not None, reason=f"network namespaces cannot be made here: {UNAVAILABLE}")
def test_partition_hover_hold_resume_with_separation_kept(tmp_path: Path) -> None:
    # swarm-20's law and rates, 10 of its vehicles, flown at 5 m: a shorter bring-up, the same fault
    sc = scenario_copy("swarm-20", tmp_path, duration_s=14.0, count=10, altitude_m=5.0)
    cut_at, cut_s = 4.0, 4.0
    with NetnsPair() as net:
        # The vehicles hold at the end instead of landing: the test judges the flight, not the landing.
        run = ProcessStack(sc, tmp_path / "run", net, extra={"bridge": ["--end-action", "hold"]})

        def partition(run: ProcessStack) -> tuple[float, float]:
            cut = time.time()
            net.cut()
            time.sleep(cut_s)
            net.heal()
            return cut, time.time()
        cut, heal, exited, rcs = fly(run, cut_at, partition)
    assert not exited and all(rc == 0 for rc in rcs.values()), (rcs, {n: run.parts[n].tail() for n in exited})
    log = read_run_log(run.run_log)
    timeline = phase_timeline(log.samples, sc.prefix)
    assert sorted(timeline) == sc.uav_ids()
    for uid, rows in timeline.items():
        during = [ph for t, ph, _ in rows if cut <= t <= heal + 10.0]
        assert during[:2] == ["hover", "failsafe"] and "flying" in during, (uid, rows)  # hover, hold, resume
        assert not {"link_lost", "error", "landed", "taking_off"} & set(during), (uid, rows)  # none lost
    # After the heal the daemon used only states fresh by their own stamps (the queued burst was judged late).
    stale_s = sc.guidance.stale_s
    for s in log.samples:
        if "/inputs/" in s.key and s.log_time_s > heal:
            m = wire.decode(s.payload, wire.TickInputs)
            if m.reason == "" and m.state_t:
                assert m.t - min(m.state_t) <= 2 * stale_s + 0.25, (m.t - heal, m.t - min(m.state_t))
    # Separation through the resume: from the heal to 8 s after it, above the scenario's criterion.
    fig = fault_figures("partition", run.run_log, sc, heal, heal, after_s=8.0)
    assert fig.vehicles_lost == 0
    assert fig.min_separation_m is not None and fig.min_separation_m > sc.criteria.min_separation_m, fig
    whole = fault_figures("partition", run.run_log, sc, cut, heal, after_s=8.0)
    assert whole.recover_s is not None and whole.recover_s < 5.0, whole
    assert np.isfinite(whole.min_separation_m)
