"""``swarm-guidance bridge``: bridge the scenario's vehicles (MAVLink) to the swarm (Zenoh)."""

from __future__ import annotations

import argparse
import logging

from guidance.runtime.signals import stop_on_signals
from guidance.runtime.signing_key import add_signing_key_arguments, signing_key_hex
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args, open_session

__all__ = ["register", "run", "parse_vehicle_arg"]

log = logging.getLogger("adapters.cli")


def parse_vehicle_arg(text: str) -> tuple[int, str]:
    """``ID=URL`` -> (id, url); the URL is checked by adapters.urls."""
    from adapters.urls import parse_url

    uid, sep, url = text.partition("=")
    if not sep or not uid.strip().isdigit():
        raise argparse.ArgumentTypeError(f"{text!r}: expected ID=URL, e.g. 3=udpin:127.0.0.1:14543")
    try:
        parse_url(url)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return int(uid), url


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bridge",
        help="bridge MAVLink vehicles to the swarm over Zenoh",
        description="Bridge every vehicle of SCENARIO: telemetry to {prefix}/state/{id}, setpoints from "
        "{prefix}/setpoint/{id} to SET_POSITION_TARGET_LOCAL_NED, and each vehicle's lifecycle "
        "(take-off, OFFBOARD/GUIDED, failsafes). SIGINT/SIGTERM: hover, then the end action. See docs/bridge.md.",
    )
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name or TOML file")
    p.add_argument("--vehicle", action="append", type=parse_vehicle_arg, default=[], metavar="ID=URL",
                   help="add or override a vehicle: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEV[:BAUD] (repeatable)")
    p.add_argument("--count", type=int, metavar="N", help="bridge the first N UAVs of the scenario")
    p.add_argument("--backend", choices=["pymavlink", "mavsdk"], help="back end for every vehicle (default: the scenario's, pymavlink)")
    p.add_argument("--only-listed", action="store_true", help="bridge only the --vehicle ones, not the scenario's")
    p.add_argument("--end-action", choices=["hold", "land", "return"], help="override bridge.end_action")
    p.add_argument("--lost-action", choices=["hold", "land", "return"], help="override bridge.lost_action")
    p.add_argument("--quiet-streams", action="store_true",
                   help="ask each vehicle (pymavlink) to stop LOCAL_POSITION_NED and ATTITUDE, which the bridge never "
                        "reads (SET_MESSAGE_INTERVAL -1); not when another ground station shares the link")
    p.add_argument("--publish-states", choices=["keys", "batch"], default="keys",
                   help="states on state/{id}, one sample per UAV (default), or as one StateBatch per pass of the "
                        "loop on states/bridge-pid{PID} (large swarms: a fraction of the samples to route and decode)")
    add_signing_key_arguments(p, "sign everything sent, accept only validly signed input, over the scenario's "
                                 "[vehicles] signing_key (pymavlink back end; MAVSDK cannot sign)")
    p.add_argument("--duration", type=float, metavar="S", help="stop by itself after S seconds (as on SIGTERM)")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import msgspec

    from adapters.bridge import Bridge
    from adapters.roster import vehicles_from_scenario
    from guidance.contracts.scenario import ScenarioError, load_scenario

    sc = load_scenario(args.scenario, count=args.count)
    try:
        key_hex = signing_key_hex(args)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    changes = {k: v for k, v in (("end_action", args.end_action), ("lost_action", args.lost_action)) if v}
    if changes:
        sc = msgspec.structs.replace(sc, bridge=msgspec.structs.replace(sc.bridge, **changes))
    key = bytes.fromhex(key_hex) if key_hex else None
    specs = vehicles_from_scenario(sc, args.vehicle, backend=args.backend, signing_key=key)
    if args.only_listed:
        listed = {uid for uid, _ in args.vehicle}
        specs = [s for s in specs if s.uav_id in listed]
    if not specs:
        log.error("no vehicles to bridge")
        return 2
    log.info("bridging %d vehicles under %s: %s", len(specs), sc.prefix,
             ", ".join(f"{s.uav_id}={s.url}({s.backend})" for s in specs))
    with stop_on_signals(log) as stop, open_session(config_from_args(args, sc)) as session:
        bridge = Bridge(sc, specs, session, quiet_streams=args.quiet_streams,
                        batch_states=args.publish_states == "batch")
        return bridge.run(stop, duration_s=args.duration)
