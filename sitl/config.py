"""The stand-in's configuration: one ``SitlConfig``, resolved from a scenario and overrides (docs/sitl.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from guidance.contracts.frames import GeoOrigin
from guidance.contracts.mavcodec import parse_signing_key
from guidance.contracts.scenario import FLAVOUR_KINEMATICS, Scenario, ScenarioError, SitlFault
from sitl.autopilot import FLAVOURS

__all__ = ["SitlConfig", "parse_key", "sysid_for"]


def sysid_for(sysid_base: int, i: int) -> int:
    """System id of vehicle i: sysid_base + i, wrapped into 1..255 (0 is broadcast)."""
    return (sysid_base - 1 + i) % 255 + 1


def parse_key(text: str, where: str = "signing key") -> bytes:
    """A MAVLink 2 signing key from 64 hex characters; ScenarioError naming ``where`` otherwise."""
    try:
        return parse_signing_key(text)
    except ValueError as exc:
        raise ScenarioError(f"{where}: signing key: {exc}") from None


@dataclass
class SitlConfig:
    """Everything the simulator needs, resolved from a scenario and command-line overrides."""

    count: int
    uav_ids: list[int]
    homes: np.ndarray  # (n, 2) swarm frame, m
    origin: GeoOrigin
    flavours: list[str]
    host: str = "127.0.0.1"
    port_base: int = 14540
    sysid_base: int = 1
    gcs_port: int = 0
    speed_up: float = 1.0
    tick_hz: float = 100.0
    rates_hz: dict[str, float] = field(default_factory=dict)
    signing_key: bytes | None = None
    loss_up: float = 0.0
    loss_down: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0
    faults: list[SitlFault] = field(default_factory=list)
    tlog: str | None = None
    tau_s: float | None = None  # velocity time constant, s; None: each vehicle's flavour's (FLAVOUR_KINEMATICS)
    accel_max: float | None = None  # horizontal acceleration limit, m/s^2; None: the flavour's
    speed_max: float = 12.0
    warmup_s: float | None = None  # arm-ready after boot, sim s; None: the flavour's; also caps fix_s
    fix_s: float | None = None  # GPS fix / EKF origin / home after boot, sim s; None: the flavour's
    rc_mode_s: float | None = None  # ArduPilot RC mode selection after boot, sim s; None: the flavour's
    tcp_port_base: int = 0  # vehicle i also serves MAVLink on TCP tcp_port_base + 10 i (ArduPilot SITL's scheme); 0: none

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> "SitlConfig":
        """The scenario's values, then any non-None override (same names as the fields).

        Two overrides are inputs rather than fields: ``autopilot`` (the flavour of every
        vehicle) and ``signing_key`` as hex text (bytes are taken as they are). ``rates_hz``
        changes the streams it names; the others keep the scenario's rates. Raises
        ScenarioError, naming the scenario file, for values out of range.
        """
        where = scenario.path or scenario.name
        v, s = scenario.vehicles, scenario.sitl
        ids = scenario.uav_ids()
        given = {k: val for k, val in overrides.items() if val is not None}
        unknown = set(given) - set(cls.__dataclass_fields__) - {"autopilot"}
        if unknown:
            raise TypeError(f"SitlConfig has no field {sorted(unknown)[0]!r}")
        entry = {e.id: e.autopilot for e in v.entries if e.autopilot}
        flavour_all = given.pop("autopilot", None)
        tele = scenario.rates.telemetry_hz
        key = given.pop("signing_key", None) or v.signing_key
        values = {
            "count": scenario.count,
            "uav_ids": ids,
            "homes": scenario.initial_positions(),
            "origin": GeoOrigin.from_scenario(scenario),
            "flavours": [flavour_all or entry.get(uid, v.autopilot) for uid in ids],
            "host": v.host,
            "port_base": v.port_base,
            "sysid_base": v.sysid_base,
            "gcs_port": v.gcs_port,
            "speed_up": s.speed_up,
            "tick_hz": s.tick_hz,
            "rates_hz": {
                "heartbeat": s.heartbeat_hz,
                "global_position_int": tele if s.position_hz is None else s.position_hz,
                "local_position_ned": tele if s.position_hz is None else s.position_hz,
                "attitude": tele if s.attitude_hz is None else s.attitude_hz,
                "sys_status": s.status_hz,
                "extended_sys_state": s.status_hz,
                "gps_raw_int": s.gps_hz,
                "home_position": s.home_hz,
            },
            "signing_key": (key if isinstance(key, bytes) else parse_key(key, where)) if key else None,
            "loss_up": s.loss_up,
            "loss_down": s.loss_down,
            "latency_s": s.latency_ms / 1000.0,
            "jitter_s": s.jitter_ms / 1000.0,
            "seed": s.seed,
            "faults": list(s.faults),
            "tau_s": scenario.kinematics.tau_s,
            "accel_max": scenario.kinematics.accel_max_mps2,
            "speed_max": scenario.kinematics.speed_max_mps,
            "warmup_s": s.warmup_s,
            "fix_s": s.fix_s,
            "rc_mode_s": s.rc_mode_s,
        }
        if "rates_hz" in given:  # the streams named; the others keep the scenario's rates
            given["rates_hz"] = {**values["rates_hz"], **given["rates_hz"]}
        values.update(given)
        cfg = cls(**values)
        cfg._check(scenario)
        return cfg

    def _per_vehicle(self, value: float | None, default) -> np.ndarray:
        """(count,) ``value`` for every vehicle, or each vehicle's flavour ``default(flavour name)``."""
        if value is not None:
            return np.full(self.count, float(value))
        return np.array([float(default(f)) for f in self.flavours[:self.count]])

    def taus(self) -> np.ndarray:
        """(count,) velocity time constant of each vehicle, s."""
        return self._per_vehicle(self.tau_s, lambda f: FLAVOUR_KINEMATICS[f][0])

    def accels(self) -> np.ndarray:
        """(count,) horizontal acceleration limit of each vehicle, m/s^2."""
        return self._per_vehicle(self.accel_max, lambda f: FLAVOUR_KINEMATICS[f][1])

    def start_up(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(fix_s, warmup_s, rc_mode_s) of each vehicle, sim s after boot; fix and RC mode never after arm-ready.

        A vehicle cannot be ready to arm before its GPS fix, and real ArduCopter's RC mode
        selection comes seconds after boot, long before it can arm; a short ``warmup_s`` keeps
        that order. PX4 has no RC-selected mode (inf).
        """
        warm = self._per_vehicle(self.warmup_s, lambda f: FLAVOURS[f].warmup_s)
        fix = np.minimum(self._per_vehicle(self.fix_s, lambda f: FLAVOURS[f].fix_s), warm)
        rc = self._per_vehicle(self.rc_mode_s, lambda f: FLAVOURS[f].rc_mode_s)
        rc = np.where(np.isfinite([FLAVOURS[f].rc_mode_s for f in self.flavours[:self.count]]), np.minimum(rc, warm),
                      np.inf)
        return fix, warm, rc

    def _check(self, scenario: Scenario) -> None:
        """ScenarioError, naming the scenario file, for a value the stand-in cannot run with."""
        where = scenario.path or scenario.name
        for name in ("port_base", "tcp_port_base"):  # 0: that link is off
            if getattr(self, name) < 0:
                raise ScenarioError(f"{where}: --{name.replace('_', '-')} {getattr(self, name)}: expected a port, "
                                    "0 (off) to 65535")
        if self.port_base + self.count - 1 > 65535:
            raise ScenarioError(f"{where}: port_base {self.port_base} + {self.count} vehicles runs past port 65535")
        known = set(self.uav_ids)
        for f in self.faults:
            bad = [x for x in f.ids if x not in known]
            if bad:
                raise ScenarioError(f"{where}: sitl.faults: UAV ids {bad} are not in the swarm "
                                    f"(ids {self.uav_ids[0]}..{self.uav_ids[-1]})")
        for name, low in (("warmup_s", 0.0), ("fix_s", 0.0), ("rc_mode_s", 0.0), ("tau_s", None), ("accel_max", None)):
            val = getattr(self, name)
            if val is not None and not (val >= low if low is not None else val > 0):
                raise ScenarioError(f"{where}: --{name.replace('_', '-')} must be {'>= 0' if low is not None else '> 0'}, "
                                    f"got {val}")
        if self.tcp_port_base and self.tcp_port_base + 10 * (self.count - 1) > 65535:
            raise ScenarioError(f"{where}: --tcp-port-base {self.tcp_port_base} + 10 x {self.count - 1} runs past port 65535")
        if self.sysid_base < 1 or self.sysid_base > 255:
            raise ScenarioError(f"{scenario.path}: --sysid-base must be 1..255, got {self.sysid_base}")
        for name in ("loss_up", "loss_down"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScenarioError(f"{scenario.path}: --{name.replace('_', '-')} must be in [0, 1]")
