"""``swarm-guidance view [SCENARIO]`` and ``up --view``: the swarm live in Foxglove.

A Foxglove WebSocket server (foxglove-sdk, protocol ``foxglove.sdk.v1``: foxglove.websocket.v1 renamed; on
127.0.0.1:PORT, default 8765) fed by a Zenoh subscriber on ``{prefix}/**``: every state,
setpoint, target and obstacle sample goes through the same :class:`SceneTracker` as the run
logs, so the live topics are the run log's (``/swarm/scene`` SceneUpdate,
``/swarm/uav/{id}/fix`` LocationFix, ``/tf`` FrameTransform) at up to 10 Hz. In Foxglove:
Open connection, Foxglove WebSocket, ``ws://127.0.0.1:8765``; docs/foxglove-layout.json is
the layout (https://docs.foxglove.dev/docs/connecting-to-data/frameworks/custom).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time

import foxglove
import foxglove.channels as fc
import zenoh

from guidance.app.foxglove_scene import SCENE_TOPIC, TF_TOPIC, SceneTracker
from guidance.contracts.frames import GeoOrigin
from guidance.contracts.keys import Keys

__all__ = ["FoxgloveLive", "register", "cmd_view", "DEFAULT_PORT"]

log = logging.getLogger("guidance.view")
DEFAULT_PORT = 8765


class FoxgloveLive:
    """Serve one prefix of an open Zenoh session to Foxglove clients (the caller closes the session)."""

    def __init__(self, session: zenoh.Session, prefix: str, origin: GeoOrigin, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", rate_hz: float = 10.0) -> None:
        self.keys = Keys(prefix)
        self.tracker = SceneTracker(prefix, origin, rate_hz=rate_hz)
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name="swarm-guidance", host=host, port=port, context=self._context)
        self._channels: dict[str, object] = {}
        # The fixed topics exist before any client connects, so they are in the advertisement every
        # client gets on connecting. Made at the first sample instead, /tf once never reached a client
        # that connected at about that moment (30 s without it, on a loaded machine).
        for topic in (TF_TOPIC, SCENE_TOPIC):
            self._channel(topic)
        self._lock = threading.Lock()
        self.published = 0
        try:
            self._sub = session.declare_subscriber(self.keys.everything, self._on_sample)
        except BaseException:
            self._server.stop()  # not left serving without a feed
            raise

    @property
    def port(self) -> int:
        return int(self._server.port)

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            cls = fc.SceneUpdateChannel if topic == SCENE_TOPIC else (
                fc.FrameTransformChannel if topic == TF_TOPIC else fc.LocationFixChannel)
            ch = self._channels[topic] = cls(topic, context=self._context)
        return ch

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time()
        with self._lock:  # Zenoh may call from several threads; the tracker is not thread-safe
            out = self.tracker.observe(str(sample.key_expr), sample.payload.to_bytes(), now)
            for topic, msg in out:
                self._channel(topic).log(msg, log_time=int(now * 1e9))  # type: ignore[attr-defined]
                self.published += 1

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare: %s", exc)
        self._server.stop()


def register(sub: argparse._SubParsersAction) -> None:
    from guidance.runtime.zenoh_session import add_zenoh_arguments

    p = sub.add_parser("view", help="serve the swarm live to Foxglove (WebSocket): 3D scene, map, plots",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", help="scenario name or file: its prefix and geodetic origin "
                                               "(default: the default scenario)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, metavar="P",
                   help=f"WebSocket port on 127.0.0.1 (default {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until signalled)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    from guidance.contracts.scenario import DEFAULT_SCENARIO, load_scenario
    from guidance.runtime.signals import stop_on_signals
    from guidance.runtime.zenoh_session import config_from_args, open_session

    if not 0 <= args.port < 65536:
        print(f"swarm-guidance view: --port {args.port}: expected 0 to 65535", file=sys.stderr)
        return 2
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"swarm-guidance view: --duration {args.duration}: expected a positive time", file=sys.stderr)
        return 2
    sc = load_scenario(args.scenario or DEFAULT_SCENARIO)
    with stop_on_signals(log) as stop:
        session = open_session(config_from_args(args, sc))
        try:
            try:
                live = FoxgloveLive(session, sc.prefix, GeoOrigin.from_scenario(sc), port=args.port)
            except RuntimeError as exc:  # the port is taken
                print(f"swarm-guidance view: cannot serve on port {args.port}: {exc}", file=sys.stderr)
                return 2
            try:
                log.info("serving %s to Foxglove on ws://127.0.0.1:%d", sc.prefix, live.port)
                deadline = math.inf if args.duration is None else time.monotonic() + args.duration
                while not stop.is_set():  # bounded: a signal or the deadline
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    stop.wait(min(remaining, 0.5))
            finally:
                live.close()
        finally:
            session.close()
    return 0
