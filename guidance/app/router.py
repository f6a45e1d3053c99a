"""``swarm-guidance router``: a Zenoh router in a Python process (no ``zenohd`` needed).

The parts of a local stack connect to it (the default endpoint of every command is
``tcp/127.0.0.1:7447``); for several machines, run one per machine or site and connect
the routers to each other with ``--connect`` (see docs/zenoh.md).
"""

from __future__ import annotations

import argparse
import json
import logging

import zenoh

from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import DEFAULT_ENDPOINT, router_config

log = logging.getLogger("guidance.router")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router in this process (the parts connect to it)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                   help="other routers to connect to (repeatable)")
    p.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    listen = args.listen or [DEFAULT_ENDPOINT]
    cfg = router_config(listen)
    if args.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(args.connect))
    with stop_on_signals(log) as stop, zenoh.open(cfg) as session:
        log.info("Zenoh router %s listening on %s", session.zid(), ", ".join(listen))
        print(f"router listening on {', '.join(listen)}", flush=True)
        stop.wait()
    log.info("router stopped")
    return 0
