"""The stand-in's configuration: one ``SitlConfig``, resolved from a scenario and overrides (docs/sitl.md)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from guidance.contracts.frames import GeoOrigin
from guidance.contracts.scenario import Scenario, ScenarioError, SitlFault

__all__ = ["SitlConfig", "parse_key", "sysid_for"]


def sysid_for(sysid_base: int, i: int) -> int:
    """System id of vehicle i: sysid_base + i, wrapped into 1..255 (0 is broadcast)."""
    return (sysid_base - 1 + i) % 255 + 1


def parse_key(text: str, where: str = "signing key") -> bytes:
    """A MAVLink 2 signing key from 64 hex characters; ScenarioError naming ``where`` otherwise."""
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ScenarioError(f"{where}: signing key: expected 64 hex characters (32 bytes)")
    return key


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
    tau_s: float = 0.3
    accel_max: float = 4.0
    speed_max: float = 12.0

    @classmethod
    def from_scenario(cls, scenario: Scenario, **overrides: object) -> "SitlConfig":
        """The scenario's values, then any non-None override (same names as the fields).

        Two overrides are inputs rather than fields: ``autopilot`` (the flavour of every
        vehicle) and ``signing_key`` as hex text (bytes are taken as they are). Raises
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
        }
        values.update(given)
        cfg = cls(**values)
        cfg._check(scenario)
        return cfg

    def _check(self, scenario: Scenario) -> None:
        """ScenarioError, naming the scenario file, for a value the stand-in cannot run with."""
        where = scenario.path or scenario.name
        if self.port_base + self.count - 1 > 65535:
            raise ScenarioError(f"{where}: port_base {self.port_base} + {self.count} vehicles runs past port 65535")
        known = set(self.uav_ids)
        for f in self.faults:
            bad = [x for x in f.ids if x not in known]
            if bad:
                raise ScenarioError(f"{where}: sitl.faults: UAV ids {bad} are not in the swarm "
                                    f"(ids {self.uav_ids[0]}..{self.uav_ids[-1]})")
        if self.sysid_base < 1 or self.sysid_base > 255:
            raise ScenarioError(f"{scenario.path}: --sysid-base must be 1..255, got {self.sysid_base}")
        for name in ("loss_up", "loss_down"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScenarioError(f"{scenario.path}: --{name.replace('_', '-')} must be in [0, 1]")
