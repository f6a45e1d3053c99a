"""Offline simulation: the law in closed loop with simulated kinematics, in-process.

Deterministic, fixed step ``run.dt_s``, no network and no clock. Each step reads top to
bottom: world state at t, law over the whole swarm, kinematics, new state. Samples are
kept at ``run.log_hz`` (always including t = 0 and the final step) for the run log,
the summary and the plot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guidance import modes
from guidance.contracts.scenario import Kinematics, Scenario
from guidance.offline.analysis import clearances, min_pair_distance
from guidance.offline.motion import build_trajectory

__all__ = ["SimResult", "simulate", "step_kinematics", "world_at"]


@dataclass
class SimResult:
    """Sampled run: K samples of N agents and M obstacles (swarm frame, m, m/s, s)."""

    t: np.ndarray  # (K,)
    positions: np.ndarray  # (K, N, 2)
    velocities: np.ndarray  # (K, N, 2)
    setpoints: np.ndarray  # (K, N, 2), the command computed at that sample's state
    branch: np.ndarray  # (K, N) int8
    target: np.ndarray  # (K, 4): x, y, vx, vy
    obstacles: np.ndarray  # (K, M, 5): x, y, vx, vy, radius
    ids: list[int]
    obstacle_names: list[str]
    # Exact extrema over every step, not only the logged samples.
    min_separation_m: float
    min_clearance_m: float | None
    capture_time_s: float | None
    # (K, N) int64: the slot each agent tracked at that sample (law.mode "slots"), else None.
    slot: np.ndarray | None = None
    mode: str = "paper"


def step_kinematics(v: np.ndarray, u: np.ndarray, dt: float, k: Kinematics) -> np.ndarray:
    """Velocity after one step of dt (s) under command u (m/s), for every agent.

    single_integrator: v = u.  first_order: dot{v} = (u - v)/tau, |dot{v}| <= a_max, |v| <= v_lim.
    Without ``tau_s`` / ``accel_max_mps2`` in the scenario, tau and a_max are PX4's measured
    values (0.55 s, MPC_ACC_HOR_MAX 5 m/s^2; ``Kinematics.tau()``), whatever the vehicles' flavour.
    """
    if k.model == "single_integrator":
        return u
    dv = (u - v) * min(dt / k.tau("px4"), 1.0)
    dv_norm = np.hypot(dv[:, 0], dv[:, 1])
    limit = k.accel_max("px4") * dt
    scale = np.where(dv_norm > limit, limit / np.where(dv_norm > 0, dv_norm, 1.0), 1.0)
    v = v + dv * scale[:, None]
    speed = np.hypot(v[:, 0], v[:, 1])
    cap = np.where(speed > k.speed_max_mps, k.speed_max_mps / np.where(speed > 0, speed, 1.0), 1.0)
    return v * cap[:, None]


def world_at(scenario: Scenario, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The target's positions and velocities (K, 2) and the obstacles' rows (K, M, 5) at each of ``times`` (s)."""
    tp, tv = build_trajectory(scenario.target, scenario).at(times)
    obs = np.zeros((times.shape[0], len(scenario.obstacles), 5))
    for k, spec in enumerate(scenario.obstacles):
        p, v = build_trajectory(spec.motion, scenario).at(times)
        obs[:, k] = np.column_stack([p, v, np.full(times.shape[0], spec.radius_m)])
    return tp, tv, obs


def simulate(
    scenario: Scenario,
    progress: Callable[[float, float], None] | None = None,
) -> SimResult:
    """Run a scenario offline; ``progress(t, duration)`` is called about 100 times."""
    params = scenario.law_params
    mode, mode_options = scenario.law.mode, modes.options(scenario.law)
    dt, duration = scenario.run.dt_s, scenario.run.duration_s
    steps = int(round(duration / dt))
    log_every = max(1, int(round(1.0 / (scenario.run.log_hz * dt))))
    # The world does not depend on the swarm: evaluate it for every step at once.
    times = np.arange(steps + 1) * dt
    tp_all, tv_all, obs_all = world_at(scenario, times)
    q = scenario.initial_positions().copy()
    v = np.zeros_like(q)
    n, m = q.shape[0], len(scenario.obstacles)
    k_samples = steps // log_every + 2
    t_log = np.empty(k_samples)
    pos_log = np.empty((k_samples, n, 2))
    vel_log = np.empty((k_samples, n, 2))
    sp_log = np.empty((k_samples, n, 2))
    br_log = np.empty((k_samples, n), dtype=np.int8)
    slot_log = np.full((k_samples, n), -1, dtype=np.int64)
    tgt_log = np.empty((k_samples, 4))
    obs_log = np.empty((k_samples, m, 5))
    min_sep = math.inf
    min_clear = math.inf if m else None
    capture = None
    capture_r = scenario.run.capture_radius_m
    progress_every = max(1, steps // 100)
    kin = scenario.kinematics
    control_every = 1 if kin.control_hz is None else max(1, int(round(1.0 / (kin.control_hz * dt))))
    delay = int(round(kin.latency_s / dt))
    history = [q] * (delay + 1)  # the swarm as the law sees it, delay steps ago
    ids = scenario.uav_ids()
    assigner = modes.slot_assigner(scenario.law)  # mode "slots": slot state across ticks, as the daemon keeps it
    k = 0
    for step in range(steps + 1):
        t = float(times[step])
        tp, tv, obs = tp_all[step], tv_all[step], obs_all[step]
        if step % control_every == 0:
            # The law sees positions, target and obstacles `delay` steps old (the live pipeline's latency).
            seen = max(step - delay, 0)
            previous, resolve = assigner.before(ids, t) if assigner else (None, True)
            res = modes.evaluate(history[0], tp_all[seen], tv_all[seen], obs_all[seen], params, mode,
                                 previous=previous, resolve=resolve, checked=False, **mode_options)
            if assigner:
                assigner.after(ids, res.slot, resolve, t)
        # Extrema at every step, so a near miss between samples is not lost.
        min_sep = min(min_sep, min_pair_distance(q))
        if m:
            min_clear = min(min_clear, float(clearances(q, obs).min()))
        if capture is None:
            d_tar = np.hypot(*(q - tp).T)
            if d_tar.min() <= capture_r:
                capture = t
        if step % log_every == 0 or step == steps:
            t_log[k], pos_log[k], vel_log[k] = t, q, v
            sp_log[k], br_log[k], slot_log[k] = res.setpoints, res.branch, res.slot
            tgt_log[k] = (tp[0], tp[1], tv[0], tv[1])
            obs_log[k] = obs
            k += 1
        if progress is not None and step % progress_every == 0:
            progress(t, duration)
        if step == steps:
            break
        v = step_kinematics(v, res.setpoints, dt, kin)
        q = q + v * dt  # dot{q} = v (explicit Euler)
        if delay:
            history = history[1:] + [q]
        else:
            history[0] = q
    return SimResult(
        t=t_log[:k],
        positions=pos_log[:k],
        velocities=vel_log[:k],
        setpoints=sp_log[:k],
        branch=br_log[:k],
        target=tgt_log[:k],
        obstacles=obs_log[:k],
        ids=ids,
        obstacle_names=[o.name for o in scenario.obstacles],
        min_separation_m=min_sep,
        min_clearance_m=min_clear,
        capture_time_s=capture,
        slot=slot_log[:k] if mode == "slots" else None,
        mode=mode,
    )


BATCH_ABOVE = 64  # UAVs: above this a simulated run log carries states and setpoints as batches


def write_run_log(result: SimResult, scenario: Scenario, path: str | Path, batch: bool | None = None) -> Path:
    """Write a simulated run as an MCAP run log, as the live recorder would have seen it.

    Each sample becomes the Zenoh messages of that instant, stamped with the scenario time:
    the target, every obstacle, and every UAV's state and setpoint, on per-UAV keys, or
    (``batch``, default above BATCH_ABOVE UAVs) as one StateBatch and one SetpointBatch,
    which keeps large swarms from being slow because of the log (2 messages a sample
    instead of 2 N).
    """
    from guidance.contracts import wire
    from guidance.contracts.keys import Keys
    from guidance.logs.runlog import RunLogWriter

    keys = Keys(scenario.prefix)
    n = len(result.ids)
    batch = n > BATCH_ABOVE if batch is None else batch
    meta = {"source": "simulate", "scenario": scenario.name, "scenario_path": scenario.path,
            "scenario_toml": Path(scenario.path).read_text() if scenario.path else "",
            "count": str(n)}
    state_keys = [keys.state(i) for i in result.ids]
    setpoint_keys = [keys.setpoint(i) for i in result.ids]
    obstacle_keys = [keys.obstacle(name) for name in result.obstacle_names]
    zeros = [0.0] * n
    with RunLogWriter(path, scenario.prefix, meta, flush_s=0) as w:
        for k, t in enumerate(result.t.tolist()):
            tx, ty, tvx, tvy = result.target[k].tolist()
            w.write_payload(keys.target, wire.Target(t=t, st=t, x=tx, y=ty, vx=tvx, vy=tvy), t)
            for key, name, row in zip(obstacle_keys, result.obstacle_names, result.obstacles[k].tolist()):
                w.write_payload(key, wire.ObstacleState(t=t, st=t, name=name, x=row[0], y=row[1], vx=row[2],
                                                        vy=row[3], radius=row[4]), t)
            if batch:
                pos, vel, sp = result.positions[k], result.velocities[k], result.setpoints[k]
                w.write_payload(keys.state_batch("simulate"), wire.StateBatch(
                    t=t, ids=list(result.ids), x=pos[:, 0].tolist(), y=pos[:, 1].tolist(), z=zeros,
                    vx=vel[:, 0].tolist(), vy=vel[:, 1].tolist(), vz=zeros), t)
                w.write_payload(keys.setpoint_batch("simulate"), wire.SetpointBatch(
                    t=t, ids=list(result.ids), vx=sp[:, 0].tolist(), vy=sp[:, 1].tolist(),
                    branch=result.branch[k].tolist(), input_age_s=zeros,
                    slot=result.slot[k].tolist() if result.slot is not None else []), t)
                continue
            pos, vel, sp = result.positions[k].tolist(), result.velocities[k].tolist(), result.setpoints[k].tolist()
            br = result.branch[k].tolist()
            slots = result.slot[k].tolist() if result.slot is not None else [-1] * n
            for j, uid in enumerate(result.ids):
                w.write_payload(state_keys[j], wire.UavState(t=t, id=uid, x=pos[j][0], y=pos[j][1], vx=vel[j][0],
                                                             vy=vel[j][1], mode="SIM", armed=True), t)
                w.write_payload(setpoint_keys[j], wire.Setpoint(t=t, id=uid, vx=sp[j][0], vy=sp[j][1],
                                                                branch=wire.BRANCH_NAMES[br[j]], slot=slots[j]), t)
    return Path(path)
