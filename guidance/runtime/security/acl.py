"""The router's access control for the secure profile: default deny, one allow-list per part.

Identities are certificate common names (and, with user/password on, the same user name; both
must match). The ``router`` subject is the certificate alone: user/password is one-way (only the
router that dials sends credentials), so the router that dialled never learns a user name on that
link, and a subject that asked for one would drop everything arriving from the other router. What each role may put, declare or answer, under every prefix
(docs/architecture.md, Zenoh key space)::

    daemon   put setpoint/**, setpoints/**, inputs/**, metrics/guidance/**; token alive/guidance/**;
             queryable and replies claim/guidance/**
    bridge   put state/**, states/**, status/**, metrics/bridge/**; token alive/uav/**
    world    put target, obstacle/**, world          (the stand-in's world publisher)
    replay   put target, obstacle/**, world          (a replay of the world only)
    record   nothing: subscribes to everything
    view     nothing: subscribes (up's own session, the live view)
    router   all of the above (a link from another router carries its own parts' traffic)

Everyone may subscribe, query and watch liveliness under the prefixes, and receive. A deny-list
would leak (a wildcard put ``swarm/**`` was measured to reach a setpoint subscriber through a
deny rule on ``swarm/**/setpoint/**``), so nothing is allowed that is not listed.
"""

from __future__ import annotations

import re

__all__ = ["ROLES", "ROUTER", "access_control", "role_of"]

ROUTER = "router"
# role -> {zenoh ACL message kinds: key suffixes under a prefix}
ROLES: dict[str, dict[tuple[str, ...], tuple[str, ...]]] = {
    "daemon": {("put", "delete"): ("setpoint/**", "setpoints/**", "inputs/**", "metrics/guidance/**"),
               ("liveliness_token",): ("alive/guidance/**",),
               ("declare_queryable", "reply"): ("claim/guidance/**",)},
    "bridge": {("put", "delete"): ("state/**", "states/**", "status/**", "metrics/bridge/**"),
               ("liveliness_token",): ("alive/uav/**",)},
    "world": {("put", "delete"): ("target", "obstacle/**", "world")},
    "replay": {("put", "delete"): ("target", "obstacle/**", "world")},
    "record": {},
    "view": {},
}
_OBSERVE = ("declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query")
_ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
_PART = re.compile(r"[a-z][a-z0-9_]*(-[A-Za-z0-9_]+)*")


def role_of(part: str) -> str:
    """The role of a part name: the role itself, or ``ROLE-SUFFIX`` (``bridge-a``, ``daemon-2``)."""
    if part == ROUTER:
        return ROUTER
    role = part.split("-", 1)[0]
    if not _PART.fullmatch(part) or role not in ROLES:
        raise ValueError(f"part {part!r}: expected one of {', '.join(ROLES)}, optionally with a -SUFFIX "
                         "(e.g. bridge-a)")
    return role


def _grants(role: str) -> dict[tuple[str, ...], tuple[str, ...]]:
    if role != ROUTER:
        return ROLES[role]
    merged: dict[tuple[str, ...], list[str]] = {}
    for grants in ROLES.values():
        for messages, keys in grants.items():
            merged.setdefault(messages, [])
            merged[messages] += [k for k in keys if k not in merged[messages]]
    return {m: tuple(k) for m, k in merged.items()}


def access_control(parts: list[str], prefixes: list[str], usernames: bool = True) -> dict:
    """The router's ``access_control`` section for ``parts`` (each a subject) under ``prefixes``."""
    under = [p.rstrip("/") for p in prefixes]
    rules: list[dict] = [
        {"id": "observe", "permission": "allow", "flows": ["ingress"], "messages": list(_OBSERVE),
         "key_exprs": [f"{p}/**" for p in under]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": list(_ALL_MESSAGES),
         "key_exprs": ["**"]},
    ]
    subjects: list[dict] = [{"id": "everyone"}]
    policies: list[dict] = [{"rules": ["observe", "deliver"], "subjects": ["everyone"]}]
    for part in dict.fromkeys([*parts, ROUTER]):
        grants = _grants(role_of(part))
        if not grants:
            continue
        ids = []
        for n, (messages, keys) in enumerate(grants.items()):
            ids.append(f"{part}_{n}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": ["ingress"], "messages": list(messages),
                          "key_exprs": [f"{p}/{k}" for p in under for k in keys]})
        subject = {"id": part, "cert_common_names": [part]}
        if usernames and part != ROUTER:  # a router link's user is known only on the dialled side
            subject["usernames"] = [part]
        subjects.append(subject)
        policies.append({"rules": ids, "subjects": [part]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
