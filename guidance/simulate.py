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

import numpy as np

from guidance import law
from guidance.motion import build_trajectory, world_state
from guidance.scenario import Kinematics, Scenario

__all__ = ["SimResult", "simulate", "step_kinematics"]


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


def step_kinematics(v: np.ndarray, u: np.ndarray, dt: float, k: Kinematics) -> np.ndarray:
    """Velocity after one step of dt (s) under command u (m/s), for every agent.

    single_integrator: v = u.  first_order: dot{v} = (u - v)/tau, |dot{v}| <= a_max, |v| <= v_lim.
    """
    if k.model == "single_integrator":
        return u
    dv = (u - v) * min(dt / k.tau_s, 1.0)
    dv_norm = np.hypot(dv[:, 0], dv[:, 1])
    limit = k.accel_max_mps2 * dt
    scale = np.where(dv_norm > limit, limit / np.where(dv_norm > 0, dv_norm, 1.0), 1.0)
    v = v + dv * scale[:, None]
    speed = np.hypot(v[:, 0], v[:, 1])
    cap = np.where(speed > k.speed_max_mps, k.speed_max_mps / np.where(speed > 0, speed, 1.0), 1.0)
    return v * cap[:, None]


def _min_pair_distance(q: np.ndarray) -> float:
    if q.shape[0] < 2:
        return math.inf
    from scipy.spatial import cKDTree

    d, _ = cKDTree(q).query(q, k=2)
    return float(d[:, 1].min())


def simulate(
    scenario: Scenario,
    progress: Callable[[float, float], None] | None = None,
) -> SimResult:
    """Run a scenario offline; ``progress(t, duration)`` is called about 100 times."""
    params = scenario.law_params
    dt, duration = scenario.run.dt_s, scenario.run.duration_s
    steps = int(round(duration / dt))
    log_every = max(1, int(round(1.0 / (scenario.run.log_hz * dt))))
    trajectories = (
        build_trajectory(scenario.target, scenario),
        [build_trajectory(o.motion, scenario) for o in scenario.obstacles],
    )
    q = scenario.initial_positions().copy()
    v = np.zeros_like(q)
    n, m = q.shape[0], len(scenario.obstacles)
    k_samples = steps // log_every + 2
    t_log = np.empty(k_samples)
    pos_log = np.empty((k_samples, n, 2))
    vel_log = np.empty((k_samples, n, 2))
    sp_log = np.empty((k_samples, n, 2))
    br_log = np.empty((k_samples, n), dtype=np.int8)
    tgt_log = np.empty((k_samples, 4))
    obs_log = np.empty((k_samples, m, 5))
    min_sep = math.inf
    min_clear = math.inf if m else None
    capture = None
    capture_r = scenario.run.capture_radius_m
    progress_every = max(1, steps // 100)
    k = 0
    for step in range(steps + 1):
        t = step * dt
        tp, tv, obs = world_state(scenario, t, trajectories)
        res = law.evaluate(q, tp, tv, obs, params)
        # Extrema at every step, so a near miss between samples is not lost.
        min_sep = min(min_sep, _min_pair_distance(q))
        if m:
            clear = np.hypot(*(q[:, None, :] - obs[None, :, :2]).transpose(2, 0, 1)) - obs[None, :, 4]
            min_clear = min(min_clear, float(clear.min()))
        if capture is None:
            d_tar = np.hypot(*(q - tp).T)
            if d_tar.min() <= capture_r:
                capture = t
        if step % log_every == 0 or step == steps:
            t_log[k], pos_log[k], vel_log[k] = t, q, v
            sp_log[k], br_log[k] = res.setpoints, res.branch
            tgt_log[k] = (tp[0], tp[1], tv[0], tv[1])
            obs_log[k] = obs
            k += 1
        if progress is not None and step % progress_every == 0:
            progress(t, duration)
        if step == steps:
            break
        v = step_kinematics(v, res.setpoints, dt, scenario.kinematics)
        q = q + v * dt  # dot{q} = v (explicit Euler)
    return SimResult(
        t=t_log[:k],
        positions=pos_log[:k],
        velocities=vel_log[:k],
        setpoints=sp_log[:k],
        branch=br_log[:k],
        target=tgt_log[:k],
        obstacles=obs_log[:k],
        ids=scenario.uav_ids(),
        obstacle_names=[o.name for o in scenario.obstacles],
        min_separation_m=min_sep,
        min_clearance_m=min_clear,
        capture_time_s=capture,
    )
