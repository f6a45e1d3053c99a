"""Run the stand-in as a subprocess for tests (the bridge's and the daemon's too).

Usage::

    from tests.support.sitl import sitl_process

    with sitl_process("paper-4.2a", count=5, args=["--autopilot", "ardupilot"]) as sitl:
        sitl.port_base          # vehicle i sends to 127.0.0.1:sitl.port_base + i
        sitl.url(i)             # "udpin://0.0.0.0:PORT" (MAVSDK) ...
        sitl.pymavlink_url(i)   # "udpin:127.0.0.1:PORT" (pymavlink)
        sitl.sysid(i), sitl.pid, sitl.lines (stdout so far)

Signature::

    sitl_process(scenario="paper-4.2a", *, count=None, args=(), port_base=None, world=False,
                 timeout_s=20.0) -> ContextManager[SitlProcess]

``port_base`` None picks ``count`` consecutive free UDP ports at run time. ``world=False``
passes ``--no-world`` (pass Zenoh flags such as ``--connect`` in ``args`` with
``world=True``). The context waits for the ``sitl: ready`` line (raising with the
child's output if it exits or times out first) and on exit stops the child by its PID:
SIGTERM, then SIGKILL after 5 s. It never signals anything it did not start.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from contextlib import contextmanager
from typing import Iterator, Sequence

from guidance.runtime.ports import free_udp_base
from guidance.runtime.signals import stop_child

__all__ = ["SitlProcess", "sitl_process", "free_udp_base"]




class SitlProcess:
    """A running ``swarm-guidance sitl`` child; see the module docstring."""

    def __init__(self, cmd: list[str], port_base: int, count: int, sysid_base: int) -> None:
        self.cmd = cmd
        self.port_base = port_base
        self.count = count
        self.sysid_base = sysid_base
        self.lines: list[str] = []
        self._ready = threading.Event()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.pid = self.proc.pid
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("sitl: ready"):
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout_s: float) -> None:
        if not self._ready.wait(timeout_s) or self.proc.poll() is not None:
            out = "\n".join(self.lines[-40:])
            self.stop()
            raise RuntimeError(f"sitl did not become ready ({' '.join(self.cmd)}):\n{out}")

    def port(self, i: int) -> int:
        return self.port_base + i

    def url(self, i: int) -> str:
        """MAVSDK connection URL for vehicle i."""
        return f"udpin://0.0.0.0:{self.port_base + i}"

    def pymavlink_url(self, i: int) -> str:
        return f"udpin:127.0.0.1:{self.port_base + i}"

    def sysid(self, i: int) -> int:
        return (self.sysid_base - 1 + i) % 255 + 1

    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout_s: float = 5.0) -> int:
        """SIGTERM the child (by PID), then SIGKILL after timeout_s; returns its exit code."""
        stop_child(self.proc, timeout_s)
        self._reader.join(timeout_s)
        if self.proc.stdout:
            self.proc.stdout.close()
        return self.proc.returncode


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
    sysid_base = 1
    if "--sysid-base" in args:
        sysid_base = int(args[args.index("--sysid-base") + 1])
    cmd = [sys.executable, "-m", "guidance", "sitl", scenario, "--port-base", str(base), "--summary-every", "2"]
    if count is not None:
        cmd += ["--count", str(count)]
    if not world:
        cmd.append("--no-world")
    cmd += args
    proc = SitlProcess(cmd, base, n, sysid_base)
    try:
        proc.wait_ready(timeout_s)
        yield proc
    finally:
        proc.stop()
