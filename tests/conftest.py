"""Fixtures shared by every test package: a Zenoh router on a free loopback port, and client sessions to it."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import pytest
import zenoh

from tests.support.router import client, router


@pytest.fixture
def zenoh_router() -> Iterator[str]:
    """An in-process router on a free port; yields its endpoint."""
    with router() as endpoint:
        yield endpoint


@pytest.fixture
def session_factory(zenoh_router: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Open client sessions connected to the router; all closed at teardown."""
    with contextlib.ExitStack() as opened:
        yield lambda: opened.enter_context(client(zenoh_router))
