"""``up --signing-key``: the whole stack over signed MAVLink 2, on real processes, Zenoh and UDP on loopback.

The stand-in, holding the key, takes nothing unsigned but RADIO_STATUS / RADIO (ArduPilot's
accept list; mavlink.io guide/message_signing.html) and counts what it refuses; its last
summary line (``sitl.log``) carries the signing counters. A run that passes its criteria
with zero unsigned packets refused or accepted at the vehicles shows the bridge signed
everything it sent, setpoints included, and accepted the vehicles' signed telemetry: that
run is tests/guidance/app/test_up_secure.py's, signed and over mutual TLS at once.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
from pathlib import Path

import pytest

from guidance.runtime.processes import cli_argv
from guidance.runtime.signals import stop_child
from tests.guidance.app.test_up import _alive

KEY_HEX = "a5" * 32


def run_up(*args: str, timeout: float) -> tuple[int, str, str]:
    """``guidance up ARGS`` to its end: (exit code, stdout, stderr). Past ``timeout`` (s) it is stopped
    (SIGTERM: its ordered stop, SIGKILL after 30 s), then any part it started (``started X (pid N)``
    in its log) still running is killed by that PID, and the test fails."""
    proc = subprocess.Popen(cli_argv("up", *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        stop_child(proc, 30.0)
        out, err = proc.communicate()
        for pid in map(int, re.findall(r"started \w+ \(pid (\d+)\)", err)):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        pytest.fail(f"up did not finish within {timeout:.0f} s: {err[-3000:]}")
    return proc.returncode, out, err


@pytest.mark.parametrize("vehicles", ["external", "px4-sitl", "ardupilot-sitl"])
def test_a_signing_key_with_vehicles_up_cannot_sign_is_refused_in_one_line(tmp_path: Path, vehicles: str) -> None:
    """``up`` sends no SETUP_SIGNING: a real SITL or external vehicles would stay unsigned and the signed
    bridge would drop all their telemetry. Refused before anything starts (exit 2, one line)."""
    args = ["paper-4.2a", "--vehicles", vehicles, "--signing-key", KEY_HEX, "--no-status", "--out", str(tmp_path / "r")]
    if vehicles != "external":
        args += ["--sitl-bin", str(tmp_path / "no-such-sitl")]
    rc, _, err = run_up(*args, timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert "a signing key goes with --vehicles sitl" in lines[0] and "Traceback" not in err
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").glob("*.log"))  # nothing was started
