"""One Zenoh configuration layer shared by every command (sitl, bridge, daemon, up, ...).

Precedence, highest first: command-line flags (``--mode``, ``--connect``, ``--listen``,
``--cfg KEY:VALUE``), a ``--zenoh-config FILE`` (JSON5), the scenario's ``[zenoh]``
section, then the defaults: client mode, multicast scouting off, connect to the local
router endpoint ``tcp/127.0.0.1:7447`` (``swarm-guidance router`` opens one; ``up``
opens its own on a free port). Nothing depends on multicast, so tests never do.

Why client and not peer by default: two peers that reach each other only through a router
(neither listening) were seen to exchange nothing with eclipse-zenoh 1.10, while clients
of the same router do. A client waits up to ``CONNECT_TIMEOUT_MS`` for its router, so the
parts may start in any order.
See ``docs/zenoh.md`` for multi-host set-ups (``zenohd`` or a Python router).

File paths in a config file (TLS certificates and keys, the password dictionary) are
relative to the file's directory, and a refused session says why in one line (bad
certificate, unknown CA, certificate required, wrong password, name mismatch; see
``docs/security.md``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import zenoh

from guidance.runtime.ports import free_tcp_port
from guidance.runtime.security.files import load_config

__all__ = [
    "DEFAULT_ENDPOINT",
    "EXIT_ZENOH",
    "SessionError",
    "add_zenoh_arguments",
    "config_from_args",
    "build_config",
    "router_config",
    "free_tcp_port",
    "open_session",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_MODE = "client"
CONNECT_TIMEOUT_MS = 10_000


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared Zenoh flags to a subcommand's parser."""
    g = parser.add_argument_group("Zenoh")
    g.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (overrides the scenario's [zenoh])")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh session mode")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE", help="any Zenoh config key as a JSON5 path, e.g. transport/link/tx/lease:1000")


def build_config(
    mode: str = DEFAULT_MODE,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    file: str | Path | None = None,
    inserts: list[str] | None = None,
) -> zenoh.Config:
    """A zenoh.Config with scouting off and explicit endpoints."""
    cfg = load_config(file) if file else zenoh.Config()
    if not file or mode:
        cfg.insert_json5("mode", json.dumps(mode or DEFAULT_MODE))
    if (mode or DEFAULT_MODE) == "client" and not file:
        cfg.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    for item in inserts or []:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--cfg {item!r}: expected KEY:VALUE")
        cfg.insert_json5(key, value)
    return cfg


def config_from_args(args: argparse.Namespace, scenario: Any | None = None) -> zenoh.Config:
    """The session config for a command from its parsed flags and scenario."""
    z = getattr(scenario, "zenoh", None)
    file = getattr(args, "zenoh_config", None)
    mode = getattr(args, "mode", None) or (None if file else (z.mode if z else DEFAULT_MODE))
    connect = getattr(args, "connect", None)
    listen = getattr(args, "listen", None)
    if not file:
        if connect is None:
            connect = list(z.connect) if z and z.connect else [DEFAULT_ENDPOINT]
        if listen is None:
            listen = list(z.listen) if z and z.listen else []
    return build_config(mode, connect, listen, file, getattr(args, "cfg", None))


def router_config(listen: list[str] | None, file: str | Path | None = None) -> zenoh.Config:
    """A router in this process: listens on ``listen``, no scouting, no gossip.

    ``file``: a router config (e.g. the secure profile's ``router.json5``: mutual TLS, access
    control) whose own endpoints are used where ``listen`` is None.
    """
    cfg = load_config(file) if file else zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    if listen is not None or not file:
        cfg.insert_json5("listen/endpoints", json.dumps(listen or []))
    if not file:
        cfg.insert_json5("connect/endpoints", "[]")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


EXIT_ZENOH = 4  # the exit code of a command whose Zenoh session does not open


class SessionError(RuntimeError):
    """The Zenoh session did not open; the CLI prints the reason and exits with EXIT_ZENOH."""


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    """Open a session; the caller closes it on every path (``with`` or ``close()``).

    Raises :class:`SessionError` (one line: why) instead of Zenoh's ``ZError``, which says
    only "Unable to connect" for every refusal: the cause is found by
    :func:`guidance.runtime.security.diagnose.refusal_reason`.
    """
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        from guidance.runtime.security.diagnose import refusal_reason  # cryptography: only on this path

        text = " ".join(str(exc).split())
        reason = refusal_reason(cfg, text)
        where = _connect_endpoints(cfg)
        raise SessionError(f"cannot open the Zenoh session: {reason} ({where})" if reason
                           else f"cannot open the Zenoh session: {text}") from None


def _connect_endpoints(cfg: zenoh.Config) -> str:
    try:
        eps = json.loads(cfg.get_json("connect/endpoints"))
    except (zenoh.ZError, ValueError):
        return "no endpoint"
    if isinstance(eps, dict):
        eps = [e for v in eps.values() for e in (v or [])]
    return ", ".join(map(str, eps)) or "no endpoint"
