"""``swarm-guidance router``: a Zenoh router in a Python process (no ``zenohd`` needed).

The parts of a local stack connect to it (the default endpoint of every command is
``tcp/127.0.0.1:7447``); for several machines, run one per machine or site and connect
the routers to each other with ``--connect`` (see docs/zenoh.md). ``--certs DIR`` runs the
secure profile of ``swarm-guidance certs DIR``: mutual TLS, user/password and default-deny
access control from ``DIR/router.json5`` (docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import DEFAULT_ENDPOINT, open_session, router_config

log = logging.getLogger("guidance.router")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router in this process (the parts connect to it)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT}, or the config file's)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                   help="other routers to connect to (repeatable)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--certs", metavar="DIR", help="the secure profile written by `swarm-guidance certs DIR`: "
                                                  "DIR/router.json5 (mutual TLS, access control)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 router config (file paths in it are "
                                                          "relative to its directory)")
    p.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    for ep in (args.listen or []) + args.connect if args.certs else []:
        if not ep.startswith("tls/"):
            raise SystemExit(f"swarm-guidance: {ep}: expected a tls/HOST:PORT endpoint (--certs is mutual TLS)")
    file = Path(args.certs) / "router.json5" if args.certs else args.zenoh_config
    if file and not Path(file).is_file():
        raise SystemExit(f"swarm-guidance: {file}: no such file"
                         + (" (write it with swarm-guidance certs DIR)" if args.certs else ""))
    cfg = router_config(args.listen or (None if file else [DEFAULT_ENDPOINT]), file)
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    listen = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(listen, dict):
        listen = listen.get("router", [])
    with stop_on_signals(log) as stop, open_session(cfg) as session:
        log.info("Zenoh router %s listening on %s", session.zid(), ", ".join(listen))
        print(f"router listening on {', '.join(listen)}", flush=True)
        stop.wait()
    log.info("router stopped")
    return 0
