"""The vehicles to bridge: ``VehicleSpec`` and the scenario's list of them. See docs/bridge.md (Vehicles and URLs)."""

from __future__ import annotations

from dataclasses import dataclass

from adapters.urls import LinkUrl, default_url, parse_url

__all__ = ["VehicleSpec", "vehicles_from_scenario"]


@dataclass(frozen=True)
class VehicleSpec:
    """One bridged vehicle: UAV id, swarm index, link, back end, and its flight altitude above the origin."""

    uav_id: int
    index: int
    url: LinkUrl
    backend: str = "pymavlink"
    sysid: int | None = None
    signing_key: bytes | None = None
    altitude_m: float = 10.0
    autopilot: str | None = None


def vehicles_from_scenario(scenario, extra: list[tuple[int, str]] | None = None, backend: str | None = None) -> list[VehicleSpec]:
    """The vehicles to bridge: the scenario's UAVs on their default URLs, ``[[vehicles.entries]]``
    overriding by id, then ``extra`` (``--vehicle ID=URL``) overriding or adding by id."""
    v = scenario.vehicles
    ids = scenario.uav_ids()
    alts = list(scenario.altitudes())
    entries = {e.id: e for e in v.entries}
    extra_map = dict(extra or [])
    all_ids = list(ids) + [i for i in list(entries) + list(extra_map) if i not in ids]
    all_ids = list(dict.fromkeys(all_ids))
    specs = []
    for uid in all_ids:
        index = uid - scenario.swarm.id_base
        e = entries.get(uid)
        url = default_url(v.host, v.port_base, index) if 0 <= index else None
        if e is not None and e.url:
            url = parse_url(e.url)
        if uid in extra_map:
            url = parse_url(extra_map[uid])
        if url is None:
            raise ValueError(f"vehicle {uid}: no URL (give one with --vehicle {uid}=URL)")
        key_hex = (e.signing_key if e and e.signing_key else None) or v.signing_key
        alt = alts[index] if 0 <= index < len(alts) else scenario.swarm.altitude_m + scenario.swarm.altitude_step_m * max(index, 0)
        specs.append(VehicleSpec(
            uav_id=uid, index=index, url=url,
            backend=backend or (e.backend if e and e.backend else None) or scenario.bridge.backend,
            sysid=e.sysid if e else None,
            signing_key=bytes.fromhex(key_hex) if key_hex else None,
            altitude_m=float(alt),
            autopilot=(e.autopilot if e else None) or v.autopilot,
        ))
    return specs
