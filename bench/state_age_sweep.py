"""Offline sweep of a scenario under the live loop's state ages: each UAV's state a random age, dead-reckoned.

``simulate --latency-ms`` delays every position by the same amount. The daemon instead sees
each UAV's last state, of its own age (0.01 to 0.10 s in ``up swarm-50``: 10 to 20 Hz
telemetry plus the link), dead-reckons it to the tick with the state's velocity, and the
setpoint reaches the vehicle a little later. This runs that loop in-process, first-order
vehicles, over several placements (seeds) and age ranges, and prints the closest two UAVs
came and the closest any came to an obstacle, with the scenario's ``[law]`` as shipped and,
in the same process, without its lag-aware option (the baseline).

    python -m bench.state_age_sweep swarm-50 --seeds 50,1,2,3,4,5
"""

from __future__ import annotations

import argparse
import math
import re
import tempfile
from pathlib import Path

import msgspec
import numpy as np

from guidance import modes
from guidance.contracts.scenario import Scenario, load_scenario
from guidance.offline.analysis import clearances, min_pair_distance
from guidance.offline.simulate import step_kinematics, world_at

AGES_S = ((0.01, 0.10), (0.03, 0.15))  # state age ranges (s): as measured live, and slower


def with_seed(name: str, seed: int, out_dir: Path) -> Scenario:
    """The scenario with its placement seed replaced and first-order vehicles."""
    base = load_scenario(name)
    text, n = re.subn(r"seed = \d+", f"seed = {seed}", Path(base.path).read_text(), count=1)
    if n != 1:
        raise ValueError(f"{base.path}: no placement seed to vary")
    path = out_dir / f"{Path(base.path).stem}-{seed}.toml"
    path.write_text(text)
    sc = load_scenario(path)
    return msgspec.structs.replace(sc, kinematics=msgspec.structs.replace(sc.kinematics, model="first_order"))


def fly(sc: Scenario, ages_s: tuple[float, float], rng: np.random.Generator, control_hz: float = 20.0,
        delivery_s: float = 0.02) -> tuple[float, float]:
    """(min separation, min clearance) in m of one run: states ``ages_s`` old, dead-reckoned; setpoints ``delivery_s`` late."""
    params, opts = sc.law_params, modes.options(sc.law)
    dt = sc.run.dt_s
    steps = int(round(sc.run.duration_s / dt))
    times = np.arange(steps + 1) * dt
    tp, tv, obs = world_at(sc, times)
    q = sc.initial_positions().copy()
    v = np.zeros_like(q)
    n = q.shape[0]
    depth = int(math.ceil(ages_s[1] / dt)) + 1
    q_hist, v_hist = np.repeat(q[None], depth, axis=0), np.zeros((depth, n, 2))  # [k]: k steps ago
    every, late = max(1, int(round(1.0 / (control_hz * dt)))), int(round(delivery_s / dt))
    pending: list[tuple[int, np.ndarray]] = []
    u = np.zeros_like(q)
    min_sep = min_clear = math.inf
    rows = np.arange(n)
    for step in range(steps + 1):
        if step % every == 0:
            age = np.clip(np.rint(rng.uniform(*ages_s, n) / dt).astype(int), 0, depth - 1)
            seen = q_hist[age, rows] + v_hist[age, rows] * (age * dt)[:, None]
            res = modes.evaluate(seen, tp[step], tv[step], obs[step], params, sc.law.mode, checked=False, **opts)
            pending.append((step + late, res.setpoints))
        while pending and pending[0][0] <= step:
            u = pending.pop(0)[1]
        min_sep = min(min_sep, min_pair_distance(q))
        if obs.shape[1]:
            min_clear = min(min_clear, float(clearances(q, obs[step]).min()))
        v = step_kinematics(v, u, dt, sc.kinematics)
        q = q + v * dt
        q_hist, v_hist = np.roll(q_hist, 1, axis=0), np.roll(v_hist, 1, axis=0)
        q_hist[0], v_hist[0] = q, v
    return min_sep, min_clear


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="swarm-50")
    ap.add_argument("--seeds", default="50,1,2,3,4,5", help="placement seeds, comma separated")
    ap.add_argument("--no-baseline", action="store_true", help="skip the runs without the lag-aware option")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    limit = load_scenario(args.scenario).criteria.min_separation_m
    results: dict[str, list[float]] = {"shipped": [], "without the option": []}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            sc = with_seed(args.scenario, seed, Path(tmp))
            variants = {"shipped": sc}
            if not args.no_baseline:
                variants["without the option"] = msgspec.structs.replace(
                    sc, law=msgspec.structs.replace(sc.law, lag_s=None, accel_mps2=None))
            for ages in AGES_S:
                for label, variant in variants.items():
                    sep, clear = fly(variant, ages, np.random.default_rng(seed))
                    results[label].append(sep)
                    print(f"seed {seed:3d}  state age {ages[0] * 1e3:3.0f}-{ages[1] * 1e3:3.0f} ms  {label:18s}"
                          f"  separation {sep:5.2f} m  clearance {clear:5.2f} m", flush=True)
    for label, seps in results.items():
        if seps:
            s = np.array(seps)
            print(f"{label}: separation min {s.min():.2f} m, median {np.median(s):.2f} m; "
                  f"{int((s < limit).sum())} of {s.size} runs under the {limit} m criterion")


if __name__ == "__main__":
    main()
