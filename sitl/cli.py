"""``swarm-guidance sitl SCENARIO``: the stand-in vehicles (and the world) from a scenario.

Prints one status line per vehicle, then ``sitl: ready ...`` (tests wait for it), then a
compact live summary every few seconds; stops cleanly on SIGINT or SIGTERM. The vehicles
come up whether or not a Zenoh router is reachable: the world is published once its
session opens (retried in the background, one line while it is not). ``--world-only``
runs the world without vehicles (``up --vehicles external``); ``--tcp-port-base P`` also
serves vehicle i on TCP P + 10 i, as ArduPilot SITL does.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import TYPE_CHECKING

from guidance.contracts.scenario import (
    DEFAULT_SCENARIO,
    ScenarioError,
    SitlFault,
    load_scenario,
)
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.signing_key import add_signing_key_arguments, signing_key_hex
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args
from guidance.runtime.zenoh_session import open_session as open_zenoh_session

if TYPE_CHECKING:
    import zenoh

    from guidance.contracts.scenario import Scenario
    from sitl.config import SitlConfig
    from sitl.sim import Simulator
    from sitl.world import WorldLink

log = logging.getLogger("sitl")

READY_PREFIX = "sitl: ready"
WORLD_ATTEMPT_TIMEOUT_MS = 2000  # each background attempt to open the world's session (client mode)


def _fault(kind: str, with_duration: bool):  # noqa: ANN202
    def parse(text: str) -> SitlFault:
        parts = text.split(":")
        try:
            if with_duration and len(parts) == 3:
                ids, at, dur = parts
            elif len(parts) == 2:
                (ids, at), dur = parts, ("1.0")
            else:
                raise ValueError
            id_list = [] if ids in ("*", "all", "") else [int(x) for x in ids.split(",")]
            return SitlFault(kind=kind, ids=id_list, at_s=float(at), for_s=float(dur))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--{kind.replace('_', '-')} {text!r}: expected IDS:AT_S{':FOR_S' if with_duration else '[:DOWN_S]'} "
                "with IDS a comma-separated list of UAV ids or '*'") from None
    return parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sitl", help="simulate the scenario's vehicles as MAVLink systems on UDP (PX4 / ArduPilot stand-in)",
        description="Lightweight SITL stand-in: every vehicle of the scenario is its own MAVLink 2 system on its "
                    "own UDP socket (PX4 SITL's port scheme by default), with vectorised kinematics, and the "
                    "scenario's target and obstacles are published over Zenoh. See docs/sitl.md.")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario name or file")
    p.add_argument("--count", type=int, metavar="N", help="override the swarm size (first N of the placement)")
    p.add_argument("--host", help="host the links are sent to (default [vehicles].host, 127.0.0.1)")
    p.add_argument("--port-base", type=int, metavar="P", help="vehicle i sends its API link to P + i (default 14540; "
                                                             "0: no UDP link, with --tcp-port-base)")
    p.add_argument("--tcp-port-base", type=int, metavar="P",
                   help="vehicle i also serves MAVLink on TCP P + 10 i, one client at a time (ArduPilot SITL's "
                        "5760 + 10 i scheme; on 127.0.0.1 with a loopback --host, else 0.0.0.0)")
    p.add_argument("--sysid-base", type=int, metavar="S", help="vehicle i has system id S + i, wrapped in 1..255")
    p.add_argument("--gcs-port", type=int, metavar="P", help="also send a GCS link of every vehicle to this one port "
                                                            "(PX4: 14550; 0: none)")
    p.add_argument("--speed-up", type=float, metavar="X", help="sim seconds per wall second (default 1)")
    p.add_argument("--warmup-s", type=float, metavar="S",
                   help="arm-ready time after boot, sim s; also caps the GPS fix time (default: [sitl] warmup_s, "
                        "else the flavour's measured default: PX4 2 s, ArduPilot 30 s)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], help="flavour of every vehicle (default: the scenario's)")
    add_signing_key_arguments(p, "sign everything, refuse everything unsigned but RADIO_STATUS/RADIO, and "
                                 "replayed or stale signed packets (counted; docs/sitl.md)")
    world = p.add_mutually_exclusive_group()
    world.add_argument("--no-world", action="store_true", help="do not publish the target and obstacles on Zenoh")
    world.add_argument("--world-only", action="store_true",
                       help="publish the world only, no vehicles (real or external vehicles fly it)")
    p.add_argument("--hold-until-flying", action="store_true",
                   help="hold the world's clock at 0 until every UAV's bridge status says flying")
    p.add_argument("--tlog", metavar="PATH", help="write every packet sent and received to a .tlog")
    p.add_argument("--duration", type=float, metavar="S", help="exit after S wall seconds (default: run until stopped)")
    p.add_argument("--summary-every", type=float, default=5.0, metavar="S", help="live summary period (wall s)")
    g = p.add_argument_group("faults (see docs/sitl.md)")
    g.add_argument("--loss-up", type=float, metavar="P", help="drop this fraction of packets vehicle -> client")
    g.add_argument("--loss-down", type=float, metavar="P", help="drop this fraction of packets client -> vehicle")
    g.add_argument("--latency-ms", type=float, metavar="MS", help="add this one-way delay both ways")
    g.add_argument("--jitter-ms", type=float, metavar="MS", help="add a uniform 0..MS extra delay (order kept)")
    g.add_argument("--fault-seed", type=int, metavar="N", help="seed of the loss and jitter draws")
    g.add_argument("--silence", action="append", type=_fault("silence", True), default=[], metavar="IDS:AT:FOR",
                   help="UAVs IDS go silent (both ways) at sim time AT for FOR seconds (repeatable)")
    g.add_argument("--reboot", action="append", type=_fault("reboot", True), default=[], metavar="IDS:AT[:DOWN]",
                   help="UAVs IDS reboot at AT, silent for DOWN seconds (default 1)")
    g.add_argument("--gps-loss", action="append", type=_fault("gps_loss", True), default=[], metavar="IDS:AT:FOR",
                   help="UAVs IDS lose GPS at AT for FOR seconds")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_sitl)


# Command-line flags (argparse dest) -> SitlConfig fields, divided by the flag unit per field unit.
_CONFIG_FLAGS = {"autopilot": ("autopilot", None), "signing_key": ("signing_key", None), "host": ("host", None),
                 "port_base": ("port_base", None), "sysid_base": ("sysid_base", None), "gcs_port": ("gcs_port", None),
                 "speed_up": ("speed_up", None), "loss_up": ("loss_up", None), "loss_down": ("loss_down", None),
                 "latency_ms": ("latency_s", 1000.0), "jitter_ms": ("jitter_s", 1000.0), "fault_seed": ("seed", None),
                 "tlog": ("tlog", None), "tcp_port_base": ("tcp_port_base", None), "warmup_s": ("warmup_s", None)}


def config_overrides(args: argparse.Namespace, scenario: Scenario) -> dict:
    """The SitlConfig overrides the command line gives (None: the scenario's value); faults add up."""
    out = {}
    for dest, (name, scale) in _CONFIG_FLAGS.items():
        val = getattr(args, dest)
        out[name] = val / scale if scale is not None and val is not None else val
    out["faults"] = list(scenario.sitl.faults) + args.silence + args.reboot + args.gps_loss
    return out


def cmd_sitl(args: argparse.Namespace) -> int:
    from sitl.config import SitlConfig
    from sitl.sim import Simulator

    scenario = load_scenario(args.scenario, count=args.count)
    try:
        args.signing_key = signing_key_hex(args)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if args.world_only:
        return _serve_world_only(args, scenario)
    if args.port_base == 0 and not args.tcp_port_base:
        raise ScenarioError("--port-base 0 (no UDP link) needs --tcp-port-base")
    cfg = SitlConfig.from_scenario(scenario, **config_overrides(args, scenario))
    tcp = cfg.tcp_port_base
    if tcp and tcp + 10 * (cfg.count - 1) > 65535:
        raise ScenarioError(f"--tcp-port-base {tcp} + 10 x {cfg.count - 1} vehicles runs past port 65535")
    link = None if args.no_world else world_link(args, scenario, cfg.speed_up)  # the config checked before binding
    sim = Simulator(cfg)
    try:
        sim.open()
    except OSError as exc:
        raise ScenarioError(f"cannot bind the vehicles' ports: {exc.strerror or exc}") from None
    try:
        with stop_on_signals(on_stop=sim.stop):
            return _serve(args, scenario, cfg, sim, link)
    finally:
        sim.close()


def world_link(args: argparse.Namespace, scenario: Scenario, speed_up: float) -> WorldLink:
    """The world on the session the Zenoh flags and the scenario give, opened in the background.

    The config is built here (a bad flag fails at once); in client mode from flags, each
    attempt waits at most WORLD_ATTEMPT_TIMEOUT_MS for the router.
    """
    from sitl.world import World, WorldLink

    cfg = config_from_args(args, scenario)
    if not getattr(args, "zenoh_config", None) and (args.mode or scenario.zenoh.mode) == "client":
        cfg.insert_json5("connect/timeout_ms", str(WORLD_ATTEMPT_TIMEOUT_MS))

    def open_session() -> zenoh.Session:
        return open_zenoh_session(cfg)  # a refusal says why in one line (a TLS profile's certificate, password)

    def make_world(session: zenoh.Session) -> World:
        return World(scenario, session, hold_until_flying=args.hold_until_flying, speed_up=speed_up)

    return WorldLink(open_session, make_world, print_flush)


def _serve_world_only(args: argparse.Namespace, scenario: Scenario) -> int:
    """The world without vehicles: publish it once the session opens, run until stopped (or --duration)."""
    speed_up = args.speed_up or scenario.sitl.speed_up
    link = world_link(args, scenario, speed_up)
    with stop_on_signals() as stop:
        link.start()
        try:
            print_flush(f"{READY_PREFIX} world only ({scenario.count} UAVs expected"
                        f"{', clock held until every UAV flies' if args.hold_until_flying else ''}), "
                        f"world on {scenario.prefix}, pid {_pid()}")
            stop.wait(args.duration)
            print_flush("sitl: stopped; world only")
            return 0
        finally:
            link.stop()


def _serve(args: argparse.Namespace, scenario: Scenario, cfg: SitlConfig, sim: Simulator,
           link: WorldLink | None) -> int:
    """Publish the world (unless --no-world) once its session opens, print the ready line, run until stopped."""
    try:
        if link is not None:
            link.start()
        for line in sim.status_lines():
            print_flush(line)
        tcp = sim.transport.tcp_port_base
        api = (f"api {cfg.host}:{cfg.port_base}..{cfg.port_base + cfg.count - 1}" if cfg.port_base else "no udp")
        tcp_host = sim.transport.tcp_listen[0].getsockname()[0] if tcp else ""
        tcp_text = f", tcp {tcp_host}:{tcp}..{tcp + 10 * (cfg.count - 1)} (+10 per vehicle)" if tcp else ""
        print_flush(f"{READY_PREFIX} {cfg.count} vehicles, {api}{tcp_text}, sysid {cfg.sysid_base}.., "
                    f"{'world on ' + scenario.prefix if link else 'no world'}, pid {_pid()}")
        last = [time.monotonic()]

        def on_tick(s: Simulator) -> None:
            now = time.monotonic()
            if now - last[0] >= args.summary_every:
                last[0] = now
                print_flush("sitl: " + s.summary())

        sim.run(duration_s=args.duration, on_tick=on_tick)
        print_flush("sitl: stopped; " + sim.summary())
        return 0
    finally:
        if link is not None:
            link.stop()


def _pid() -> int:
    import os

    return os.getpid()


def print_flush(text: str) -> None:
    """One line on stdout, flushed at once (the tests and ``up`` read it as it comes)."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
