"""The daemon's log-once transitions: a UAV going stale, dropped or back, an obstacle expiring, a hold.

One line when a thing changes, none while it stays so (a summary line when many UAVs
change in one tick). What each transition means is in docs/daemon.md.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection

import numpy as np

from guidance.daemon.freshness import GHOST_S
from guidance.daemon.shards import format_uav_spec

__all__ = ["Transitions"]

log = logging.getLogger("guidance.daemon")

_MAX_LINES = 10  # per-UAV log lines per tick before a summary line replaces them


class Transitions:
    """What the last tick saw, to log each change once.

    stale_s:           the UAV state timeout (s), quoted in the lines.
    obstacle_expiry_s: the obstacle timeout (s), quoted in the lines.
    alive_uavs:        the last key chunks of present ``alive/uav`` tokens (read, not owned).
    liveliness_text:   a UAV id to a sentence about its link token.
    """

    def __init__(self, stale_s: float, obstacle_expiry_s: float, alive_uavs: Collection[str],
                 liveliness_text: Callable[[int], str]) -> None:
        self.stale_s = stale_s
        self.obstacle_expiry_s = obstacle_expiry_s
        self.alive_uavs = alive_uavs
        self.liveliness_text = liveliness_text
        self.extrapolating: set[int] = set()
        self.dropped_uavs: set[int] = set()
        self.expired_obstacles: set[str] = set()
        self.hold_reason = ""

    def states(self, ids: np.ndarray, age: np.ndarray, extrap: np.ndarray, usable: np.ndarray) -> None:
        """Log UAVs (ids (N,), age (N,) s) newly dead-reckoned, newly dropped, or fresh again."""
        extrap_now = set(ids[extrap].tolist())
        dropped_now = set(ids[~usable].tolist())
        if not (extrap_now or dropped_now or self.extrapolating or self.dropped_uavs):
            return  # the usual tick: nothing stale now or before
        by_id = dict(zip(ids.tolist(), age.tolist()))
        # One line per UAV while few change at once; a summary line when many do (at 10,000
        # UAVs a per-UAV line each would stall the tick).
        newly = sorted(extrap_now - self.extrapolating - self.dropped_uavs)
        if len(newly) > _MAX_LINES:
            log.warning("%d UAVs (%s): state older than stale_s %g s: extrapolating from their last velocity",
                        len(newly), format_uav_spec(newly)[:400], self.stale_s)
        else:
            for uav in newly:
                log.warning("UAV %d: state %.2f s old (> stale_s %g s): extrapolating from its last velocity",
                            uav, by_id[uav], self.stale_s)
        lost = sorted(dropped_now - self.dropped_uavs)
        if len(lost) > _MAX_LINES:
            alive = sum(1 for u in lost if str(u) in self.alive_uavs)
            log.error("%d UAVs (%s): no state for over 2 x stale_s: DROPPED, no longer guided; kept for %g s as "
                      "stationary neighbours where last estimated; %d of them still have their link token", len(lost),
                      format_uav_spec(lost)[:400], GHOST_S, alive)
        else:
            for uav in lost:
                log.error("UAV %d: no state for %.2f s (> 2 x stale_s): DROPPED, no longer guided; kept for %g s as "
                          "a stationary neighbour where last estimated; %s", uav, by_id[uav], GHOST_S,
                          self.liveliness_text(uav))
        back = sorted((self.extrapolating | self.dropped_uavs) - extrap_now - dropped_now)
        if len(back) > _MAX_LINES:
            log.info("%d UAVs (%s): fresh state again", len(back), format_uav_spec(back)[:400])
        else:
            for uav in back:
                log.info("UAV %d: fresh state again", uav)
        self.extrapolating, self.dropped_uavs = extrap_now, dropped_now

    def obstacle_expired(self, name: str, age: float) -> None:
        """Log an obstacle silent for ``age`` s, past the expiry, as it is removed."""
        self.expired_obstacles.add(name)
        log.warning("obstacle %r: silent for %.2f s (> obstacle_expiry_s %g s): removed from the computation",
                    name, age, self.obstacle_expiry_s)

    def obstacle_heard(self, name: str) -> None:
        """Log an obstacle heard again after it expired (nothing otherwise)."""
        if name in self.expired_obstacles:
            self.expired_obstacles.discard(name)
            log.info("obstacle %r: heard again", name)

    def hold(self, reason: str) -> None:
        """Log the start ('' before, a reason now) and the end of a hold of every UAV."""
        if reason and not self.hold_reason:
            log.warning("holding every UAV at zero velocity: %s", reason)
        elif not reason and self.hold_reason:
            log.info("target fresh again: guidance resumed")
        self.hold_reason = reason
