"""The bridge SIGKILLed mid-flight: the vehicles' own failsafe holds them; a new bridge adopts them in the air.

The stand-in models PX4's offboard-loss failsafe: with no setpoint for COM_OF_LOSS_T (which
the bridge set to ``bridge.setpoint_timeout_s``, 0.5 s, while configuring) PX4 leaves OFFBOARD
for Hold and stays in the air (PX4 docs, "Offboard loss failsafe"; sitl/autopilot.py,
sitl/fleet.py). The new bridge sees each vehicle armed and airborne and goes straight to
pre_offboard: no arming, no take-off (docs/bridge.md, lifecycle). Real
stand-in (in this process), real bridge processes, real Zenoh on loopback.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from tests.support.bridge import BridgeProcess
from tests.support.stack import Stack
from tests.support.wait import wait_until


def test_killed_bridge_vehicles_hold_then_a_new_bridge_adopts_them_in_the_air(tmp_path, zenoh_router):
    st = Stack(tmp_path, zenoh_router, 3, extra="[bridge]\nend_action = \"hold\"\n")
    new = None
    try:
        st.cmd.update({u: (0.6, 0.0) for u in st.ids})
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        time.sleep(1.0)
        assert all(np.hypot(*st.truth_vel(u)[:2]) > 0.3 for u in st.ids)  # moving on the setpoints
        alt = {u: -st.truth_pos(u)[2] for u in st.ids}
        os.kill(st.bridge.pid, signal.SIGKILL)
        st.bridge.wait(5.0)
        killed = time.monotonic()
        # No setpoint for COM_OF_LOSS_T = 0.5 s (bridge.setpoint_timeout_s): the stand-in's PX4 leaves OFFBOARD
        # and brakes to a hover.
        assert wait_until(lambda: all(np.hypot(*st.truth_vel(u)[:2]) < 0.1 for u in st.ids), 4.0), \
            [st.truth_vel(u) for u in st.ids]
        assert time.monotonic() - killed > 0.3  # not before its timeout: the last setpoint held until then
        time.sleep(1.0)
        for u in st.ids:  # still in the air, at its altitude
            assert abs(-st.truth_pos(u)[2] - alt[u]) < 0.5, (u, st.truth_pos(u), alt[u])
        seen = {u: len(st.phases[u]) for u in st.ids}
        new = BridgeProcess(st.path, [st.router], ["--mode", "client"]).start()
        assert new.wait_for(lambda: all(st.status.get(u) is not None and len(st.phases[u]) > seen[u]
                                        and st.phases[u][-1] == "flying" for u in st.ids), 30.0), \
            st.describe() + new.log_text()[-3000:]
        for u in st.ids:
            after = st.phases[u][seen[u]:]
            assert "arming" not in after and "taking_off" not in after, (u, after)  # adopted, no new take-off
            assert after[-3:] == ["pre_offboard", "entering_offboard", "flying"], (u, after)
        assert new.log_text().count("already airborne") == len(st.ids)
        time.sleep(1.0)
        assert all(np.hypot(*st.truth_vel(u)[:2]) > 0.3 for u in st.ids)  # the run goes on
    finally:
        if new is not None:
            new.stop(30.0)
            new.cleanup()
        st.close()
