"""The bridge's loop: many ``VehicleBridge``s in one thread, their links in one selector, one tick, metrics.

A selector wakes the loop when a link has data or a fresh setpoint arrived on Zenoh; a fresh
setpoint for a ``flying`` vehicle is forwarded at once (``VehicleBridge.forward``), and a
fixed-rate tick (``rates.setpoint_hz``) steps every vehicle. See docs/bridge.md.
"""

from __future__ import annotations

import logging
import os
import selectors
import threading
import time
from collections import Counter

from adapters.links import Link, make_link
from adapters.roster import VehicleSpec
from adapters.vehicle import VehicleBridge
from adapters.zenoh_io import SetpointIn, ZenohIO
from guidance.daemon.freshness import QueueLateness
from guidance.daemon.ingest import LATE_COUNT_S

__all__ = ["Bridge"]

log = logging.getLogger("adapters.bridge")


class Bridge:
    """Many vehicles in one thread: a selector for their links and a fixed-rate tick."""

    def __init__(self, scenario, specs: list[VehicleSpec], session, *, name: str | None = None,
                 quiet_streams: bool = False, batch_states: bool = False) -> None:
        """quiet_streams: ask pymavlink-linked vehicles to stop the streams the bridge never reads
        (``adapters.links.pymavlink_link.QUIET_STREAMS``: LOCAL_POSITION_NED, ATTITUDE).
        batch_states: publish the states each pass of the loop received as one ``StateBatch`` on
        ``states/bridge-{name}`` instead of one sample per UAV (large swarms)."""
        self.scenario = scenario
        self.period = 1.0 / scenario.rates.setpoint_hz
        self.name = name or f"pid{os.getpid()}"
        self.io = ZenohIO(session, scenario.prefix, [s.uav_id for s in specs],
                          max_speed_mps=scenario.kinematics.speed_max_mps,  # absurd: 1.5 x the vehicle's limit
                          state_batch_source=f"bridge-{self.name}" if batch_states else None)

        def link(s: VehicleSpec) -> Link:
            kw = dict(sysid=s.sysid, signing_key=s.signing_key, telemetry_hz=scenario.rates.telemetry_hz)
            if quiet_streams and s.backend == "pymavlink":
                from adapters.links.pymavlink_link import QUIET_STREAMS

                kw["quiet_streams"] = QUIET_STREAMS
            return make_link(s.backend, s.url, **kw)

        self.vehicles = [VehicleBridge(s, link(s), scenario, self.io) for s in specs]
        self.by_id = {v.id: v for v in self.vehicles}
        self.ticks = 0
        self.overruns = 0
        self.tick_time_max = 0.0
        self.wakeups = 0
        # Zenoh receipt -> MAVLink sent, per forwarded setpoint, since the last metrics (for the metrics)
        self._fwd_delay: list[float] = []
        # Setpoints a queue held back (a healed partition delivers them in a burst) are judged by
        # their age, not as fresh: the daemon's rule (guidance.daemon.freshness.QueueLateness).
        self._lateness = QueueLateness()
        self._judged: dict[int, SetpointIn] = {}
        self.setpoints_late = 0

    def run(self, stop: threading.Event, duration_s: float | None = None) -> int:
        """Run until ``stop`` is set (then stop every vehicle in a controlled way) or ``duration_s`` passes."""
        sel = selectors.DefaultSelector()
        sel.register(self.io.wake_fd(), selectors.EVENT_READ, None)  # data None: fresh setpoints
        registered: dict[VehicleBridge, int] = {}
        t0 = time.monotonic()
        cpu0 = time.process_time()
        next_tick = t0
        next_metrics = t0 + 5.0
        win = (t0, cpu0, 0)
        stopping = False
        try:
            while True:
                if not stopping and (stop.is_set() or (duration_s is not None and time.monotonic() - t0 > duration_s)):
                    stopping = True
                    log.info("stopping %d vehicles (end action %s)", len(self.vehicles), self.scenario.bridge.end_action)
                    for v in self.vehicles:
                        v.request_stop()
                if stopping and all(v.done for v in self.vehicles):
                    break
                timeout = max(0.0, next_tick - time.monotonic())
                io = self.io
                ready = sel.select(timeout)
                # Setpoints before telemetry: forward what is fresh first, and again between links (a
                # pump parses and publishes a vehicle's telemetry, tens of us each, with many ready at once).
                if io.fresh_pending() or any(key.data is None for key, _ in ready):  # (a late wake-up byte is drained)
                    self._forward_fresh()
                for key, _ in ready:
                    if key.data is not None:
                        key.data.link.pump()
                        if io.fresh_pending():
                            self._forward_fresh()
                io.flush_states()  # with batched states: what this pass received, in one sample
                now = time.monotonic()
                if now < next_tick:
                    continue
                for v in self.vehicles:
                    if io.fresh_pending():  # a long tick (many vehicles) must not hold fresh setpoints back
                        self._forward_fresh()
                    v.link.pump()
                    self._judge(v.id)
                    v.tick(now)
                    fd = v.link.fileno()
                    if registered.get(v) != fd:
                        if v in registered:
                            try:
                                sel.unregister(registered.pop(v))
                            except (KeyError, ValueError, OSError):
                                pass
                        if fd is not None:
                            sel.register(fd, selectors.EVENT_READ, v)
                            registered[v] = fd
                io.flush_states()
                elapsed = time.monotonic() - now
                self.tick_time_max = max(self.tick_time_max, elapsed)
                self.ticks += 1
                next_tick += self.period
                if next_tick < time.monotonic():
                    self.overruns += 1
                    next_tick = time.monotonic() + self.period
                if now >= next_metrics:
                    win = self._metrics(win)
                    next_metrics = now + 5.0
        finally:
            self._metrics(win, final=True, t0=t0, cpu0=cpu0)
            sel.close()
            for v in self.vehicles:
                v.link.close()
            self.io.close()
        return 1 if any(v.lc.phase == "error" for v in self.vehicles) else 0

    def _forward_fresh(self) -> None:
        """Send the fresh setpoints now (this thread owns the links; Zenoh's threads only noted the ids)."""
        self.wakeups += 1
        now = time.monotonic()
        by_id, setpoints, sent_rx = self.by_id, self.io.setpoints, []
        for uid in sorted(self.io.take_fresh()):  # ascending ids: the order the daemon computed them in
            v = by_id.get(uid)
            sp = self._judge(uid)
            if sp is not None and now - sp.rx > self.scenario.bridge.stale_s:
                continue  # delivered late: not a fresh setpoint, whatever its receipt time
            if v is not None and v.forward(now):
                sp = setpoints.get(uid)
                if sp is not None:
                    sent_rx.append(sp.received)  # the receipt itself, not rx less a queue's lateness
        if sent_rx:
            done = time.monotonic()
            delays = self._fwd_delay
            if len(delays) < 200_000:  # bounded between metrics
                delays.extend(done - rx for rx in sent_rx)

    def _judge(self, uid: int) -> SetpointIn | None:
        """The UAV's latest setpoint, its receipt time (monotonic s) less what a queue held it back; once per sample."""
        sp = self.io.setpoints.get(uid)
        if sp is None or self._judged.get(uid) is sp:
            return sp
        self._judged[uid] = sp
        late = self._lateness.lateness(uid, sp.rx, sp.t)
        if late > 0.0:
            sp.rx -= late
            if late > LATE_COUNT_S:
                self.setpoints_late += 1
        return sp

    def _mavlink_in(self) -> dict[str, int]:
        """The links' incoming packet counts, summed (``PymavlinkLink.in_counts``; other back ends have none)."""
        total: Counter[str] = Counter()
        for v in self.vehicles:
            counts = getattr(v.link, "in_counts", None)
            if counts is not None:
                total.update(counts())
        return dict(total)

    def _metrics(self, win, final: bool = False, t0: float = 0.0, cpu0: float = 0.0):
        now, cpu = time.monotonic(), time.process_time()
        sent = sum(v.link.setpoints_sent for v in self.vehicles)
        w0, c0, s0 = (t0, cpu0, 0) if final else win
        dt = max(now - w0, 1e-9)
        n = max(len(self.vehicles), 1)
        values = {
            "vehicles": len(self.vehicles),
            "cpu_pct": round(100.0 * (cpu - c0) / dt, 2),
            "cpu_pct_per_vehicle": round(100.0 * (cpu - c0) / dt / n, 3),
            "setpoint_hz_per_vehicle": round((sent - s0) / dt / n, 2),
            "setpoints_sent": sent,
            "setpoints_forwarded": sum(v.forwarded for v in self.vehicles),  # at once, on arrival
            "setpoints_resent": sum(v.resent for v in self.vehicles),  # by the tick
            "ticks": self.ticks,
            "overruns": self.overruns,
            "tick_ms_max": round(1000 * self.tick_time_max, 3),
            "setpoints_received": self.io.received,
            "setpoints_late": self.setpoints_late,
            "drops": dict(self.io.drops),
            "phases": dict(Counter(v.lc.phase for v in self.vehicles)),
            "mavlink_in": self._mavlink_in(),
        }
        if self._fwd_delay:  # Zenoh receipt to the setpoint's sendto (ms), forwarded ones since the last metrics
            d = sorted(self._fwd_delay)
            for q in (50, 99, 100):
                values[f"forward_delay_ms_{'max' if q == 100 else f'p{q}'}"] = round(1000.0 * d[min(len(d) - 1, int(q / 100.0 * len(d)))], 3)
        self._fwd_delay = []
        self.io.publish_metrics(self.name, values)
        (log.info if final else log.debug)("metrics: %s", values)
        return (now, cpu, sent)
