"""The command-line contract (issue 10): a one-line error and a documented exit code, never a
traceback. Real commands as subprocesses; the Zenoh cases on a loopback port nothing listens on.

Exit codes (README, Command-line reference): 0 success, 1 criteria failed, 2 bad scenario,
arguments or input file, 3 a part failed (up), 4 the Zenoh session did not open, 130 interrupted.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from guidance.runtime.ports import free_tcp_port, free_udp_base
from tests.support.scenarios import flown_low
from tests.support.wait import wait_until

CMD = [sys.executable, "-m", "guidance"]


def _run(*args: str, timeout: float = 60, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, check=False)


def _one_line_error(proc: subprocess.CompletedProcess, command: str) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith(f"swarm-guidance {command}:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_version() -> None:
    proc = _run("--version")
    assert proc.returncode == 0 and re.fullmatch(r"swarm-guidance \d+\.\d+\.\d+\S*\n", proc.stdout), proc


@pytest.mark.parametrize("command", ["plot", "summary", "check", "replay"])
def test_a_missing_or_non_mcap_file_is_exit_2_in_one_line(command: str, tmp_path: Path) -> None:
    missing = _run(command, str(tmp_path / "nope.mcap"))
    assert missing.returncode == 2 and "cannot open" in _one_line_error(missing, command)
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a run log\n")
    proc = _run(command, str(bad))
    assert proc.returncode == 2 and "not an MCAP run log" in _one_line_error(proc, command)


@pytest.mark.parametrize("argv", [
    ["bridge", "paper-4.1"], ["daemon", "paper-4.1"], ["record", "paper-4.1", "--out", "{tmp}/r.mcap"],
    ["replay", "{log}"],
])
def test_no_router_is_exit_4_in_one_line(argv: list[str], tmp_path: Path) -> None:
    log = tmp_path / "sim.mcap"
    if "{log}" in argv:
        assert _run("-q", "simulate", "paper-4.1", "--out", str(log), "--no-progress").returncode == 0
    argv = [a.replace("{tmp}", str(tmp_path)).replace("{log}", str(log)) for a in argv]
    port = free_tcp_port()  # nothing listens there
    proc = _run(*argv, "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--cfg", "connect/timeout_ms:1000",
                timeout=60)
    assert proc.returncode == 4, proc.stderr
    assert "Zenoh session" in _one_line_error(proc, argv[0])


def test_logging_flags_after_the_subcommand() -> None:
    proc = _run("simulate", "paper-4.1", "-v", "--out", "none", "--no-progress")
    assert proc.returncode == 0 and "PASSED" in proc.stdout, proc.stderr
    assert "DEBUG" not in proc.stderr  # -v is INFO (the default), -vv DEBUG
    quiet = _run("simulate", "paper-4.1", "--out", "none", "--no-progress", "-q")
    assert quiet.returncode == 0 and "INFO" not in quiet.stderr


def test_a_bad_scenario_is_exit_2_in_one_line() -> None:
    proc = _run("simulate", "no-such-scenario")
    assert proc.returncode == 2
    _one_line_error(proc, "simulate")


def test_the_status_line_is_not_highlighted_and_does_not_wrap() -> None:
    from rich.console import Console

    from guidance.app.up import _status_console, _status_text

    line = "t=  1.00/8.0s (held) | taking_off:1 flying:2 | min sep 0.123m | " + "x" * 200
    buf = io.StringIO()
    console = _status_console(file=buf, width=80)
    console.print(_status_text(line, console.width))
    out = buf.getvalue()
    assert out.count("\n") == 1 and "\x1b[" not in out.replace("\x1b[0m", "")  # one line, no colours
    assert len(out.rstrip("\n")) <= 80
    # The old way (a plain str on a default console) colours "ff:1" as an IPv6 address.
    buf2 = io.StringIO()
    Console(file=buf2, force_terminal=True, width=80).print(line)
    assert "\x1b[" in buf2.getvalue() and buf2.getvalue().count("\n") > 1


def test_new_run_directories_do_not_overwrite(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from guidance.app.up import _new_run_dir

    monkeypatch.chdir(tmp_path)
    a = _new_run_dir("demo")
    a.mkdir(parents=True)
    b = _new_run_dir("demo")
    assert a != b and a.parent == b.parent == Path("runs") and a.name.startswith("demo-up-2")


def test_up_interrupted_is_130_not_failed_with_a_gcs_link_and_a_new_run_dir(tmp_path: Path) -> None:
    gcs_port = free_udp_base(1)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", gcs_port))
    gcs.settimeout(0.5)
    # In a session of its own, so that the SIGINT below can go to its whole process group, as a terminal's
    # Ctrl-C does: the parts must not get it (they would stop at once, vehicles in the air); up stops them in order.
    scenario = flown_low("paper-4.1", tmp_path / "scenario").path  # its name, and so its run directory's, unchanged
    proc = subprocess.Popen([*CMD, "up", scenario, "-v", "--no-status", "--gcs-port", str(gcs_port)],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])},
                            start_new_session=True)
    try:
        got: list[bytes] = []

        def heard() -> bool:
            try:
                got.append(gcs.recv(2048))
            except TimeoutError:
                return False
            return got[-1][:1] in (b"\xfd", b"\xfe")  # a MAVLink v2 / v1 frame

        assert wait_until(heard, 90, 0.0), "no MAVLink on the GCS port"
        runs = tmp_path / "runs"
        assert wait_until(lambda: any(runs.glob("paper-4.1-up-*/bridge.log")), 30, 0.2), "no new run directory"
        run_dir = next(runs.glob("paper-4.1-up-*"))
        assert wait_until(lambda: "-> flying" in (run_dir / "bridge.log").read_text(), 120, 0.2), "never flying"
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGINT)  # the group this test made for it (its session): up and nothing else of ours
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        gcs.close()
    assert proc.returncode == 130, err[-3000:]
    assert "Traceback" not in err and "interrupted at t =" in err and "FAILED" not in out + err
    assert "the vehicles landed" in err, err[-2000:]  # the bridge landed them: the Ctrl-C did not reach the parts
    assert "-> landed" in (run_dir / "bridge.log").read_text()
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["interrupted"] is True and s["passed"] is None and s["failure"] is None
    assert s["duration_s"] <= s["interrupted_at_s"] + 1e-9
