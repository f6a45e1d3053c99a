"""The live view: a real Foxglove WebSocket client (foxglove.websocket.v1 protocol, Python websockets)
against ``swarm-guidance view`` and ``up --view``, while a swarm flies, all on loopback.

Protocol: https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md (the server sends
``serverInfo`` and ``advertise``; the client ``subscribe``s; a message is binary opcode 0x01,
subscription id u32 LE, log time u64 LE, then the payload).
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import websockets
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.runtime.ports import free_tcp_port
from guidance.runtime.processes import ChildProcess, cli_argv
from tests.support.router import client, router
from tests.support.scenarios import flown_low

CMD = [sys.executable, "-m", "guidance"]
# foxglove-sdk's server names the protocol foxglove.sdk.v1: foxglove.websocket.v1 renamed, the same
# messages (Foxglove's stance, github.com/orgs/foxglove/discussions/1131, as quoted in
# lichtblick-suite/lichtblick#819; the bridge's move to it: foxglove/ros-foxglove-bridge#382). The
# Foxglove app offers both names, as this client does; the server rejects the old name alone (HTTP 400).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _message_class(channel: dict) -> type:
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _collect(url: str, want: set[str], timeout_s: float) -> dict[str, list]:
    """Connect, subscribe to every advertised channel, and decode messages until every schema
    name in ``want`` has been received (or the timeout)."""
    got: dict[str, list] = {}
    channels: dict[int, dict] = {}
    subs: dict[int, int] = {}
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        while time.monotonic() < deadline and not want <= set(got):
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf", ch
                        ch["cls"] = _message_class(ch)
                        channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["id"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert frame[0] == 0x01, frame[:1]
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            ch = channels[subs[sid]]
            got.setdefault(ch["schemaName"], []).append((ch["topic"], log_time, ch["cls"].FromString(frame[13:])))
    return got


def _fly(session: zenoh.Session, keys: Keys, stop: threading.Event) -> None:
    """A stand-in swarm: three UAVs circling the target, an obstacle, at 20 Hz, bounded by ``stop``."""
    k = 0
    while not stop.wait(0.05) and k < 2000:
        now, a = time.time(), 0.1 * k
        for i in (1, 2, 3):
            x, y = 5 * math.cos(a + i), 5 * math.sin(a + i)
            session.put(keys.state(i), wire.encode(wire.UavState(t=now, id=i, x=x, y=y, z=-10.0, vx=0.0, vy=0.0)),
                        encoding=wire.encoding_of(wire.UavState))
            session.put(keys.setpoint(i), wire.encode(wire.Setpoint(t=now, id=i, vx=-y, vy=x, branch="tracking")),
                        encoding=wire.encoding_of(wire.Setpoint))
        session.put(keys.target, wire.encode(wire.Target(t=now, x=0.0, y=0.0, vx=0.0, vy=0.0)))
        session.put(keys.obstacle("rock"), wire.encode(wire.ObstacleState(t=now, name="rock", x=2.0, y=2.0, vx=0.0,
                                                                         vy=0.0, radius=0.7)))
        k += 1


WANT = {"foxglove.SceneUpdate", "foxglove.LocationFix", "foxglove.FrameTransform"}


def test_view_serves_scene_and_fixes_to_a_foxglove_client(tmp_path: Path) -> None:
    port = free_tcp_port()
    keys = Keys("swarm/paper-4.1")  # view paper-4.1 listens on this scenario's prefix
    with router() as ep, client(ep) as ps:
        view = ChildProcess(cli_argv("view", "paper-4.1", "--port", str(port), "--mode", "client", "--connect", ep),
                            tmp_path / "view.log", name="view").start()
        stop = threading.Event()
        flyer = threading.Thread(target=_fly, args=(ps, keys, stop), daemon=True)
        try:
            view.wait_ready("serving", 20)
            flyer.start()
            got = asyncio.run(_collect(f"ws://127.0.0.1:{port}", WANT, 30))
        finally:
            stop.set()
            flyer.join(5)
            view.stop(10, signal.SIGINT)
    assert view.returncode == 0, (tmp_path / "view.log").read_text()[-2000:]
    assert WANT <= set(got), set(got)
    topic, _t, scene = got["foxglove.SceneUpdate"][-1]
    assert topic == "/swarm/scene"
    ids = {e.id: e for e in scene.entities}
    assert {"uav/1", "uav/2", "uav/3", "target", "obstacle/rock"} <= set(ids)
    assert ids["obstacle/rock"].cylinders[0].size.x == 1.4  # a cylinder of its radius
    assert ids["uav/1"].arrows and ids["uav/1"].arrows[0].shaft_length == pytest.approx(5.0)  # the setpoint, 1 m per m/s
    fixes = {t for t, _, _ in got["foxglove.LocationFix"]}
    assert fixes <= {"/swarm/uav/1/fix", "/swarm/uav/2/fix", "/swarm/uav/3/fix"} and fixes
    fix = got["foxglove.LocationFix"][-1][2]
    assert abs(fix.latitude - 47.397742) < 1e-3 and abs(fix.altitude - 498.0) < 0.1  # from the default origin


def test_up_view_serves_the_live_stack(tmp_path: Path) -> None:
    port = free_tcp_port()
    scenario = flown_low("paper-4.1", tmp_path).path
    proc = subprocess.Popen([*CMD, "up", scenario, "--view", str(port), "--no-status", "--out", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])})
    try:
        got: dict = {}
        deadline = time.monotonic() + 120

        def all_three() -> bool:
            if not WANT <= set(got):
                return False
            return {"uav/1", "uav/2", "uav/3"} <= {e.id for e in got["foxglove.SceneUpdate"][-1][2].entities}

        while time.monotonic() < deadline and not all_three():  # bounded: until the three stand-ins report
            try:
                got = asyncio.run(_collect(f"ws://127.0.0.1:{port}", WANT, 20))
            except (OSError, websockets.exceptions.WebSocketException):
                time.sleep(0.5)  # the server is not up yet
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert WANT <= set(got), set(got)
    assert proc.returncode in (0, 130), err[-3000:]
    scene = got["foxglove.SceneUpdate"][-1][2]
    assert {"uav/1", "uav/2", "uav/3", "target"} <= {e.id for e in scene.entities}
    # The live run's log (its recorder's: status, metrics, liveliness, inputs too) opens in Foxglove as well.
    from guidance.app.foxglove_check import foxglove_problems

    run_log = tmp_path / "run" / "run.mcap"
    assert foxglove_problems(run_log) == []
