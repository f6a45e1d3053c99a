"""A real Zenoh router in the test process on a free loopback port, and client sessions to it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import zenoh

from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config
from tests.support.wait import wait_until

__all__ = ["client", "router", "wait_matching"]


@contextlib.contextmanager
def router() -> Iterator[str]:
    """Yield the endpoint of a router running in this process (closed at exit)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(router_config([endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


@contextlib.contextmanager
def client(endpoint: str) -> Iterator[zenoh.Session]:
    """A client session connected to ``endpoint`` (closed at exit)."""
    session = zenoh.open(build_config("client", [endpoint], []))
    try:
        yield session
    finally:
        session.close()


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 10.0) -> bool:
    """Wait (bounded, ``timeout_s`` s) until some subscriber matches the publisher."""
    return wait_until(lambda: publisher.matching_status.matching, timeout_s, 0.01)
