"""``swarm-guidance up [SCENARIO]``: the whole stack, locally, under one supervisor.

A Zenoh router in this process on a free port; then ``record``, ``sitl`` (and the world),
``daemon`` and ``bridge`` as child processes, clients of it; a live view; on the end, a
signal or a dead part, a stop in order (the bridge first: it lands the vehicles), then
the summary and plot of the run log. Exit status: 0 passed (or no criteria), 1 criteria
failed, 2 bad scenario or arguments, 3 a part crashed or the stack never came up, 130
interrupted (Ctrl-C or SIGTERM: the vehicles land, the run is reported as interrupted, not
judged). Each run goes to a new directory, runs/<scenario>-up-<date>-<time>, unless --out.

--vehicles chooses what flies: ``sitl`` (the stand-in, default); ``external`` (vehicles
already running, on the scenario's [vehicles] URLs: no stand-in, the world alone as
``sitl --world-only``); ``px4-sitl`` / ``ardupilot-sitl`` (N real SITL instances launched
from --sitl-bin, guidance/app/launchers.py, stopped at the end). In every case the world's
clock is held until every vehicle flies. See README.md (Commands) and docs/up.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import zenoh

from guidance.app.launchers import KINDS as REAL_KINDS
from guidance.app.launchers import RealSitl, plan_instances
from guidance.app.view import LiveView
from guidance.contracts.scenario import (
    DEFAULT_SCENARIO,
    Scenario,
    ScenarioError,
    load_scenario,
)
from guidance.runtime.ports import free_tcp_port, free_udp_base
from guidance.runtime.processes import ChildProcess, cli_argv, cpu_seconds
from guidance.runtime.signals import stop_on_signals
from guidance.runtime.signing_key import ENV_VAR as SIGNING_ENV
from guidance.runtime.signing_key import add_signing_key_arguments, signing_key_hex
from guidance.runtime.zenoh_session import build_config, open_session, router_config

log = logging.getLogger("guidance.up")

# Exit codes
PASSED, FAILED_CRITERIA, PART_FAILED, INTERRUPTED = 0, 1, 3, 130
VEHICLE_SOURCES = ("sitl", "external", *REAL_KINDS)
# From this many vehicles the daemon publishes one SetpointBatch per tick and the bridge its states as
# StateBatches, instead of one sample per UAV each: at 200 UAVs that is 8,000 samples a second fewer to
# route, decode and record, which a 2-core machine cannot do while it also flies the swarm.
BATCH_FROM = 100


def default_bringup_timeout(sc: Scenario) -> float:
    """Seconds to wait for every vehicle to fly when --bringup-timeout is not given: the bridge's own bounded
    waits (arming refused while not ready, then the take-off) plus 30 s, and never less than 60 s."""
    return max(60.0, sc.bridge.arm_timeout_s + sc.bridge.takeoff_timeout_s + 30.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="run the whole stack locally: stand-in, bridge, world, daemon, recorder",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--count", type=int, metavar="N", help="override the swarm size")
    p.add_argument("--out", metavar="DIR", help="where the run log, plot, summary and part logs go "
                                               "(default: a new runs/<scenario>-up-<YYYYmmdd-HHMMSS>)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"],
                   help="flavour of every stand-in vehicle (--vehicles sitl)")
    p.add_argument("--backend", choices=["pymavlink", "mavsdk"], help="bridge back end")
    p.add_argument("--speed-up", type=float, metavar="X",
                   help="simulation speed-up: the stand-in's, or the real SITL's (ArduCopter --speedup, "
                        "PX4_SIM_SPEED_FACTOR); the world follows it (default 1)")
    p.add_argument("--bringup-timeout", type=float, metavar="S",
                   help="give up if the vehicles are not all flying after S seconds (default: the scenario's "
                        "bridge.arm_timeout_s + bridge.takeoff_timeout_s + 30, at least 60)")
    p.add_argument("--vehicles", choices=VEHICLE_SOURCES, default="sitl",
                   help="what flies: the stand-in (sitl, default); vehicles already running on the scenario's "
                        "[vehicles] URLs (external); or N real SITL instances started from --sitl-bin "
                        "(px4-sitl: PX4 SIH, BUILD/bin/px4; ardupilot-sitl: ArduCopter, build/sitl/bin/arducopter)")
    p.add_argument("--sitl-bin", metavar="PATH", help="the real SITL binary for --vehicles px4-sitl|ardupilot-sitl")
    p.add_argument("--sitl-defaults", metavar="PATH",
                   help="ArduCopter parameter defaults (default: Tools/autotest/default_params/copter.parm of the "
                        "binary's ArduPilot tree)")
    p.add_argument("--publish", choices=["auto", "keys", "batch"], default="auto",
                   help="the daemon's setpoints and the bridge's states: one sample per UAV (keys), one batch per "
                        f"tick or loop pass (batch), or auto (default): batch from {BATCH_FROM} vehicles up")
    p.add_argument("--no-status", action="store_true", help="no live status view (log lines instead)")
    p.add_argument("--view", type=int, nargs="?", const=8765, metavar="PORT",
                   help="also serve the run live to Foxglove on ws://127.0.0.1:PORT (default 8765; "
                        "see swarm-guidance view)")
    p.add_argument("--gcs-port", type=int, metavar="P",
                   help="the stand-in also sends every vehicle's MAVLink to UDP 127.0.0.1:P, for QGroundControl "
                        "or MAVProxy (e.g. 14550; --vehicles sitl)")
    add_signing_key_arguments(p, "run every MAVLink link signed: the stand-in and the bridge get the key (through "
                                 f"${SIGNING_ENV}, never their command lines); unsigned commands and setpoints are "
                                 "refused; --vehicles sitl only (docs/up.md)")
    p.add_argument("--secure", action="store_true",
                   help="the whole stack over mutual TLS with user/password and default-deny access control, each "
                        "part its own identity (the scenario's [security]; certificates made in the run directory "
                        "unless [security] certs names a `swarm-guidance certs` directory; docs/security.md)")
    p.set_defaults(func=cmd_up)


class ViewFeed:
    """The live view's subscriptions: Zenoh channel handlers drained by a thread of this process.

    Never Python callbacks: in the open profile the view's session is the router's own, and a
    callback runs on that session's receive path, which would then wait for this process's GIL
    whenever the supervisor's own Python runs (a slow callback stalls the whole session: zenoh.md).
    A ``RingChannel`` keeps the newest ``capacity`` samples inside Zenoh and never waits on
    Python; the view wants the latest of each key anyway.

    subscriptions: (key expression, handler of one sample, ring capacity) each.
    """

    def __init__(self, session: zenoh.Session, subscriptions: list[tuple[str, Callable[[zenoh.Sample], None], int]]) -> None:
        self._subs = [(session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity)), on_sample)
                      for key, on_sample, capacity in subscriptions]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, name="view-feed", daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            busy = False
            for sub, on_sample in self._subs:
                for _ in range(100_000):  # bounded: one key's burst cannot starve the others
                    sample = sub.try_recv()
                    if sample is None:
                        break
                    busy = True
                    try:
                        on_sample(sample)
                    except Exception:  # the view must not die of one sample; the parts' logs judge the run
                        log.exception("live view: a sample on %s", sample.key_expr)
            if not busy:
                self._stop.wait(0.01)

    def undeclare(self) -> None:
        """Stop the thread, then undeclare the subscribers (before their session closes)."""
        self._stop.set()
        self._thread.join(5.0)
        for sub, _ in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError as exc:  # already gone with a closed session
                log.debug("undeclare: %s", exc)


class LocalStack:
    """The parts of one local run: a router in this process, and record, sitl, daemon, bridge.

    ``cmd_up`` drives it; tests use it directly to kill and restart parts mid-flight.
    """

    ORDER = ("record", "sitl", "daemon", "bridge")

    def __init__(self, sc: Scenario, out_dir: Path, autopilot: str | None = None, backend: str | None = None,
                 speed_up: float | None = None, record: bool = True, vehicles: str = "sitl",
                 sitl_bin: str | None = None, sitl_defaults: str | None = None,
                 sitl_tcp_base: int | None = None, gcs_port: int | None = None,
                 signing_key: str | None = None, secure: bool | None = None, publish: str = "auto") -> None:
        if vehicles not in VEHICLE_SOURCES:
            raise ScenarioError(f"--vehicles {vehicles}: expected one of {', '.join(VEHICLE_SOURCES)}")
        if vehicles in REAL_KINDS and not sitl_bin:
            raise ScenarioError(f"--vehicles {vehicles} needs --sitl-bin PATH (the SITL binary to launch)")
        self.sc = sc
        self.vehicles = vehicles
        self.out_dir = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        self.run_log = out_dir / "run.mcap"
        self.profile = self._security_profile(sc.security.enabled if secure is None else secure)
        self.endpoint = f"{'tls' if self.profile else 'tcp'}/127.0.0.1:{free_tcp_port()}"
        zenoh_args = ["--mode", "client", "--connect", self.endpoint]
        scenario_arg, count = sc.path, ["--count", str(sc.count)]
        self.real: RealSitl | None = None
        self.urls = self._vehicle_urls(sitl_bin, sitl_defaults, speed_up, sitl_tcp_base)
        vehicle_args = []
        for uid, url in zip(sc.uav_ids(), self.urls):
            vehicle_args += ["--vehicle", f"{uid}={url}"]
        sitl_args = ["--hold-until-flying"]
        if self.vehicles == "sitl":
            sitl_args = ["--port-base", str(self.udp_base), *sitl_args]
            if autopilot:
                sitl_args += ["--autopilot", autopilot]
            if gcs_port:
                sitl_args += ["--gcs-port", str(gcs_port)]
        else:
            sitl_args.append("--world-only")  # the vehicles are not ours: the world alone
        if speed_up:
            sitl_args += ["--speed-up", str(speed_up)]
        bridge_args = ["--only-listed", *vehicle_args]
        if backend:
            bridge_args += ["--backend", backend]
        if self.vehicles == "sitl" and not gcs_port and backend != "mavsdk":
            # The stand-in's LOCAL_POSITION_NED and ATTITUDE have no reader here (no ground station
            # port): stopping them cuts each vehicle's packets from 34.5 to 14.5 a second, for the
            # stand-in and the bridge alike (docs/bridge.md, --quiet-streams).
            bridge_args.append("--quiet-streams")
        # The parts' environments: the signing key goes there, not on command lines that ps shows every user;
        # and it is set or cleared for both the stand-in and the bridge, whatever up itself inherited.
        envs: dict[str, dict[str, str]] = {n: {} for n in self.ORDER}
        if signing_key:  # hex, checked by cmd_up; MAVSDK cannot sign: refused here, before anything starts
            from adapters.roster import vehicles_from_scenario

            vehicles_from_scenario(sc, backend=backend, signing_key=bytes.fromhex(signing_key))
        for n in ("sitl", "bridge"):
            envs[n][SIGNING_ENV] = signing_key or ""
        z = {n: [*self._identity_args(n), *zenoh_args] for n in self.ORDER}
        daemon_args = []
        if publish not in ("auto", "keys", "batch"):
            raise ScenarioError(f"--publish {publish}: expected auto, keys or batch")
        if publish == "batch" or (publish == "auto" and sc.count >= BATCH_FROM):
            daemon_args += ["--publish", "batch"]
            bridge_args += ["--publish-states", "batch"]
            log.info("%d vehicles: setpoints on setpoints/{shard} and states on states/{source}, batched, not on the "
                     "per-UAV keys (--publish %s; --publish keys for one sample per UAV)", sc.count, publish)
        argv = {
            "record": cli_argv("-q", "record", scenario_arg, "--out", str(self.run_log), *z["record"]),
            "sitl": cli_argv("sitl", scenario_arg, *count, *sitl_args, *z["sitl"]),
            "daemon": cli_argv("daemon", scenario_arg, *count, *daemon_args, *z["daemon"]),
            "bridge": cli_argv("bridge", scenario_arg, *count, *bridge_args, *z["bridge"]),
        }
        names = [n for n in self.ORDER if record or n != "record"]
        self.parts = {n: ChildProcess(argv[n], out_dir / f"{n}.log", name=n, env=envs[n]) for n in names}
        self.view = LiveView(sc)
        self.router: zenoh.Session | None = None
        self.session: zenoh.Session | None = None  # what up's view subscribes through (the router, or secure: "view")
        self._subs: list = []

    # up's part -> its identity in the secure profile (the stand-in publishes the world)
    IDENTITIES = {"record": "record", "sitl": "world", "daemon": "daemon", "bridge": "bridge"}

    def _security_profile(self, secure: bool) -> Path | None:
        """The secure profile's directory (made in the run directory unless [security] certs), or None."""
        if not secure:
            return None
        from guidance.runtime.security.profile import profile_for_up

        try:
            return profile_for_up(self.sc.security.certs, self.out_dir, self.sc.prefix, self.sc.security.passwords,
                                  base=Path(self.sc.path).parent if self.sc.path else None)  # certs: from the file
        except ValueError as exc:
            raise ScenarioError(f"{self.sc.path}: security.certs: {exc}") from None

    def _identity_args(self, part: str) -> list[str]:
        if self.profile is None:
            return []
        return ["--zenoh-config", str(self.profile / f"{self.IDENTITIES[part]}.json5")]

    def _vehicle_urls(self, sitl_bin: str | None, sitl_defaults: str | None, speed_up: float | None,
                      tcp_base: int | None) -> list[str]:
        """The bridge's URL of each vehicle: the stand-in's free ports, the scenario's, or the real instances'."""
        sc = self.sc
        if self.vehicles == "sitl":
            self.udp_base = free_udp_base(sc.count)
            return [f"udpin:127.0.0.1:{self.udp_base + i}" for i in range(sc.count)]
        if self.vehicles == "external":
            from adapters.roster import vehicles_from_scenario

            by_id = {spec.uav_id: str(spec.url) for spec in vehicles_from_scenario(sc)}
            return [by_id[uid] for uid in sc.uav_ids()]
        more = {"tcp_base": tcp_base} if tcp_base else {}  # ArduCopter's port of instance 0 (default 5760)
        plans = plan_instances(self.vehicles, sitl_bin, sc, self.out_dir / "sitl", speedup=speed_up or 1.0,
                               defaults=sitl_defaults, **more)
        self.real = RealSitl(self.vehicles, plans, log_dir=self.out_dir)
        return list(self.real.urls)

    def start(self) -> None:
        """Open the router, launch the real SITL instances (if any), and start every part, the recorder first."""
        if self.real is not None:
            self.real.start(log)
        router_file = self.profile / "router.json5" if self.profile else None
        self.router = self.session = open_session(router_config([self.endpoint], router_file))
        if self.profile is not None:  # up's own view: a client that may only subscribe, like any part
            view = self.profile / "view.json5"
            view = view if view.is_file() else self.profile / "record.json5"
            self.session = open_session(build_config("client", [self.endpoint], None, view))
        self._subscribe_view()
        log.info("Zenoh router on %s%s; run directory %s", self.endpoint,
                 f" (secure profile {self.profile})" if self.profile else "", self.out_dir)
        for part in self.parts.values():
            part.start(log)
            if part.name == "record":
                time.sleep(0.5)  # let the recorder subscribe before anything is published

    def _subscribe_view(self) -> None:
        prefix, v, n = self.sc.prefix, self.view, self.sc.count
        self._subs.append(ViewFeed(self.session, [
            (f"{prefix}/status/*", v.on_status, 16 * n + 256), (f"{prefix}/state/*", v.on_state, 4 * n + 256),
            (f"{prefix}/states/*", v.on_state_batch, 256),
            (f"{prefix}/target", v.on_target, 64), (f"{prefix}/obstacle/*", v.on_obstacle, 256),
            (f"{prefix}/world", v.on_world, 64), (f"{prefix}/metrics/**", v.on_metrics, 1024)]))

    def restart_router(self, down_s: float) -> None:
        """Close the router in this process, wait ``down_s`` (s), open it again on the same endpoint (a fault
        injection: every part must reconnect by itself). Not with the secure profile."""
        if self.profile is not None or self.router is None:
            raise RuntimeError("restart_router: only the open profile's router, once started")
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        self.router.close()
        time.sleep(down_s)
        self.router = self.session = open_session(router_config([self.endpoint]))
        self._subscribe_view()

    def restart(self, name: str) -> None:
        """Start a part again (after it died or was killed), with the same arguments and log."""
        old = self.parts[name]
        if old.returncode is None:
            raise RuntimeError(f"{name} is still running")
        part = ChildProcess(old.argv, old.log_path.with_name(f"{name}-restart{old.log_path.suffix}"), name=name,
                            env=old.env)
        self.parts[name] = part
        part.start(log)

    def shutdown(self) -> None:
        """Stop in order: bridge (lands the vehicles), daemon, stand-in, recorder; close the router."""
        for name, timeout in (("bridge", 60.0), ("daemon", 10.0), ("sitl", 10.0), ("record", 10.0)):
            if name in self.parts:
                self.parts[name].stop(timeout, log=log)
            if name == "bridge" and self.real is not None:
                self.real.stop(10.0, logger=log)  # after the bridge has landed them
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        for s in {id(x): x for x in (self.session, self.router) if x is not None}.values():
            s.close()
        self.session = self.router = None

    def crashed(self) -> list[str]:
        return [p.name for p in self.parts.values() if p.failed()]

    def watched(self) -> dict[str, ChildProcess]:
        """Every process whose death ends the run: the parts and the real SITL instances."""
        real = {p.name: p for p in self.real.processes} if self.real is not None else {}
        return {**self.parts, **real}

    def summarize(self) -> dict:
        """Summary and plot of the recorded run, as ``simulate`` gives them."""
        from guidance.logs.runlog import read_run_log
        from guidance.offline.analysis import series_from_log, summarize, with_true_separation
        from guidance.offline.plot import plot_run

        series = series_from_log(read_run_log(self.run_log))
        summary = summarize(series, self.sc.criteria, self.sc.run.capture_radius_m, r=self.sc.law.r)
        if self.vehicles == "sitl":  # the stand-in knows where its vehicles were at every step
            from sitl.closest import closest_from_log

            summary = with_true_separation(summary, closest_from_log(self.out_dir / "sitl.log"), self.sc.criteria)
        plot = self.out_dir / "plot.png"
        plot_run(series, plot, title=f"{self.sc.name} (up: live stack)", r=self.sc.law.r, rho0=self.sc.law.rho0)
        summary.update({"scenario": self.sc.name, "run_log": str(self.run_log), "plot": str(plot)})
        return summary


def _import_summary_modules() -> None:
    import guidance.offline.analysis  # noqa: F401
    import guidance.offline.plot  # noqa: F401


def cmd_up(args: argparse.Namespace) -> int:
    from guidance.app.offline import format_summary

    sc = load_scenario(args.scenario, count=args.count)
    if args.bringup_timeout is None:
        args.bringup_timeout = default_bringup_timeout(sc)
    if args.vehicles not in REAL_KINDS and (args.sitl_bin or args.sitl_defaults):
        raise ScenarioError("--sitl-bin and --sitl-defaults go with --vehicles px4-sitl or ardupilot-sitl")
    if args.gcs_port is not None and not (0 < args.gcs_port < 65536):
        raise ScenarioError(f"--gcs-port {args.gcs_port}: expected a UDP port, 1 to 65535")
    if args.gcs_port and args.vehicles != "sitl":
        raise ScenarioError("--gcs-port goes with --vehicles sitl (the stand-in sends the GCS link)")
    if args.view is not None and not 0 <= args.view < 65536:
        raise ScenarioError(f"--view {args.view}: expected a TCP port, 0 to 65535")
    try:
        key_hex = signing_key_hex(args)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if key_hex is not None and args.vehicles != "sitl":
        # Only the stand-in takes the key from up; a real SITL or an external vehicle would
        # stay unsigned (no SETUP_SIGNING is sent) and the signed bridge would drop all its telemetry.
        raise ScenarioError(f"a signing key goes with --vehicles sitl: --vehicles {args.vehicles} would stay unsigned "
                            "and the bridge would drop its telemetry (set up signing on the vehicles, then give "
                            "the key as the scenario's vehicles.signing_key)")
    stack = LocalStack(sc, Path(args.out or _new_run_dir(sc.name)), args.autopilot, args.backend, args.speed_up,
                       vehicles=args.vehicles, sitl_bin=args.sitl_bin, sitl_defaults=args.sitl_defaults,
                       gcs_port=args.gcs_port, signing_key=key_hex, secure=args.secure or None, publish=args.publish)
    failure: str | None = None
    interrupted_st: float | None = None
    cpu = FlightCpu()
    live = _status_live(args)
    fox = None
    with stop_on_signals(log) as stop:
        try:
            stack.start()
            if args.view is not None:
                from guidance.app.foxglove_live import FoxgloveLive
                from guidance.contracts.frames import GeoOrigin

                fox = FoxgloveLive(stack.session, sc.prefix, GeoOrigin.from_scenario(sc), port=args.view)
                log.info("serving the run to Foxglove on ws://127.0.0.1:%d", fox.port)
            failure = _supervise(stack.watched(), stack.view, sc, stop, args, live, cpu)
        finally:
            if stop.is_set():
                interrupted_st = stack.view.world_st
            # The summary's modules (matplotlib: about a second) load while the vehicles land.
            warm = threading.Thread(target=_import_summary_modules, name="warm-summary", daemon=True)
            warm.start()
            with _updating(live, stack.view, "stopping: the vehicles land"):
                stack.shutdown()
            warm.join()
            if fox is not None:
                fox.close()
    crashed = stack.crashed()
    if crashed and failure is None:
        failure = f"{', '.join(crashed)} exited with an error"
    summary: dict = {"scenario": sc.name, "run_log": str(stack.run_log)}
    try:
        summary.update(stack.summarize())
    except (OSError, ValueError, IndexError) as exc:  # IndexError: a log with no flight to plot
        if interrupted_st is None:
            failure = failure or f"no usable run log: {exc}"
        else:  # stopped before there was a run to summarize: still an interruption, not a failure
            summary["summary_error"] = f"{type(exc).__name__}: {exc}"
            log.info("no summary of the interrupted run: %s", exc)
    summary["failure"] = failure
    summary["interrupted"] = interrupted_st is not None
    if cpu.shares:
        summary["cpu_pct"] = cpu.shares
        log.info("CPU over the flight, %% of one core: %s (%.0f %% in all, %d cores)",
                 ", ".join(f"{n} {v:.0f}" for n, v in cpu.shares.items()), sum(cpu.shares.values()), os.cpu_count() or 0)
    if interrupted_st is not None:  # not a finished run: its duration is where it stopped, and it is not judged
        summary["interrupted_at_s"] = interrupted_st
        if isinstance(summary.get("duration_s"), (int, float)):
            summary["duration_s"] = min(summary["duration_s"], interrupted_st)
        summary["passed"] = None
    (stack.out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
    elif "final_distance_m" in summary:
        print(format_summary(summary, sc.name))
        print(f"  run log               {stack.run_log}\n  plot                  {summary.get('plot')}")
    if interrupted_st is not None and not failure:
        phases = Counter(stack.view.phases.values())
        ending = "the vehicles landed" if set(phases) <= {"landed"} else f"vehicle phases at the end: {dict(phases)}"
        print(f"swarm-guidance up: interrupted at t = {interrupted_st:.2f} s; {ending} "
              f"(run in {stack.out_dir})", file=sys.stderr)
        return INTERRUPTED
    if failure:
        print(f"swarm-guidance up: {failure} (part logs in {stack.out_dir})", file=sys.stderr)
        for p in stack.watched().values():
            if p.name in crashed or (p.name not in stack.parts and p.returncode is not None
                                         and re.search(rf"\b{re.escape(p.name)}\b(?!-)", failure)):
                print(f"--- {p.name} log tail:\n{p.tail()}", file=sys.stderr)
        return PART_FAILED
    return FAILED_CRITERIA if summary.get("passed") is False else PASSED


def _new_run_dir(name: str) -> Path:
    """A directory under runs/ that no earlier run used: runs/<name>-up-<date>-<time>[-k]."""
    base = Path("runs") / f"{name}-up-{time.strftime('%Y%m%d-%H%M%S')}"
    path, k = base, 1
    while path.exists():  # bounded by the runs started in the same second
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


def _status_live(args: argparse.Namespace):
    """The one-line live status on a terminal: no markup, no highlighter (``taking_off:1`` is not
    an IPv6 address), cropped to the terminal's width instead of wrapping."""
    if args.no_status or not sys.stderr.isatty():
        return None
    from rich.live import Live

    live = Live(console=_status_console(), refresh_per_second=4, transient=False)
    live.start()
    return live


def _status_console(file=None, width: int | None = None):
    from rich.console import Console

    if file is None:
        return Console(stderr=True, highlight=False, markup=False, emoji=False)
    return Console(file=file, width=width, force_terminal=True, highlight=False, markup=False, emoji=False)


def _status_text(line: str, width: int):
    """The status line as plain text (no markup, no highlighting), cropped to ``width`` columns."""
    from rich.text import Text

    if len(line) > width - 1:
        line = line[: max(width - 2, 0)] + "…"
    return Text(line, no_wrap=True, overflow="crop")


class _updating:
    """Keep the live status updating (with a note) while the block runs, e.g. during landing."""

    def __init__(self, live, view: LiveView, note: str) -> None:
        self.live, self.view, self.note = live, view, note
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)

    def _run(self) -> None:
        while not self._done.wait(0.25):
            self.live.update(_status_text(f"{self.note} | {self.view.line()}", self.live.console.width))

    def __enter__(self) -> "_updating":
        if self.live is not None:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is None:
            return
        self._done.set()
        self._thread.join(timeout=5.0)
        self.live.update(_status_text(self.view.line(), self.live.console.width))
        self.live.stop()


class FlightCpu:
    """Each part's CPU over the flight (from the world's start to the scenario's end), in % of one core.

    ``up`` is this process: the router, the status view and the supervisor. Where the total nears
    100 % times the machine's cores, every part queues and what the law sees gets old (docs/up.md).
    """

    def __init__(self) -> None:
        self._start: tuple[float, dict[str, float]] | None = None
        self.shares: dict[str, float] = {}

    def _sample(self, parts: dict[str, ChildProcess]) -> dict[str, float]:
        out = {"up": time.process_time()}
        for name, p in parts.items():
            if p.pid is not None and p.returncode is None:
                try:
                    out[name] = cpu_seconds(p.pid)
                except OSError:  # exited between the check and the read
                    pass
        return out

    def begin(self, parts: dict[str, ChildProcess]) -> None:
        if self._start is None:
            self._start = (time.monotonic(), self._sample(parts))

    def end(self, parts: dict[str, ChildProcess]) -> None:
        if self._start is None or self.shares:
            return
        t0, c0 = self._start
        wall = time.monotonic() - t0
        c1 = self._sample(parts)
        if wall > 0:
            self.shares = {n: round(100.0 * (c1[n] - c0[n]) / wall, 1) for n in c1 if n in c0}


def _supervise(parts: dict[str, ChildProcess], view: LiveView, sc: Scenario, stop: threading.Event,
               args: argparse.Namespace, live=None, cpu: FlightCpu | None = None) -> str | None:
    """Watch the run until the scenario ends, a part dies, bring-up times out, or a signal.

    Returns the failure, or None. On a terminal the status is one live line (rich); the
    parts' own output goes to their log files, so nothing else writes to the terminal
    while it is shown.
    """
    started = time.monotonic()
    last_line = 0.0
    speed_up = args.speed_up or sc.sitl.speed_up
    failure: str | None = None
    try:
        while not stop.wait(0.25):
            view.update_extrema()
            now = time.monotonic()
            if cpu is not None and view.world_running:
                cpu.begin(parts)
            if live is not None:
                live.update(_status_text(view.line(), live.console.width))
            elif now - last_line >= 5.0:
                log.info("%s", view.line())
                last_line = now
            dead = [p for p in parts.values() if p.returncode is not None]
            if dead:
                failure = f"{dead[0].name} exited unexpectedly (exit {dead[0].returncode})"
                break
            if not view.world_started and now - started > args.bringup_timeout:
                failure = (f"the vehicles were not all flying after {args.bringup_timeout:.0f} s "
                           f"(phases: {dict(Counter(view.phases.values()))})")
                break
            if view.world_started and not view.world_running:
                if cpu is not None:
                    cpu.end(parts)
                break
            if view.world_started and now - started > args.bringup_timeout + sc.run.duration_s / speed_up + 30:
                failure = "the scenario clock did not finish in time"
                break
    finally:
        if live is not None:
            live.update(_status_text(view.line(), live.console.width))
    if stop.is_set():
        log.info("interrupted at t = %.2f s: stopping the stack in order", view.world_st)
    elif failure is None:
        log.info("scenario finished at t = %.2f s; stopping the stack (the vehicles land)", view.world_st)
    return failure
