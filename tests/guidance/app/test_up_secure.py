"""``up`` with the scenario's ``[security]`` on: the whole stack over mutual TLS with access control.

The same run and the same criteria as the open ``up paper-4.2a`` (tests/guidance/app/test_up.py),
with every part on its own certificate (made in the run directory) and the router's
default-deny access control: if any part's puts were refused (a missing allow rule), the
run would not fly or would fail its criteria, and the replay check would find no ticks.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from guidance.app.up import LocalStack
from guidance.contracts.scenario import ScenarioError, Security, load_scenario, resolve_scenario_path
from guidance.runtime.security.profile import UP_PARTS, write_profile
from tests.guidance.app.test_up import _alive
from tests.guidance.app.test_up_signed import KEY_HEX, run_up
from tests.support.scenarios import flown_low


def test_secure_and_signed_up_paper_4_2a_passes_like_the_open_one(tmp_path: Path) -> None:
    """Both halves of the secure stack in one run (each live run costs ~40 s of the suite): Zenoh over
    mutual TLS with access control, and every MAVLink link signed (the key from ``--signing-key-file``, handed
    to the stand-in and the bridge in their environments, never on a command line)."""
    scenario = flown_low("paper-4.2a", tmp_path, extra_toml="[security]\nenabled = true\n").path
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY_HEX + "\n")
    key_file.chmod(0o600)
    run = tmp_path / "run"
    rc, stdout, stderr = run_up(scenario, "--json", "--out", str(run), "--no-status",
                                "--signing-key-file", str(key_file), timeout=240)
    proc = subprocess.CompletedProcess([], rc, stdout, stderr)
    s = json.loads(stdout) if stdout.strip() else {}
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)\)", stderr)]
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert s["passed"] is True and s["failure"] is None
    assert s["min_separation_m"] > 0 and s["min_clearance_m"] > 0
    assert s["capture_time_s"] is not None and s["capture_time_s"] < 2.0
    assert min(s["final_distance_m"]) < 0.2
    assert len(pids) == 4 and not [p for p in pids if _alive(p)]
    assert KEY_HEX not in stderr  # up logs every part's command line: the key is in none of them
    assert re.search(r"Zenoh router on tls/127\.0\.0\.1:\d+ \(secure profile", proc.stderr), proc.stderr[-2000:]
    # Each part ran as its own identity, from the profile up made in the run directory.
    for part, identity in (("record", "record"), ("sitl", "world"), ("daemon", "daemon"), ("bridge", "bridge")):
        line = next(ln for ln in proc.stderr.splitlines() if f"started {part} (pid" in ln)
        assert f"--zenoh-config {run / 'certs' / identity}.json5" in line and "--connect tls/127.0.0.1:" in line, line
    router = json.loads("\n".join(ln for ln in (run / "certs" / "router.json5").read_text().splitlines()
                                  if not ln.startswith("//")))
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    # up's profile is for this run only: nothing can be signed with its CA afterwards
    assert (run / "certs" / "ca.pem").is_file() and not (run / "certs" / "ca-key.pem").exists()
    assert (run / "bridge.log").read_text().count("-> landed") == 3
    chk = subprocess.run([sys.executable, "-m", "guidance", "-q", "check", str(run / "run.mcap"), "--json"],
                         capture_output=True, text=True, timeout=120)
    c = json.loads(chk.stdout)
    assert chk.returncode == 0 and c["agrees"] and c["ticks"] > 100, c
    # Signed end to end: the stand-in took every setpoint signed and refused nothing (its last summary line).
    last = [ln for ln in (run / "sitl.log").read_text().splitlines() if "sitl: stopped;" in ln]
    assert last
    m = re.search(r"setpoints (\d+) .* signed: unsigned-rejected (\d+) unsigned-accepted (\d+) "
                  r"bad-signature (\d+) replayed (\d+) too-old (\d+)", last[-1])
    assert m, last[-1]
    setpoints, *refused = map(int, m.groups())
    assert setpoints > 100 and refused == [0, 0, 0, 0, 0], last[-1]


def test_a_given_profile_is_checked_before_anything_starts(tmp_path: Path) -> None:
    sc = load_scenario("paper-4.2a")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ScenarioError, match=r"security\.certs: .*no router\.json5, daemon\.json5"):
        LocalStack(msgspec.structs.replace(sc, security=Security(enabled=True, certs=str(empty))), tmp_path / "a")
    other = tmp_path / "other"
    write_profile(other, list(UP_PARTS), prefixes=["lab/*"])
    with pytest.raises(ScenarioError, match="allows no put under the scenario's prefix swarm/paper-4.2a"):
        LocalStack(msgspec.structs.replace(sc, security=Security(enabled=True, certs=str(other))), tmp_path / "b")
    ok = tmp_path / "ok"
    write_profile(ok, list(UP_PARTS))  # swarm/*: every scenario's default prefix
    stack = LocalStack(msgspec.structs.replace(sc, security=Security(enabled=True, certs=str(ok))), tmp_path / "c")
    assert stack.profile == ok and stack.endpoint.startswith("tls/127.0.0.1:")
    assert "--zenoh-config" in stack.parts["sitl"].argv and str(ok / "world.json5") in stack.parts["sitl"].argv



def test_certs_relative_to_the_scenario_file(tmp_path: Path) -> None:
    """``[security] certs = "profile"`` is the directory next to the scenario file, not in the working directory."""
    here = tmp_path / "missions"
    write_profile(here / "profile", list(UP_PARTS))
    scenario = here / "secure.toml"
    scenario.write_text(resolve_scenario_path("paper-4.2a").read_text()
                        + '\n[security]\nenabled = true\ncerts = "profile"\n')
    assert not Path("profile").exists()  # the working directory (the repository) has none
    stack = LocalStack(load_scenario(scenario), tmp_path / "run")
    assert stack.profile == here / "profile"
    assert str(here / "profile" / "daemon.json5") in stack.parts["daemon"].argv
