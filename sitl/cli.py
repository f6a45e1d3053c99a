"""``swarm-guidance sitl SCENARIO``: the stand-in vehicles (and the world) from a scenario.

Prints one status line per vehicle, then ``sitl: ready ...`` (tests wait for it), then a
compact live summary every few seconds; stops cleanly on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import TYPE_CHECKING

from guidance.contracts.scenario import DEFAULT_SCENARIO, ScenarioError, SitlFault, load_scenario
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.zenoh_session import add_zenoh_arguments, config_from_args

if TYPE_CHECKING:
    from guidance.contracts.scenario import Scenario
    from sitl.sim import Simulator, SitlConfig

log = logging.getLogger("sitl")

READY_PREFIX = "sitl: ready"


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
    p.add_argument("--port-base", type=int, metavar="P", help="vehicle i sends its API link to P + i (default 14540)")
    p.add_argument("--sysid-base", type=int, metavar="S", help="vehicle i has system id S + i, wrapped in 1..255")
    p.add_argument("--gcs-port", type=int, metavar="P", help="also send a GCS link of every vehicle to this one port "
                                                            "(PX4: 14550; 0: none)")
    p.add_argument("--speed-up", type=float, metavar="X", help="sim seconds per wall second (default 1)")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], help="flavour of every vehicle (default: the scenario's)")
    p.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing key (64 hex chars): sign everything, "
                                                       "reject unsigned commands and setpoints")
    p.add_argument("--no-world", action="store_true", help="do not publish the target and obstacles on Zenoh")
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


def cmd_sitl(args: argparse.Namespace) -> int:
    from sitl.sim import Simulator, SitlConfig

    scenario = load_scenario(args.scenario, count=args.count)
    faults = list(scenario.sitl.faults) + args.silence + args.reboot + args.gps_loss
    cfg = SitlConfig.from_scenario(
        scenario,
        autopilot=args.autopilot,
        signing_key=args.signing_key,
        host=args.host,
        port_base=args.port_base,
        sysid_base=args.sysid_base,
        gcs_port=args.gcs_port,
        speed_up=args.speed_up,
        loss_up=args.loss_up,
        loss_down=args.loss_down,
        latency_s=None if args.latency_ms is None else args.latency_ms / 1000.0,
        jitter_s=None if args.jitter_ms is None else args.jitter_ms / 1000.0,
        seed=args.fault_seed,
        faults=faults,
        tlog=args.tlog,
    )
    if cfg.sysid_base < 1 or cfg.sysid_base > 255:
        raise ScenarioError(f"{scenario.path}: --sysid-base must be 1..255, got {cfg.sysid_base}")
    for lo, hi, name in ((0.0, 1.0, "loss_up"), (0.0, 1.0, "loss_down")):
        if not lo <= getattr(cfg, name) <= hi:
            raise ScenarioError(f"{scenario.path}: --{name.replace('_', '-')} must be in [0, 1]")
    sim = Simulator(cfg)
    sim.open()
    try:
        with stop_on_signals(on_stop=sim.stop):
            return _serve(args, scenario, cfg, sim)
    finally:
        sim.close()


def _serve(args: argparse.Namespace, scenario: Scenario, cfg: SitlConfig, sim: Simulator) -> int:
    """Publish the world (unless --no-world), print the ready line, run until stopped."""
    from sitl.sim import print_flush

    world = None
    session = None
    try:
        if not args.no_world:
            import zenoh

            from sitl.world import World

            session = zenoh.open(config_from_args(args, scenario))
            world = World(scenario, session, hold_until_flying=args.hold_until_flying, speed_up=cfg.speed_up).start()
        for line in sim.status_lines():
            print_flush(line)
        print_flush(f"{READY_PREFIX} {cfg.count} vehicles, api {cfg.host}:{cfg.port_base}.."
                    f"{cfg.port_base + cfg.count - 1}, sysid {cfg.sysid_base}.., "
                    f"{'world on ' + scenario.prefix if world else 'no world'}, pid {_pid()}")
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
        if world is not None:
            world.stop()
        if session is not None:
            session.close()


def _pid() -> int:
    import os

    return os.getpid()
