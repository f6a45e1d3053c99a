"""A real Zenoh router in the test process on a free loopback port, and client sessions to it."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import zenoh

from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config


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
    cfg = build_config("client", [endpoint], [])
    session = zenoh.open(cfg)
    try:
        yield session
    finally:
        session.close()


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 10.0) -> bool:
    """Wait (bounded) until some subscriber matches the publisher."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.01)
    return False


def cli_argv(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "guidance", *args]
