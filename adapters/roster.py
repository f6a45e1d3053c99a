"""The vehicles to bridge: ``VehicleSpec`` and the scenario's list of them. See docs/bridge.md (Vehicles and URLs).

``[vehicles] url`` is a template for vehicle index i (0-based): integer arithmetic of ``i``
in braces, e.g. ``"udpin:127.0.0.1:{14540+i}"`` (PX4 SITL) or ``"tcp:127.0.0.1:{5760+10*i}"``
(ArduPilot SITL). It is evaluated with :mod:`ast`, never ``eval``: only ``+ - * // %``,
unary minus, parentheses, integer literals and ``i``.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass

from adapters.urls import LinkUrl, default_url, parse_url
from guidance.contracts.scenario import ScenarioError

__all__ = ["TemplateError", "VehicleSpec", "expand_url", "unsignable", "url_template_error", "vehicles_from_scenario"]

_FIELD = re.compile(r"\{([^{}]*)\}")
_OPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
        ast.FloorDiv: lambda a, b: a // b, ast.Mod: lambda a, b: a % b}
_EXPECTED = ("expected a MAVLink URL with integer arithmetic of the vehicle index i in braces, "
             "e.g. \"udpin:127.0.0.1:{14540+i}\" or \"tcp:127.0.0.1:{5760+10*i}\" (+ - * // %, integers, i)")


class TemplateError(ValueError):
    """A ``[vehicles] url`` template that cannot be expanded; the message says why."""


def _value(node: ast.AST, i: int) -> int:
    if isinstance(node, ast.Expression):
        return _value(node.body, i)
    if isinstance(node, ast.Constant) and type(node.value) is int:
        return node.value
    if isinstance(node, ast.Name) and node.id == "i":
        return i
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _value(node.operand, i)
        return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
        a, b = _value(node.left, i), _value(node.right, i)
        if isinstance(node.op, (ast.FloorDiv, ast.Mod)) and b == 0:
            raise TemplateError("division by zero")
        return _OPS[type(node.op)](a, b)
    what = node.id if isinstance(node, ast.Name) else type(node).__name__
    raise TemplateError(f"{what!r} is not allowed")


def expand_url(template: str, i: int) -> str:
    """The URL of vehicle index ``i`` (0-based) from a template; :class:`TemplateError` if it is bad.

    A template without braces is one URL for every vehicle (the caller decides whether that is right).
    """
    if template.count("{") != template.count("}"):
        raise TemplateError("unbalanced braces")

    def field(m: re.Match) -> str:
        text = m.group(1).strip()
        try:
            tree = ast.parse(text, mode="eval")
        except SyntaxError:
            raise TemplateError(f"{{{m.group(1)}}} is not an expression") from None
        return str(_value(tree, i))

    url = _FIELD.sub(field, template)
    try:
        parse_url(url)
    except ValueError as exc:
        raise TemplateError(f"vehicle index {i} gives {url!r}, which is not a MAVLink URL ({exc})") from None
    return url


def url_template_error(template: str, count: int) -> str | None:
    """Why ``template`` does not give ``count`` distinct URLs (None if it does)."""
    try:
        urls = [expand_url(template, i) for i in range(count)]
    except TemplateError as exc:
        return str(exc)
    if len(set(urls)) < len(urls):
        return f"vehicles get the same URL ({urls[0]!r} ...): use i in braces"
    return None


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


def vehicles_from_scenario(scenario, extra: list[tuple[int, str]] | None = None, backend: str | None = None,
                           signing_key: bytes | None = None) -> list[VehicleSpec]:
    """The vehicles to bridge: the scenario's UAVs on their default URLs (``[vehicles] url``, else
    the PX4 scheme ``udpin:HOST:{port_base+i}``), ``[[vehicles.entries]]`` overriding by id, then
    ``extra`` (``--vehicle ID=URL``) overriding or adding by id. ``signing_key`` (``--signing-key``)
    signs every link, over the scenario's keys.

    Raises ScenarioError, naming the scenario file and ``vehicles.url``, for a bad template, and
    for a signed vehicle on the MAVSDK back end (``unsignable``).
    """
    v = scenario.vehicles
    template = v.url
    where = scenario.path or scenario.name
    if template:
        why = url_template_error(template, scenario.count)
        if why:
            raise ScenarioError(f"{where}: vehicles.url: {template!r}: {why}; {_EXPECTED}")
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
        url = None
        if 0 <= index:
            try:
                url = parse_url(expand_url(template, index)) if template else default_url(v.host, v.port_base, index)
            except TemplateError as exc:
                raise ScenarioError(f"{where}: vehicles.url: {template!r} for UAV {uid}: {exc}; {_EXPECTED}") from None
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
            signing_key=signing_key or (bytes.fromhex(key_hex) if key_hex else None),
            altitude_m=float(alt),
            autopilot=(e.autopilot if e else None) or v.autopilot,
        ))
    why = unsignable(specs)
    if why:
        raise ScenarioError(f"{where}: {why}")
    return specs


def unsignable(specs: list[VehicleSpec]) -> str | None:
    """Why these vehicles cannot be bridged as configured: a signing key on the MAVSDK back end; else None.

    MAVSDK has no MAVLink 2 signing (its maintainers: mavlink/MAVSDK#1060, "not planned"; the
    bundled libcmavsdk has no signing symbol), so a signed link must use pymavlink.
    """
    signed = [s.uav_id for s in specs if s.signing_key and s.backend == "mavsdk"]
    if not signed:
        return None
    ids = ",".join(map(str, signed))
    return (f"UAV {ids}: MAVLink 2 signing with the MAVSDK back end: MAVSDK cannot sign; "
            "use --backend pymavlink (the default) on signed links")
