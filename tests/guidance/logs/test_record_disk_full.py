"""record on a full disk: a clear one-line error and exit 1, while the rest of the swarm's traffic goes on.

The full disk is real: the recorder runs in a mount namespace of its own (``unshare -m``,
private propagation) with a 64 KiB tmpfs mounted over its output directory, so its writes
end in the kernel's ENOSPC. RLIMIT_FSIZE would not do: exceeding it sends SIGXFSZ (the
process dies without a word) or, ignored, gives EFBIG, which is not what a full disk says.
The mount disappears with the namespace when the recorder exits. Skipped where mount
namespaces cannot be made (not root, or no ``unshare``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.runtime.processes import ChildProcess
from tests.support.router import client, router
from tests.support.wait import wait_until

PREFIX = "swarm/full-test"
KEYS = Keys(PREFIX)


def _mount_namespaces() -> str | None:
    if shutil.which("unshare") is None:
        return "no `unshare` (util-linux)"
    if os.geteuid() != 0:
        return "mounting a tmpfs in a mount namespace needs root (CAP_SYS_ADMIN)"
    r = subprocess.run(["unshare", "-m", "--propagation", "private", "true"], capture_output=True, text=True, timeout=10)
    return None if r.returncode == 0 else f"`unshare -m` refused: {r.stderr.strip()}"


UNAVAILABLE = _mount_namespaces()


@pytest.mark.skipif(UNAVAILABLE is not None, reason=f"no mount namespace here: {UNAVAILABLE}")
def test_full_disk_stops_the_recorder_with_a_clear_error_and_nothing_else(tmp_path: Path) -> None:
    full = tmp_path / "full"
    full.mkdir()
    with router() as ep, client(ep) as pub, client(ep) as other:
        got = []
        sub = other.declare_subscriber(KEYS.state("*"), lambda s: got.append(time.monotonic()))
        cmd = (f"mount -t tmpfs -o size=64k sgfull {full} && exec {sys.executable} -m guidance record --prefix {PREFIX} "
               f"--out {full}/run.mcap --flush-s 0.1 --mode client --connect {ep}")
        rec = ChildProcess(["unshare", "-m", "--propagation", "private", "sh", "-c", cmd], tmp_path / "record.log",
                           name="record").start()
        stop = threading.Event()

        def publish() -> None:  # a swarm's states, incompressible enough to fill 64 KiB in a few seconds
            k = 0
            while not stop.wait(0.002):
                k += 1
                pub.put(KEYS.state(k % 50), wire.encode(wire.UavState(t=time.time(), id=k % 50, x=k * 0.123456789,
                                                                       y=-k * 0.987654321, vx=1.0, vy=0.0)))
        th = threading.Thread(target=publish, daemon=True)
        th.start()
        try:
            rc = rec.wait(60.0)
            n_at_exit = len(got)
            # the rest goes on: traffic still flows after the recorder is gone
            assert wait_until(lambda: len(got) > n_at_exit + 100, 10.0), "traffic stopped with the recorder"
        finally:
            stop.set()
            th.join(5.0)
            rec.stop(5.0)
            sub.undeclare()
    text = rec.log_text()
    assert rc == 1, text[-2000:]
    assert "Traceback" not in text, text[-2000:]
    errors = [line for line in text.splitlines() if line.startswith("swarm-guidance record:")]
    assert len(errors) == 1 and "No space left on device" in errors[0], text[-2000:]
    assert not (full / "run.mcap").exists()  # the tmpfs was the namespace's alone: gone with it
