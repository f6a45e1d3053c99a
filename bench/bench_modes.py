"""Measure the swarm modes against the packing bound (docs/swarm-modes.md, issue 9).

For each scenario and mode: simulate offline, then the mean final distance of the agents to
the target against ``guidance.modes.packing_bound`` (the tightest gathering of N agents at
spacing r), the minimum separation in units of r and the minimum obstacle clearance, exact
over every step. The mode is set on the loaded scenario; nothing else changes.

Usage: python -m bench.bench_modes [--scenarios swarm-50,swarm-200,moving-100] [--modes paper,comoving,slots]
"""

from __future__ import annotations

import argparse
import sys
import time

import msgspec
import numpy as np

from guidance.contracts.scenario import load_scenario
from guidance.modes import MODES, packing_bound
from guidance.offline.simulate import simulate

GOAL_RATIO, GOAL_SEPARATION_R = 1.5, 0.4  # issue 9: mean final distance <= 1.5 x bound, separation >= 0.4 r


def measure(name: str, mode: str) -> dict[str, float]:
    """One mode on one scenario, offline, on the paper's single integrator and without the lag-aware
    option a scenario may declare for the stand-in's lagging vehicles (swarm-50): the modes alone."""
    sc = load_scenario(name)
    sc = msgspec.structs.replace(sc, law=msgspec.structs.replace(sc.law, mode=mode, lag_s=None, accel_mps2=None))
    t0 = time.perf_counter()
    r = simulate(sc)
    elapsed = time.perf_counter() - t0
    d = np.hypot(*(r.positions[-1] - r.target[-1, :2]).T)
    bound = packing_bound(sc.count, sc.law.r)
    return {"n": sc.count, "mean_final_m": float(d.mean()), "bound_m": bound, "ratio": float(d.mean()) / bound,
            "sep_r": r.min_separation_m / sc.law.r, "clearance_m": r.min_clearance_m if r.min_clearance_m is not None else float("inf"),
            "elapsed_s": elapsed}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="swarm-50,swarm-200,moving-100")
    ap.add_argument("--modes", default=",".join(MODES))
    args = ap.parse_args()
    print("| scenario | N | mode | mean final distance, m | packing bound, m | ratio | min separation | "
          "min clearance, m | goal met |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---|")
    for name in args.scenarios.split(","):
        for mode in args.modes.split(","):
            m = measure(name, mode)
            ok = m["ratio"] <= GOAL_RATIO and m["sep_r"] >= GOAL_SEPARATION_R and m["clearance_m"] > 0
            print(f"| {name} | {m['n']} | {mode} | {m['mean_final_m']:.1f} | {m['bound_m']:.1f} | {m['ratio']:.2f} | "
                  f"{m['sep_r']:.2f} r | {m['clearance_m']:.2f} | {'yes' if ok else 'no'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
