"""``swarm-guidance bridge`` as a child process for tests, on the shared launcher (guidance.runtime.processes)."""

from __future__ import annotations

import signal
from collections.abc import Mapping
from pathlib import Path

from guidance.runtime.processes import ChildProcess, cli_argv

__all__ = ["BridgeProcess"]


class BridgeProcess(ChildProcess):
    """``swarm-guidance bridge SCENARIO --connect EP ... ARGS`` with its log in a temporary file.

    Parameters
    ----------
    scenario : str or Path
        Scenario name or path.
    connect : list of str
        Zenoh endpoints to connect to (e.g. a router on a free port), passed as ``--connect``.
    args : list of str
        Any further bridge flags (``--vehicle``, ``--count``, ``--backend``...).
    """

    def __init__(self, scenario: str | Path, connect: list[str], args: list[str] | None = None,
                 verbose: bool = True, env: Mapping[str, str] | None = None) -> None:
        argv = cli_argv("bridge", *(["-v"] if verbose else []), str(scenario))
        for ep in connect:
            argv += ["--connect", ep]
        super().__init__(argv + list(args or []), name="bridge", env=env)

    def stop(self, timeout: float = 30.0, sig: int = signal.SIGTERM) -> int:
        """Controlled stop (``sig`` by PID), SIGKILL after ``timeout`` (s); the exit code (0 if never started)."""
        rc = super().stop(timeout, sig)
        return 0 if rc is None else rc

    def __exit__(self, *exc: object) -> None:
        self.stop(timeout=10.0)
        self.cleanup()
