"""A controlled stop on SIGINT and SIGTERM, shared by every long-running command."""

from __future__ import annotations

import logging
import signal
import subprocess
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["stop_on_signals", "stop_child"]


@contextmanager
def stop_on_signals(log: logging.Logger | None = None,
                    on_stop: Callable[[], None] | None = None) -> Iterator[threading.Event]:
    """An event that SIGINT or SIGTERM sets while inside; the old handlers return after.

    The command's loop watches the event and winds down in order (flush, land, close the
    session) instead of dying in the middle of it. ``on_stop``, if given, is also called
    from the handler (for a loop that waits on something other than the event).
    """
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if log is not None:
            log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()
        if on_stop is not None:
            on_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def stop_child(proc: subprocess.Popen, timeout_s: float, sig: int = signal.SIGTERM,
               log: logging.Logger | None = None) -> int:
    """Stop a child we started, by its own PID: ``sig`` (a controlled stop), then SIGKILL
    if it has not exited after ``timeout_s``. Returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            if log is not None:
                log.error("pid %d did not stop within %.0f s: killing it", proc.pid, timeout_s)
            proc.kill()
            proc.wait(5)
    return proc.returncode
