"""``swarm-guidance daemon SCENARIO [--uavs 1-50,60] [--shard NAME] [--batch [--batch-encoding msgpack]]``: the daemon as a process."""

from __future__ import annotations

import argparse
import logging
import math
import sys

from guidance.contracts.scenario import load_scenario
from guidance.contracts.wire import BATCH_FORMS
from guidance.daemon.service import GuidanceDaemon
from guidance.daemon.shards import ClaimConflict, parse_uav_spec
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args, open_session

__all__ = ["register", "add_daemon_arguments", "run_daemon", "EXIT_CLAIM_CONFLICT"]

log = logging.getLogger("guidance.daemon")

EXIT_CLAIM_CONFLICT = 3


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "daemon", help="run the guidance daemon over Zenoh",
        description="Subscribe to UAV states, the target and obstacles over Zenoh; publish every guided "
                    "UAV's velocity setpoint at a fixed rate. See docs/daemon.md.")
    add_daemon_arguments(p)
    p.set_defaults(func=run_daemon)


def add_daemon_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name or TOML file (law gains, [guidance] timeouts, [rates], prefix)")
    p.add_argument("--uavs", metavar="SPEC", help="this shard's UAV ids, e.g. 1-50,60 (default: every UAV heard)")
    p.add_argument("--shard", metavar="NAME", help="shard name (default: 'all', or the --uavs spec)")
    p.add_argument("--batch", action="store_true", help="publish one SetpointBatch per tick on setpoints/{shard} "
                                                       "instead of per-UAV keys (same as --publish batch)")
    p.add_argument("--publish", choices=["keys", "batch", "both"], help="where setpoints go (default: keys)")
    p.add_argument("--batch-encoding", choices=list(BATCH_FORMS), metavar="{json,msgpack}",
                   help="the SetpointBatch's form with --batch / --publish batch|both: json (default) or msgpack, "
                        "the binary form (docs/wire-format.md); state batches are read in either form")
    p.add_argument("--rate", type=float, metavar="HZ", help="tick rate (default: the scenario's rates.guidance_hz)")
    p.add_argument("--no-inputs", dest="publish_inputs", action="store_false",
                   help="do not publish the per-tick TickInputs record on inputs/{shard} (check then falls back "
                        "to receipt times)")
    p.add_argument("--count", type=int, metavar="N", help="override the scenario's swarm size")
    p.add_argument("--metrics-period", type=float, default=1.0, metavar="S", help="metrics report period (default 1 s)")
    p.add_argument("--claim-timeout", type=float, default=1.0, metavar="S",
                   help="how long to wait for other shards' claims at start (default 1 s)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until signalled)")
    add_zenoh_arguments(p)


def run_daemon(args: argparse.Namespace) -> int:
    """The ``daemon`` command: exit 0 on a signal or the end of --duration."""
    scenario = load_scenario(args.scenario, count=args.count)
    try:
        uav_ids = parse_uav_spec(args.uavs) if args.uavs else None
    except ValueError as exc:
        print(f"swarm-guidance daemon: {exc}", file=sys.stderr)
        return 2
    publish = args.publish or ("batch" if args.batch else "keys")
    if args.batch_encoding is not None and publish == "keys":
        print(f"swarm-guidance daemon: --batch-encoding {args.batch_encoding}: needs --batch or --publish batch|both "
              "(per-UAV setpoints are JSON)", file=sys.stderr)
        return 2
    if args.rate is not None and not (math.isfinite(args.rate) and args.rate > 0):
        print(f"swarm-guidance daemon: --rate {args.rate}: expected a positive rate", file=sys.stderr)
        return 2
    with stop_on_signals(log) as stop:
        session = open_session(config_from_args(args, scenario))
        try:
            daemon = GuidanceDaemon(scenario, session, uav_ids=uav_ids, shard=args.shard, publish=publish,
                                    rate_hz=args.rate, metrics_period_s=args.metrics_period,
                                    claim_timeout_s=args.claim_timeout, publish_inputs=args.publish_inputs,
                                    batch_encoding=args.batch_encoding or "json")
            try:
                daemon.start()
            except ClaimConflict as exc:
                print(f"swarm-guidance daemon: refused: {exc}", file=sys.stderr)
                log.error("refused: %s", exc)
                return EXIT_CLAIM_CONFLICT
            try:
                if not stop.is_set():
                    daemon.run(stop, duration_s=args.duration)
                daemon.publish_metrics()
            finally:
                daemon.close()
        except ValueError as exc:
            print(f"swarm-guidance daemon: {exc}", file=sys.stderr)
            return 2
        finally:
            session.close()
    log.info("stopped cleanly")
    return 0
