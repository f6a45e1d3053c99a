"""The bridge signed by ``--signing-key`` and under hostile input, against the real stand-in over real UDP and Zenoh.

Signing (mavlink.io, guide/message_signing.html): with the key, the bridge signs every packet
it sends (its fast setpoint path too) and the stand-in, holding the same key, refuses
everything unsigned but RADIO_STATUS / RADIO (ArduPilot's accept list): so a flight with zero
unsigned packets refused at the vehicle shows the bridge signed all it sent.

Hostile setpoints: ones that pass the wire's decoding (|v| below 1000 m/s, finite) but that
no daemon sends, faster than the scenario's ``kinematics.speed_max_mps`` or stamped a day
ahead, are dropped and counted (``drops.absurd_*`` in the bridge's metrics); with only those
arriving, the vehicle's setpoints go stale and it hovers (``bridge.stale_s``).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from guidance.contracts import wire
from guidance.runtime.signals import stop_child
from tests.adapters.test_bridge_sitl import KEY_HEX, fly_and_check_motion, horiz
from tests.support.stack import Stack, write_scenario
from tests.support.wait import wait_until

pytestmark = pytest.mark.slow


def test_signed_by_flag_flies_with_nothing_unsigned_and_absurd_setpoints_make_it_hover(tmp_path, zenoh_router):
    st = Stack(tmp_path, zenoh_router, 1, extra='[bridge]\nend_action = "hold"\nstale_s = 0.5\nlost_s = 6.0\n',
               bridge_args=["--signing-key", KEY_HEX], sitl_overrides={"signing_key": KEY_HEX})
    metrics: list[wire.Metrics] = []
    sub = st.session.declare_subscriber(st.keys.metrics("bridge", "*"),
                                        lambda s: metrics.append(wire.decode(s.payload.to_bytes(), wire.Metrics)))
    try:
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        fly_and_check_motion(st)
        s = st.sim.stats
        assert s["setpoints"] > 20 and s["commands"] > 0
        assert s["unsigned_rejected"] == s["unsigned_accepted"] == s["bad_signature"] == s["replayed"] == 0, s
        # The links' incoming counts are in the metrics: positions taken, no signature refused.
        assert wait_until(lambda: any(m.values.get("mavlink_in", {}).get("received", 0) > 0 for m in metrics), 8.0)
        assert not any(k.startswith("signature_") for m in metrics for k in m.values["mavlink_in"]), metrics[-1]
        # Hostile setpoints only: 50 m/s (the vehicle's limit is 12 m/s) and a stamp two days ahead.
        uid = st.ids[0]
        st.publishing.clear()
        pub = st.session.declare_publisher(st.keys.setpoint(uid))
        end = time.monotonic() + 2.5  # past stale_s (hover), short of lost_s (the lost action)
        k = 0
        while time.monotonic() < end:
            t = time.time() + (2 * 86400 if k % 2 else 0.0)
            pub.put(wire.encode(wire.Setpoint(t=t, id=uid, vx=50.0 if k % 2 == 0 else 0.5, vy=0.0, branch="tracking")))
            k += 1
            time.sleep(0.05)
        assert st.status[uid].phase == "hover", st.describe()
        assert horiz(st.truth_vel(uid)) < 0.2 and st.sim.fleet.armed[0]
        assert wait_until(lambda: any(m.values["drops"].get("absurd_speed", 0) > 0
                                      and m.values["drops"].get("absurd_future", 0) > 0 for m in metrics), 8.0), metrics
        log = st.bridge.log_text()
        assert log.count("setpoint dropped") == 2, log[-3000:]  # once per reason on the key, then only counted
        # Good setpoints again: it flies on.
        pub.undeclare()
        st.publishing.set()
        assert st.wait_phase("flying", 15), st.describe()
        assert np.isfinite(st.truth_pos(uid)).all()
    finally:
        sub.undeclare()
        st.close()


def test_mavsdk_with_a_signing_key_is_refused_in_one_line(tmp_path):
    """MAVSDK cannot sign (mavlink/MAVSDK#1060): ``bridge`` and ``up`` refuse the pair before starting anything."""
    path = write_scenario(tmp_path, 2, 14600)
    runs = {  # run side by side: each is a fresh interpreter
        "bridge": ["bridge", str(path), "--backend", "mavsdk", "--signing-key", KEY_HEX],
        "up": ["up", str(path), "--backend", "mavsdk", "--signing-key", KEY_HEX, "--no-status",
               "--out", str(tmp_path / "run")],
        "bad key": ["up", str(path), "--signing-key", "abc", "--no-status", "--out", str(tmp_path / "run2")],
    }
    procs = {name: subprocess.Popen([sys.executable, "-m", "guidance", *argv], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True) for name, argv in runs.items()}
    try:
        results = {name: (p.communicate(timeout=120)[1], p.returncode) for name, p in procs.items()}
    finally:  # on a timeout, none is left running: each stopped by its PID
        for p in procs.values():
            stop_child(p, 10.0)
    for name in ("bridge", "up"):
        err, rc = results[name]
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1, (name, err)
        assert "MAVSDK cannot sign" in lines[0] and "--backend pymavlink" in lines[0] and "Traceback" not in err
    err, rc = results["bad key"]
    assert rc == 2 and "--signing-key: expected 64 hex characters" in err, err
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").glob("*.log"))  # nothing was started
