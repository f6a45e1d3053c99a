"""guidance.runtime.processes: what counts as a child that failed."""

from __future__ import annotations

import signal
import sys

from guidance.runtime.processes import ChildProcess


def test_a_child_stopped_before_its_handler_is_not_a_failure_but_a_crash_is() -> None:
    # No SIGTERM handler (a part still importing when the run is stopped): it dies of the signal we sent.
    sleeper = ChildProcess([sys.executable, "-c", "import time; time.sleep(30)"], name="sleeper").start()
    assert sleeper.stop(timeout_s=10.0) == -signal.SIGTERM
    assert not sleeper.failed()
    # The same signal from elsewhere, or an error exit, is a failure.
    killed = ChildProcess([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGTERM)"],
                          name="killed").start()
    killed.popen.wait(timeout=30)
    assert killed.returncode == -signal.SIGTERM and killed.failed()
    bad = ChildProcess([sys.executable, "-c", "raise SystemExit(3)"], name="bad").start()
    bad.popen.wait(timeout=30)
    assert bad.stop() == 3 and bad.failed()
