"""Swarm modes and the lag-aware option live through ``up`` (docs/swarm-modes.md).

(crossing's live runs are measured, not a test here: its closest final distance was 0.179 m
live against the 0.2 m criterion, too thin a margin for a loaded CI machine; its criteria bite
offline in tests/guidance/offline/test_criteria.py.)

Real processes, real Zenoh and real MAVLink over loopback UDP, as tests/guidance/app/test_up.py.
Each run is judged on its scenario's criteria, and its recorded setpoints are recomputed by
``check`` from the daemon's own input records: for mode "slots" that includes the slot
assigner's state (``TickInputs.slot_previous`` / ``slot_resolve``), so a slot re-assigned at
a bounded rate reproduces exactly.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from guidance.logs.runlog import read_run_log
from tests.support.scenarios import flown_low

ROOT = Path(__file__).resolve().parents[3]


def _variant(tmp_path: Path, name: str, law_lines: str, duration_s: float) -> Path:
    src = Path(flown_low(name, tmp_path / "low", duration_s=duration_s).path).read_text()
    assert "\n[law]\n" in src
    path = tmp_path / f"{name}.toml"
    path.write_text(src.replace("\n[law]\n", f"\n[law]\n{law_lines}\n", 1))
    return path


def _up_and_check(scenario: str, out: Path) -> tuple[dict, dict]:
    proc = subprocess.run([sys.executable, "-m", "guidance", "up", scenario, "--json", "--out", str(out),
                           "--no-status"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    s = json.loads(proc.stdout) if proc.stdout.strip() else {}
    assert proc.returncode == 0, (s.get("criteria"), proc.stderr[-3000:])
    chk = subprocess.run([sys.executable, "-m", "guidance", "-q", "check", str(out / "run.mcap"), "--json"],
                         capture_output=True, text=True, timeout=180, cwd=ROOT)
    return s, json.loads(chk.stdout)


# One live run per mode would cost a minute of the suite each: mode "slots" through the daemon, its
# shards and its slot on the wire are tests/guidance/daemon/test_daemon.py's
# (test_a_swarm_mode_over_zenoh_equals_the_mode_and_shards_agree), over real Zenoh; here, comoving and
# the lag option fly the whole live stack. The slots branch below stays for a run by hand
# (swarm-20 in slots mode, measured live: passed, 20 distinct slots on the wire, check exact).
@pytest.mark.parametrize(("name", "law_lines", "duration_s"), [
    # lag-20 ships with the lag option (lag_s, accel_mps2) on, and the stand-in lags 1.0 s at 2.5 m/s^2
    ("lag-20", 'mode = "comoving"', 24.0),
])
def test_a_mode_and_the_lag_option_fly_live_and_check_clean(tmp_path: Path, name: str, law_lines: str,
                                                             duration_s: float) -> None:
    path = _variant(tmp_path, name, law_lines, duration_s)
    s, c = _up_and_check(str(path), tmp_path / "run")
    assert s["passed"] is True, s["criteria"]
    assert c["agrees"] and c["differences"] == 0 and c["exact_ticks"] == c["ticks"] > 50, c
    if "slots" in law_lines:  # the slot each UAV tracked is on the wire, one UAV per slot
        from guidance.contracts import wire
        log = read_run_log(tmp_path / "run" / "run.mcap")
        last: dict[int, int] = {}
        for sample in log.samples:
            if "/setpoint/" in sample.key:
                sp = wire.decode(sample.payload, wire.Setpoint)
                if sp.branch != "hold":
                    last[sp.id] = sp.slot
        assert len(last) == 20 and min(last.values()) >= 0 and len(set(last.values())) == 20, last
