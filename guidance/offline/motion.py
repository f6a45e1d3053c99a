"""Motion of the target and the obstacles: position and velocity as functions of time.

Pure and vectorised over time: ``trajectory.at(t)`` takes a scalar or an array of times
(s, scenario clock, t = 0 at the start) and gives positions (..., 2) in metres and
velocities (..., 2) in m/s in the swarm frame. Built from a scenario's motion sections by
:func:`build_trajectory`; the world publisher, the offline simulation and replay all use
these, so a target behaves the same everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from guidance.contracts import scenario as sc
from guidance.offline.tracks import load_track

__all__ = ["Trajectory", "build_trajectory", "PaperRoute", "Linear", "Polyline", "Circle", "world_state"]


class Trajectory(Protocol):
    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) at scenario time t (s): arrays of shape (..., 2)."""
        ...


@dataclass(frozen=True)
class PaperRoute:
    """q_tar = (-cos t, sin t) for t <= pi/2, then (v_x (t - pi/2), 1) + ...: docs/guidance-law.md."""

    final_velocity: tuple[float, float] = (1.2, 0.0)

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=np.float64)
        arc = t <= math.pi / 2
        ta = np.minimum(t, math.pi / 2)
        tl = np.maximum(t - math.pi / 2, 0.0)[..., None]
        vf = np.asarray(self.final_velocity)
        pos_arc = np.stack([-np.cos(ta), np.sin(ta)], axis=-1)
        vel_arc = np.stack([np.sin(ta), np.cos(ta)], axis=-1)  # = (cos(pi/2 - t), sin(pi/2 - t))
        pos_line = np.array([0.0, 1.0]) + vf * tl
        pos = np.where(arc[..., None], pos_arc, pos_line)
        vel = np.where(arc[..., None], vel_arc, np.broadcast_to(vf, pos.shape))
        return pos, vel


@dataclass(frozen=True)
class Linear:
    """Constant velocity: q = start + velocity * t."""

    start: tuple[float, float]
    velocity: tuple[float, float]

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=np.float64)[..., None]
        pos = np.asarray(self.start) + np.asarray(self.velocity) * t
        return pos, np.broadcast_to(np.asarray(self.velocity, dtype=np.float64), pos.shape).copy()


class Polyline:
    """Waypoints flown at constant speed; holds the last point (velocity 0), or loops."""

    def __init__(self, points: np.ndarray, speed: float, loop: bool = False) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if loop:
            pts = np.vstack([pts, pts[:1]])
        seg = np.diff(pts, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        keep = length > 0
        self._p0, self._seg, self._len = pts[:-1][keep], seg[keep], length[keep]
        self._cum = np.concatenate([[0.0], np.cumsum(self._len)])
        self._speed, self._loop, self._end = float(speed), loop, pts[-1]

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=np.float64)
        total = self._cum[-1]
        if total == 0:
            pos = np.broadcast_to(self._end, t.shape + (2,)).copy()
            return pos, np.zeros_like(pos)
        s = np.maximum(t, 0.0) * self._speed
        done = np.zeros(t.shape, dtype=bool) if self._loop else s >= total
        s = np.mod(s, total) if self._loop else np.minimum(s, total)
        k = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._len) - 1)
        frac = ((s - self._cum[k]) / self._len[k])[..., None]
        direction = self._seg[k] / self._len[k][..., None]
        pos = self._p0[k] + frac * self._seg[k]
        vel = np.where(done[..., None], 0.0, direction * self._speed)
        return pos, vel


@dataclass(frozen=True)
class Circle:
    """Constant-speed circle; angle measured from the +x (north) axis toward +y (east)."""

    center: tuple[float, float]
    radius: float
    speed: float
    start_angle_deg: float = 0.0
    clockwise: bool = False

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=np.float64)
        w = (-1.0 if self.clockwise else 1.0) * self.speed / self.radius
        a = math.radians(self.start_angle_deg) + w * t
        pos = np.asarray(self.center) + self.radius * np.stack([np.cos(a), np.sin(a)], axis=-1)
        vel = self.radius * w * np.stack([-np.sin(a), np.cos(a)], axis=-1)
        return pos, vel


def build_trajectory(motion: sc.Motion, scenario: sc.Scenario | None = None) -> Trajectory:
    """The trajectory a scenario motion section describes."""
    if isinstance(motion, sc.PaperRoute):
        return PaperRoute(tuple(motion.final_velocity))
    if isinstance(motion, sc.LinearMotion):
        return Linear(tuple(motion.start), tuple(motion.velocity))
    if isinstance(motion, sc.WaypointMotion):
        return Polyline(np.asarray(motion.points), motion.speed_mps, motion.loop)
    if isinstance(motion, sc.CircleMotion):
        return Circle(tuple(motion.center), motion.radius_m, motion.speed_mps, motion.start_angle_deg, motion.clockwise)
    if isinstance(motion, sc.TrackMotion):
        base = Path(scenario.path).parent if scenario is not None and scenario.path else Path.cwd()
        return load_track(motion, base_dir=base, scenario=scenario).trajectory
    raise TypeError(f"unknown motion {motion!r}")


def world_state(scenario: sc.Scenario, t: float, trajectories: tuple[Trajectory, list[Trajectory]] | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target position (2,), velocity (2,) and obstacles (M, 5) at scenario time t."""
    target, obstacles = trajectories or (
        build_trajectory(scenario.target, scenario),
        [build_trajectory(o.motion, scenario) for o in scenario.obstacles],
    )
    tp, tv = target.at(t)
    obs = np.zeros((len(obstacles), 5))
    for k, (traj, spec) in enumerate(zip(obstacles, scenario.obstacles)):
        p, v = traj.at(t)
        obs[k] = (p[0], p[1], v[0], v[1], spec.radius_m)
    return tp, tv, obs
