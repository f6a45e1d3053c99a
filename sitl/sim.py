"""The stand-in's loop: N simulated vehicles, each its own MAVLink system on its own sockets (docs/sitl.md).

One thread, one epoll loop, and a fixed-rate tick that reads top to bottom: transport in,
protocol (setpoints into the fleet), faults, warm-up, fleet step, telemetry out. Per-vehicle Python
runs only for packets; every per-tick pass is vectorised over the fleet.

Clocks: the sim clock advances by wall time x ``speed_up`` per tick, but by at most three
tick periods, so an overloaded loop shows as a real-time factor below 1 rather than as
jumps. Every MAVLink time stamp and timeout is on the sim clock; added link latency is on
the wall clock.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from sitl.autopilot import Mode
from sitl.closest import ClosestApproach
from sitl.config import SitlConfig
from sitl.faults import Faults
from sitl.fleet import Fleet
from sitl.protocol import MavlinkProtocol, initial_params
from sitl.telemetry import Telemetry
from sitl.transport import Transport
from sitl.vehicles import Vehicles
from sitl.warmup import Warmup

__all__ = ["Simulator"]


class Simulator:
    """The fleet, its parts and its loop. ``open()``, then ``run()``; ``close()`` on every path.

    Parts: ``transport`` (sockets, link faults), ``protocol`` (what comes in), ``faults``,
    ``fleet`` (kinematics), ``telemetry`` (what goes out), sharing the plain per-vehicle
    data in ``vehicles``. Counters are in ``self.stats`` (a dict), per-vehicle rejected
    setpoints in ``self.rejected``. ``self.sim_now`` is the sim clock (s) and ``rtf()`` the
    real-time factor so far.
    """

    def __init__(self, cfg: SitlConfig) -> None:
        self.cfg = cfg
        self.n = cfg.count
        self.stats = {k: 0 for k in ("tx", "rx", "tx_dropped", "rx_dropped", "ignored_other_sysid", "rejected_setpoints",
                                     "setpoints", "commands", "bad_signature", "replayed", "too_old",
                                     "too_many_streams", "unknown_flags",
                                     "unsigned_rejected", "unsigned_accepted", "malformed", "send_errors",
                                     "ticks", "late_ticks")}
        v = self.vehicles = Vehicles.from_config(cfg)
        params, si = initial_params(cfg)
        self.fleet = Fleet(v.home, v.flavour, cfg.taus(), si)
        self.fleet.prime()
        self.transport = Transport(cfg, v.sysids, self.stats)
        self.telemetry = Telemetry(cfg, v, self.fleet, self.transport)
        self.faults = Faults(cfg.faults, v, self.fleet, self.transport, self.telemetry)
        self.warmup = Warmup(v, self.fleet, self.telemetry)
        self.protocol = MavlinkProtocol(v, self.fleet, self.transport, self.telemetry, params, self.faults.reboot,
                                        self.stats, cfg.tick_hz)
        self.transport.receiver = self.protocol
        self.closest = ClosestApproach(cfg.uav_ids)  # the truth a collision is judged on (sitl/closest.py)
        self._stop = False
        self._wall0 = 0.0

    # ------------------------------------------------------------------ what tests and people read
    @property
    def sim_now(self) -> float:
        """The sim clock, s."""
        return self.vehicles.now

    @property
    def sysids(self) -> list[int]:
        return self.vehicles.sysids

    @property
    def home_geo(self) -> np.ndarray:
        """(n, 3) home of each vehicle: lat deg, lon deg, alt m AMSL."""
        return self.vehicles.home_geo

    @property
    def param_values(self) -> list[dict[str, float]]:
        return self.protocol.param_values

    @property
    def rejected(self) -> np.ndarray:
        """(n,) rejected setpoints per vehicle."""
        return self.protocol.rejected

    @property
    def gcs_sock(self) -> list:
        return self.transport.gcs_sock

    def local_ports(self) -> list[int]:
        return self.transport.local_ports()

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Bind every vehicle's sockets."""
        self.transport.open()

    def close(self) -> None:
        """Close the sockets and the tlog."""
        self.transport.close()

    def stop(self) -> None:
        """Ask run() to return (safe from a signal handler or another thread)."""
        self._stop = True

    def rtf(self) -> float:
        """Sim time over wall time x speed_up since run() started (1.0 before)."""
        wall = time.monotonic() - self._wall0 if self._wall0 else 0.0
        return self.sim_now / (wall * self.cfg.speed_up) if wall > 0 else 1.0

    # ------------------------------------------------------------------ the loop
    def run(self, duration_s: float | None = None, on_tick: Callable[["Simulator"], None] | None = None) -> None:
        """Serve until stop() (or ``duration_s`` of wall time); ``on_tick`` runs after each tick."""
        assert self.transport.sel is not None, "open() first"
        period = 1.0 / self.cfg.tick_hz
        max_dt = 3.0 * period * self.cfg.speed_up
        wall0 = self._wall0 = time.monotonic()
        last = wall0
        next_tick = wall0
        transport, protocol, stats = self.transport, self.protocol, self.stats
        while not self._stop:
            now = time.monotonic()
            if duration_s is not None and now - wall0 >= duration_s:
                break
            events = transport.poll(now, next_tick)
            if events:
                transport.receive(events)  # -> protocol
            transport.flush_delayed()
            transport.flush()  # replies to what came in
            now = time.monotonic()
            if now >= next_tick:
                dt = min((now - last) * self.cfg.speed_up, max_dt)
                last = now
                protocol.apply_setpoints()  # at the sim time they arrived
                self.vehicles.now += dt
                self.step(dt)
                stats["ticks"] += 1
                next_tick += period
                if next_tick < now:  # overloaded: do not try to catch up in a burst
                    stats["late_ticks"] += 1
                    next_tick = now + period
                if on_tick is not None:
                    on_tick(self)

    def step(self, dt: float) -> None:
        """One tick of ``dt`` sim seconds ending at ``sim_now``: setpoints, faults, kinematics, telemetry out."""
        now = self.vehicles.now
        self.protocol.apply_setpoints()
        self.faults.update(now)
        self.warmup.update(now)
        events = self.fleet.step(now, dt)
        self.closest.update(self.fleet.pos, self.fleet.in_air(), now)
        self.telemetry.on_fleet_events(events, now)
        self.telemetry.send_due(now)
        self.transport.flush()

    # ------------------------------------------------------------------ status for people
    def status_lines(self) -> list[str]:
        """One line per vehicle: id, sysid, flavour, its port and its destination, home."""
        lines = []
        ports = self.local_ports()
        t = self.transport
        for i in range(self.n):
            g = self.home_geo[i]
            gcs = f" gcs {t.gcs_sock[i].getsockname()[1]}->{self.cfg.gcs_port}" if t.gcs_sock[i] else ""
            udp = f"udp {ports[i]}->{t.api_dest[i][0]}:{t.api_dest[i][1]}" if t.api_dest[i] else "no udp"
            tcp = f" tcp {t.tcp_port_base + 10 * i}" if t.tcp_port_base else ""
            lines.append(f"uav {self.cfg.uav_ids[i]:>4} sysid {self.sysids[i]:>3} {self.cfg.flavours[i]:<9} "
                         f"{udp}{tcp}{gcs} "
                         f"home {g[0]:.7f},{g[1]:.7f},{g[2]:.1f}")
        return lines

    def summary(self) -> str:
        """One line: sim time, RTF, armed / in-air / external counts, packets, setpoints, late ticks, and the
        closest approach of two airborne vehicles so far (their true positions)."""
        f = self.fleet
        ext = int(np.count_nonzero(f.mode == Mode.EXTERNAL))
        return (f"t={self.sim_now:7.1f}s rtf={self.rtf():.3f} armed {int(f.armed.sum())}/{self.n} "
                f"in-air {int(f.in_air().sum())} ext {ext} rx {self.stats['rx']} tx {self.stats['tx']} "
                f"setpoints {self.stats['setpoints']} rejected {self.stats['rejected_setpoints']} "
                f"late-ticks {self.stats['late_ticks']} malformed {self.stats['malformed']} {self.closest.text()}"
                + (self._signing_summary() if self.cfg.signing_key else ""))

    def _signing_summary(self) -> str:
        st = self.stats
        return (f" signed: unsigned-rejected {st['unsigned_rejected']} unsigned-accepted {st['unsigned_accepted']} "
                f"bad-signature {st['bad_signature']} replayed {st['replayed']} too-old {st['too_old']} "
                f"too-many-streams {st['too_many_streams']}")
