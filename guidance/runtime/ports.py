"""Free ports on loopback, picked at run time (tests, benchmarks and ``up`` never assume one)."""

from __future__ import annotations

import random
import socket
from pathlib import Path

__all__ = ["free_tcp_port", "free_udp_port", "free_udp_base"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free right now on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free right now on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_udp_base(n: int, host: str = "127.0.0.1", tries: int = 100) -> int:
    """The first of ``n`` consecutive UDP ports on ``host`` that are all free right now.

    The block is picked at random outside the kernel's ephemeral port range where it can:
    ephemeral binds (a stand-in binds one per vehicle) land anywhere in that range, so a
    large block there is often broken, or taken between this check and its use.
    """
    lo, hi = _ephemeral_range()
    regions = [(a, b - n + 1) for a, b in ((10000, lo - 1), (hi + 1, 65535)) if b - a + 1 >= n]
    rng = random.Random()
    for attempt in range(tries):
        if regions and attempt < tries - 10:
            first, last = rng.choices(regions, weights=[b - a + 1 for a, b in regions])[0]
            base = rng.randint(first, last)
        else:  # the old way: start at a port the kernel just handed out
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind((host, 0))
                base = s.getsockname()[1]
        if base + n > 65536:
            continue
        socks = []
        try:
            for port in range(base, base + n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports on {host}")
