"""``up``'s live status: the latest vehicle phases, states, target, obstacles, world clock and daemon tick time.

Fed by Zenoh callbacks; :meth:`LiveView.line` is the one status line. See docs/architecture.md.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import zenoh

from guidance.contracts import wire
from guidance.contracts.scenario import Scenario
from guidance.offline.analysis import clearances, pairwise_min

__all__ = ["LiveView"]


def _decoded(sample: zenoh.Sample, kind: type):  # noqa: ANN202 - a wire payload or None
    """The sample's payload decoded as ``kind``; None if malformed (the status view skips it)."""
    try:
        return wire.decode(sample.payload.to_bytes(), kind)
    except wire.WireError:
        return None


@dataclass
class LiveView:
    """What the status line shows, fed by Zenoh callbacks that only store the latest sample."""

    scenario: Scenario
    phases: dict[int, str] = field(default_factory=dict)
    phase_history: dict[int, list[str]] = field(default_factory=dict)  # each UAV's phases, in order
    states: dict[int, tuple[float, float]] = field(default_factory=dict)
    target: tuple[float, float] | None = None
    obstacles: dict[str, tuple[float, float, float, float, float]] = field(default_factory=dict)
    world_st: float = 0.0
    world_running: bool = False
    world_started: bool = False
    tick_p50_ms: float | None = None
    tick_p99_ms: float | None = None
    min_sep: float = math.inf
    min_clear: float = math.inf
    mean_dist: float | None = None

    def on_status(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.VehicleStatus)
        if m is None:
            return
        if self.phases.get(m.id) != m.phase:
            self.phase_history.setdefault(m.id, []).append(m.phase)
        self.phases[m.id] = m.phase

    def on_state(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.UavState)
        if m is None:
            return
        self.states[m.id] = (m.x, m.y)

    def on_state_batch(self, s: zenoh.Sample) -> None:
        try:
            b = wire.decode_state_batch(s.payload.to_bytes())
        except wire.WireError:
            return
        self.states.update(zip(b.ids.tolist(), zip(b.x.tolist(), b.y.tolist())))

    def on_target(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.Target)
        if m is None:
            return
        self.target = (m.x, m.y)

    def on_obstacle(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.ObstacleState)
        if m is None:
            return
        self.obstacles[m.name] = (m.x, m.y, m.vx, m.vy, m.radius)

    def on_world(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.WorldStatus)
        if m is None:
            return
        self.world_st, self.world_running = m.st, m.running
        self.world_started = self.world_started or m.running

    def on_metrics(self, s: zenoh.Sample) -> None:
        m = _decoded(s, wire.Metrics)
        if m is None:
            return
        if m.part == "guidance":
            p50, p99 = m.values.get("tick_p50_s"), m.values.get("tick_p99_s")
            if isinstance(p50, (int, float)) and isinstance(p99, (int, float)):
                self.tick_p50_ms, self.tick_p99_ms = 1e3 * p50, 1e3 * p99

    def update_extrema(self) -> None:
        """Fold the latest states into the running minima (only while the scenario clock runs)."""
        if not self.states:
            return
        q = np.array(list(self.states.values()))
        if self.target is not None:
            self.mean_dist = float(np.mean(np.hypot(*(q - np.array(self.target)).T)))
        if not self.world_running:
            return
        self.min_sep = min(self.min_sep, pairwise_min(q))
        if self.obstacles:
            self.min_clear = min(self.min_clear, float(clearances(q, np.array(list(self.obstacles.values()))).min()))

    def line(self) -> str:
        phases = Counter(self.phases.values())
        phase_text = " ".join(f"{k}:{v}" for k, v in sorted(phases.items())) or "waiting for vehicles"
        clock = f"t={self.world_st:6.2f}/{self.scenario.run.duration_s:.1f}s" + ("" if self.world_running else
                                                                                  " (held)" if not self.world_started else " (done)")

        def m(x: float | None) -> str:
            return "-" if x is None or math.isinf(x) else f"{x:.3f}m"

        tick = "-" if self.tick_p50_ms is None else f"{self.tick_p50_ms:.2f}/{self.tick_p99_ms:.2f}ms"
        return (f"{clock} | {phase_text} | min sep {m(self.min_sep)} | min clear {m(self.min_clear)} | "
                f"mean dist {m(self.mean_dist)} | tick p50/p99 {tick}")
