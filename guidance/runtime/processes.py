"""Run ``swarm-guidance daemon`` as a child process and stop it by its PID.

For tests, benchmarks and the ``up`` supervisor::

    with DaemonProcess.start("paper-4.2a", connect="tcp/127.0.0.1:7447", extra=["--uavs", "1-2"]) as d:
        ...
    d.returncode  # 0 after a clean SIGTERM

The child is started as ``python -m guidance daemon ...`` with this interpreter, in
client mode toward ``connect`` unless ``extra`` says otherwise. Only this child is ever
signalled, by its own PID: first SIGTERM, then SIGKILL if it has not exited in time.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from guidance.runtime.signals import stop_child

__all__ = ["DaemonProcess", "daemon_command"]


def daemon_command(scenario: str, connect: str | None = None, extra: list[str] | None = None) -> list[str]:
    """The argv of a daemon child (``python -m guidance daemon SCENARIO ...``)."""
    argv = [sys.executable, "-m", "guidance", "daemon", scenario]
    if connect is not None:
        argv += ["--mode", "client", "--connect", connect]
    return argv + list(extra or [])


class DaemonProcess:
    """A running daemon child; its stderr goes to a temporary file readable by :meth:`log_text`."""

    def __init__(self, popen: subprocess.Popen, log_path: Path) -> None:
        self.popen = popen
        self.pid = popen.pid
        self.log_path = log_path
        self.returncode: int | None = None

    @classmethod
    def start(cls, scenario: str, connect: str | None = None, extra: list[str] | None = None,
              env: dict[str, str] | None = None) -> "DaemonProcess":
        fd, name = tempfile.mkstemp(prefix="guidance-daemon-", suffix=".log")
        with os.fdopen(fd, "wb") as log:
            popen = subprocess.Popen(daemon_command(scenario, connect, extra), stdin=subprocess.DEVNULL,
                                     stdout=log, stderr=subprocess.STDOUT, env=env)
        return cls(popen, Path(name))

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, timeout_s: float = 10.0) -> bool:
        """Wait until ``text`` appears in the child's log (False on timeout or exit)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log_text():
                return True
            if self.popen.poll() is not None:
                return text in self.log_text()
            time.sleep(0.05)
        return False

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout_s: float) -> int | None:
        try:
            self.returncode = self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None
        return self.returncode

    def stop(self, timeout_s: float = 10.0, sig: int = signal.SIGTERM) -> int:
        """Signal the child by PID, wait for it, SIGKILL it after ``timeout_s``; its exit code."""
        self.returncode = stop_child(self.popen, timeout_s, sig)
        return self.returncode

    def __enter__(self) -> "DaemonProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def cleanup(self) -> None:
        self.log_path.unlink(missing_ok=True)
