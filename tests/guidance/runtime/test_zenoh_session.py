"""The shared Zenoh layer and the router command, over real sessions on loopback."""

from __future__ import annotations

import argparse
import signal
import threading
import time

import pytest
import zenoh

from guidance.runtime.processes import ChildProcess, cli_argv
from guidance.runtime.zenoh_session import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    build_config,
    config_from_args,
    free_tcp_port,
)


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap)
    return ap.parse_args(argv)


def test_defaults_connect_to_local_router_with_scouting_off() -> None:
    cfg = config_from_args(parse([]))
    assert DEFAULT_ENDPOINT in cfg.get_json("connect/endpoints")
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("mode") == '"client"'


def test_flags_override_and_cfg_inserts() -> None:
    cfg = config_from_args(parse(["--mode", "client", "--connect", "tcp/127.0.0.1:1", "--cfg",
                                  "transport/link/tx/lease:1000"]))
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tcp/127.0.0.1:1"]'
    assert cfg.get_json("transport/link/tx/lease") == "1000"
    with pytest.raises(ValueError, match="KEY:VALUE"):
        config_from_args(parse(["--cfg", "nonsense"]))


def test_router_command_relays_between_clients() -> None:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = ChildProcess(cli_argv("router", "--listen", ep), name="router").start()
    try:
        proc.wait_ready("router listening on", 30)
        got: list[bytes] = []
        arrived = threading.Event()

        def on_sample(s: zenoh.Sample) -> None:
            got.append(s.payload.to_bytes())
            arrived.set()

        with zenoh.open(build_config("client", [ep], None)) as a, zenoh.open(build_config("client", [ep], None)) as b:
            sub = b.declare_subscriber("swarm/t/**", on_sample)
            deadline = time.monotonic() + 5
            while not arrived.is_set() and time.monotonic() < deadline:
                a.put("swarm/t/x", b"hello")
                arrived.wait(0.1)
            sub.undeclare()
        assert got and got[0] == b"hello"
    finally:
        rc = proc.stop(10, signal.SIGTERM)
        proc.cleanup()
    assert rc == 0, proc.log_text()


def test_two_parts_with_default_settings_meet_through_a_router() -> None:
    """The default mode must work through a router (two peers that do not listen do not)."""
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    from guidance.runtime.zenoh_session import router_config

    got: list[bytes] = []
    arrived = threading.Event()
    with zenoh.open(router_config([ep])):
        a_cfg, b_cfg = config_from_args(parse(["--connect", ep])), config_from_args(parse(["--connect", ep]))
        with zenoh.open(a_cfg) as a, zenoh.open(b_cfg) as b:
            sub = b.declare_subscriber("swarm/t/**", lambda s: (got.append(s.payload.to_bytes()), arrived.set()))
            deadline = time.monotonic() + 5
            while not arrived.is_set() and time.monotonic() < deadline:
                a.put("swarm/t/x", b"default")
                arrived.wait(0.1)
            sub.undeclare()
    assert got and got[0] == b"default"
