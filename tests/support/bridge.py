"""Run the bridge as a subprocess, for tests and for the daemon/``up`` integration.

``BridgeProcess`` starts ``swarm-guidance bridge`` with explicit Zenoh endpoints and stops
it by its PID: SIGTERM (the controlled stop), then SIGKILL after a grace period. It never
signals anything it did not start. ``free_udp_base(n)`` finds n consecutive free UDP
ports on loopback for a stand-in's ``--port-base``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from guidance.runtime.ports import free_udp_base, free_udp_port
from guidance.runtime.signals import stop_child

__all__ = ["BridgeProcess", "free_udp_base", "free_udp_port"]




class BridgeProcess:
    """``swarm-guidance bridge SCENARIO ...`` in a child process, with its log in a file.

    Parameters
    ----------
    scenario : str
        Scenario name or path.
    connect : list of str
        Zenoh endpoints to connect to (e.g. a router on a free port), passed as ``--connect``.
    args : list of str
        Any further bridge flags (``--vehicle``, ``--count``, ``--backend``...).
    """

    def __init__(self, scenario: str | Path, connect: list[str], args: list[str] | None = None,
                 verbose: bool = True, env: dict[str, str] | None = None) -> None:
        # adapters.cli alone (the same parser as ``swarm-guidance bridge``), so that a broken
        # sibling subcommand cannot stop the bridge from starting.
        self.cmd = [sys.executable, "-m", "guidance", "bridge"] + (["-v"] if verbose else []) + [str(scenario)]
        for ep in connect:
            self.cmd += ["--connect", ep]
        self.cmd += list(args or [])
        self.env = dict(os.environ, **(env or {}))
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.NamedTemporaryFile(prefix="bridge-", suffix=".log", delete=False)
        self.log_path = Path(self._log.name)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def start(self) -> "BridgeProcess":
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=self.env,
                                     stdin=subprocess.DEVNULL)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def send_signal(self, sig: int = signal.SIGTERM) -> None:
        if self.alive():
            os.kill(self.proc.pid, sig)

    def stop(self, timeout: float = 30.0, sig: int = signal.SIGTERM) -> int:
        """Controlled stop (SIGTERM by PID), waiting up to ``timeout``; then SIGKILL. Returns the exit code."""
        if self.proc is None:
            return 0
        return stop_child(self.proc, timeout, sig)

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)

    def __enter__(self) -> "BridgeProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop(timeout=10.0)
        self._log.close()

    def wait_for_log(self, text: str, timeout: float) -> bool:
        """True once ``text`` appears in the log (bounded by ``timeout``)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in self.log_text():
                return True
            if not self.alive():
                return text in self.log_text()
            time.sleep(0.1)
        return False
