"""Child processes (``python -m guidance CMD ...`` or any argv), their log files, and a stop by their own PID.

The one launcher behind ``up``'s parts, the benchmarks and the test helpers. See docs/architecture.md.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from guidance.runtime.signals import stop_child

__all__ = ["ChildProcess", "cli_argv", "cpu_seconds", "daemon_command", "poll_until", "start_daemon"]

_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) the process ``pid`` has used so far (Linux ``/proc``)."""
    # The command name in field 2 may contain spaces or ')': split after the last ')'.
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS_PER_S  # utime + stime


def poll_until(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.05,
               give_up: Callable[[], object] | None = None) -> bool:
    """Poll ``predicate`` every ``interval_s`` (s) until it holds, ``give_up()`` holds or ``timeout_s`` (s) passes.

    Returns whether it holds; it is checked once more at the end, so a condition that holds
    just as time runs out (or as the wait gives up) still counts.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if give_up is not None and give_up():
            break
        time.sleep(interval_s)
    return bool(predicate())


def cli_argv(*args: str) -> list[str]:
    """The argv of ``python -m guidance ARGS...`` with this interpreter."""
    return [sys.executable, "-m", "guidance", *args]


def daemon_command(scenario: str, connect: str | None = None, extra: Sequence[str] | None = None) -> list[str]:
    """The argv of a daemon child (``python -m guidance daemon SCENARIO ...``), a client of ``connect`` if given."""
    argv = cli_argv("daemon", scenario)
    if connect is not None:
        argv += ["--mode", "client", "--connect", connect]
    return argv + list(extra or [])


class ChildProcess:
    """One child process, its stdout and stderr in a log file; only this child is ever signalled.

    Parameters
    ----------
    argv : sequence of str
        The command line (e.g. from :func:`cli_argv`).
    log_path : Path, optional
        Where its output goes (truncated at start); a temporary file if None (see :meth:`cleanup`).
    name : str, optional
        For log lines and messages (default: the guidance subcommand, else the program).
    env : mapping, optional
        Variables added to this process's environment (``PYTHONUNBUFFERED=1`` is always set).
    cwd : Path, optional
        The child's working directory.

    ``with ChildProcess(argv) as p:`` starts it (unless already started) and stops it at exit.
    """

    def __init__(self, argv: Sequence[str], log_path: Path | None = None, *, name: str | None = None,
                 env: Mapping[str, str] | None = None, cwd: Path | None = None) -> None:
        self.argv = [str(a) for a in argv]
        guidance_cmd = self.argv[1:3] == ["-m", "guidance"] and len(self.argv) > 3
        self.name = name or (next((a for a in self.argv[3:] if not a.startswith("-")), "guidance") if guidance_cmd
                             else Path(self.argv[0]).name)
        self.log_path = Path(log_path) if log_path is not None else None
        self._temporary_log = log_path is None
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.cwd = cwd
        self.popen: subprocess.Popen | None = None
        self._kept_text: str | None = None  # the log's text once a temporary log is removed
        self._stop_signal: int | None = None  # the signal stop() sent for a controlled stop

    def start(self, log: logging.Logger | None = None) -> "ChildProcess":
        """Start the child (once); with ``log``, say so with its PID. Returns self."""
        if self.popen is not None:
            raise RuntimeError(f"{self.name} was already started (pid {self.popen.pid})")
        if self.log_path is None:
            fd, name = tempfile.mkstemp(prefix=f"guidance-{self.name}-", suffix=".log")
            os.close(fd)
            self.log_path = Path(name)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb") as out:  # the child keeps its own descriptor
            # A process group of its own: a terminal's Ctrl-C (SIGINT to the foreground group) reaches only
            # the parent, which then stops its children in order (the bridge lands the vehicles first).
            self.popen = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                          env=self.env, cwd=self.cwd, process_group=0)
        if log is not None:
            log.info("started %s (pid %d): %s", self.name, self.popen.pid, " ".join(self.argv[3:]))
        return self

    @property
    def pid(self) -> int | None:
        return None if self.popen is None else self.popen.pid

    @property
    def returncode(self) -> int | None:
        """The exit code, or None while it runs (or before it started)."""
        return None if self.popen is None else self.popen.poll()

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def failed(self) -> bool:
        """It exited with an error: not 0, and not the signal a controlled stop sent it (a child
        stopped while it still started, before its handler was installed, dies of that signal)."""
        rc = self.returncode
        return rc not in (0, None) and not (self._stop_signal is not None and rc == -self._stop_signal)

    def log_text(self) -> str:
        """Everything the child has written so far ("" before it started)."""
        if self._kept_text is not None:
            return self._kept_text
        if self.log_path is None:
            return ""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = 15) -> str:
        """The last ``lines`` lines of its log."""
        return "\n".join(self.log_text().splitlines()[-lines:])

    def wait_for(self, predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.05) -> bool:
        """Poll ``predicate`` until it holds (True), the child exits or ``timeout_s`` (s) passes (its last value)."""
        return poll_until(predicate, timeout_s, interval_s, give_up=lambda: not self.alive())

    def wait_for_log(self, text: str, timeout_s: float = 10.0) -> bool:
        """Whether ``text`` appears in the log within ``timeout_s`` (s), or by the time the child exits."""
        return self.wait_for(lambda: text in self.log_text(), timeout_s)

    def wait_ready(self, text: str, timeout_s: float) -> None:
        """Wait for ``text`` in the log; if it exits or times out first, stop it and raise with its log tail."""
        if self.wait_for_log(text, timeout_s) and self.alive():
            return
        self.stop(5.0)
        raise RuntimeError(f"{self.name} did not become ready ({' '.join(self.argv)}), "
                           f"exit {self.returncode}:\n{self.tail(40)}")

    def wait(self, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` (s) for it to exit by itself; its exit code, or None if it still runs."""
        if self.popen is None:
            return None
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def send_signal(self, sig: int = signal.SIGTERM) -> None:
        """Signal the child by its PID, if it runs."""
        if self.alive():
            self.popen.send_signal(sig)

    def stop(self, timeout_s: float = 10.0, sig: int = signal.SIGTERM, log: logging.Logger | None = None) -> int | None:
        """``sig`` by PID (a controlled stop), SIGKILL after ``timeout_s`` (s); its exit code (None if never started)."""
        if self.popen is None:
            return None
        if self.popen.poll() is None:
            self._stop_signal = sig
        rc = stop_child(self.popen, timeout_s, sig, log=log)
        if log is not None:
            log.info("%s stopped (exit %s)", self.name, rc)
        return rc

    def cleanup(self) -> None:
        """Remove the log file if it was a temporary one (its text stays readable by :meth:`log_text`)."""
        if self._temporary_log and self.log_path is not None and self._kept_text is None:
            self._kept_text = self.log_text()
            self.log_path.unlink(missing_ok=True)

    def __enter__(self) -> "ChildProcess":
        return self if self.popen is not None else self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_daemon(scenario: str, connect: str | None = None, extra: Sequence[str] | None = None,
                 env: Mapping[str, str] | None = None, log_path: Path | None = None) -> ChildProcess:
    """A started daemon child (see :func:`daemon_command`); its log is a temporary file unless ``log_path``."""
    return ChildProcess(daemon_command(scenario, connect, extra), log_path, name="daemon", env=env).start()
