"""The stand-in (``swarm-guidance sitl``) as a child process for tests, on the shared launcher.

Usage::

    with sitl_process("paper-4.2a", count=5, args=["--autopilot", "ardupilot"]) as sitl:
        sitl.port_base          # vehicle i sends to 127.0.0.1:sitl.port_base + i
        sitl.url(i)             # "udpin://0.0.0.0:PORT" (MAVSDK) ...
        sitl.pymavlink_url(i)   # "udpin:127.0.0.1:PORT" (pymavlink)
        sitl.sysid(i), sitl.pid, sitl.lines (its output so far)

``port_base`` None picks ``count`` consecutive free UDP ports. ``world=False`` passes
``--no-world`` (pass Zenoh flags such as ``--connect`` in ``args`` with ``world=True``).
The context waits for the ready line and stops the child by its PID at exit (SIGTERM,
then SIGKILL after 5 s).
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from guidance.runtime.ports import free_udp_base
from guidance.runtime.processes import ChildProcess, cli_argv
from sitl.cli import READY_PREFIX
from sitl.config import sysid_for

__all__ = ["SitlProcess", "sitl_process"]


class SitlProcess(ChildProcess):
    """A ``swarm-guidance sitl`` child and its vehicles' addresses; see the module docstring."""

    def __init__(self, argv: list[str], port_base: int, count: int, sysid_base: int) -> None:
        super().__init__(argv, name="sitl")
        self.port_base = port_base
        self.count = count
        self.sysid_base = sysid_base

    @property
    def proc(self) -> subprocess.Popen:
        """The child's Popen (tests wait on it after signalling it themselves)."""
        assert self.popen is not None
        return self.popen

    @property
    def lines(self) -> list[str]:
        """Its output lines so far (kept after the context ends)."""
        return self.log_text().splitlines()

    def port(self, i: int) -> int:
        return self.port_base + i

    def url(self, i: int) -> str:
        """MAVSDK connection URL for vehicle i."""
        return f"udpin://0.0.0.0:{self.port_base + i}"

    def pymavlink_url(self, i: int) -> str:
        return f"udpin:127.0.0.1:{self.port_base + i}"

    def sysid(self, i: int) -> int:
        return sysid_for(self.sysid_base, i)

    def output(self) -> str:
        return self.log_text()


@contextmanager
def sitl_process(scenario: str = "paper-4.2a", *, count: int | None = None, args: Sequence[str] = (),
                 port_base: int | None = None, world: bool = False, timeout_s: float = 20.0) -> Iterator[SitlProcess]:
    """Start ``swarm-guidance sitl`` and wait until its vehicles are up; stop it by PID on exit."""
    args = list(args)
    n = count
    if n is None:
        from guidance.contracts.scenario import load_scenario

        n = load_scenario(scenario).count
    base = port_base if port_base is not None else free_udp_base(n)
    sysid_base = int(args[args.index("--sysid-base") + 1]) if "--sysid-base" in args else 1
    argv = cli_argv("sitl", scenario, "--port-base", str(base), "--summary-every", "2")
    if count is not None:
        argv += ["--count", str(count)]
    if not world:
        argv.append("--no-world")
    proc = SitlProcess(argv + args, base, n, sysid_base)
    try:
        proc.start().wait_ready(READY_PREFIX, timeout_s)
        yield proc
    finally:
        proc.stop(5.0)
        proc.cleanup()
