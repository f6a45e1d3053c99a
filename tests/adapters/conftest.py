"""Fixtures: a Zenoh router on a free loopback port, and client sessions to it."""

from __future__ import annotations

import pytest
import zenoh

from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config


@pytest.fixture
def zenoh_router():
    """An in-process router on a free port; yields its endpoint."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(router_config([ep])):
        yield ep


@pytest.fixture
def session_factory(zenoh_router):
    """Open client sessions connected to the router; all closed at teardown."""
    opened = []

    def make() -> zenoh.Session:
        s = zenoh.open(build_config("client", [zenoh_router], []))
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()
