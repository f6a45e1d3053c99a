"""``bridge.setpoint_timeout_s``: the bridge sets each vehicle's own setpoint-loss timeout while configuring it.

When the bridge dies, a vehicle flies its last velocity setpoint open loop until that timeout:
PX4 ``COM_OF_LOSS_T`` (float, s, default 1.0, range 0 to 60; PX4-Autopilot
src/modules/commander/commander_params.yaml), then its offboard-loss action; ArduCopter
``GUID_TIMEOUT`` (float, s, default 3.0, range 0.1 to 5; ArduCopter/Parameters.cpp), then it
stops in GUIDED. Both are set by PARAM_SET and confirmed by the PARAM_VALUE echo. The stand-in
models both parameters and their timeouts (sitl/autopilot.py, sitl/fleet.py). MAVSDK sets it with its
Param plugin. Real stand-in (in
this process), the real bridge as a child process, real Zenoh through a loopback router.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from guidance.contracts.scenario import ScenarioError, load_scenario
from sitl.autopilot import Mode
from sitl.fleet import SP_POS, SP_VEL
from tests.support.stack import Stack, write_scenario

TIMEOUT_S = 0.4
PARAM = {"px4": "COM_OF_LOSS_T", "ardupilot": "GUID_TIMEOUT"}


@pytest.mark.parametrize(("autopilot", "backend"),
                         [("px4", "pymavlink"), ("ardupilot", "pymavlink"), ("px4", "mavsdk")])
def test_a_killed_bridge_leaves_its_vehicle_open_loop_only_for_the_timeout_it_set(tmp_path, zenoh_router, autopilot,
                                                                                   backend):
    st = Stack(tmp_path, zenoh_router, 1, autopilot=autopilot, bridge_args=["--backend", backend],
               extra=f'[bridge]\nend_action = "hold"\nsetpoint_timeout_s = {TIMEOUT_S}\n')
    try:
        (uid,) = st.ids
        st.cmd[uid] = (0.8, 0.0)
        st.publishing.set()
        assert st.wait_phase("flying", 40), st.describe()
        assert st.sim.param_values[0][PARAM[autopilot]] == pytest.approx(TIMEOUT_S)
        assert st.sim.fleet.params["setpoint_timeout"][0] == pytest.approx(TIMEOUT_S)
        assert f"{PARAM[autopilot]} = {TIMEOUT_S:g} s" in st.bridge.log_text()
        time.sleep(0.5)
        fleet = st.sim.fleet
        assert fleet.mode[0] == Mode.EXTERNAL and fleet.sp_kind[0] == SP_VEL

        def open_loop() -> bool:  # still flying the last velocity setpoint
            return fleet.mode[0] == Mode.EXTERNAL and fleet.sp_kind[0] == SP_VEL if autopilot == "ardupilot" \
                else fleet.mode[0] == Mode.EXTERNAL

        os.kill(st.bridge.pid, signal.SIGKILL)
        killed = time.monotonic()
        while open_loop() and time.monotonic() - killed < 5.0:
            time.sleep(0.005)
        stopped = time.monotonic() - killed
        # The last setpoint left about one period (50 ms, more on a loaded machine) before the kill; the vehicle's
        # default would have flown on for 1 s (PX4) or 3 s (ArduPilot).
        assert 0.1 < stopped < TIMEOUT_S + 0.3, stopped
        if autopilot == "px4":
            assert fleet.mode[0] == Mode.HOLD  # offboard lost: Hold, in the air
        else:
            assert fleet.mode[0] == Mode.EXTERNAL and fleet.sp_kind[0] == SP_POS  # stopped, still GUIDED
    finally:
        st.close()


def test_the_key_is_bounded_and_zero_leaves_the_vehicle_alone(tmp_path):
    base = write_scenario(tmp_path, 1, 14540)
    assert load_scenario(base).bridge.setpoint_timeout_s == 0.5  # the default
    for value, ok in (("0", True), ("0.15", True), ("5", True), ("0.05", False), ("0.12", False), ("6", False)):
        path = write_scenario(tmp_path, 1, 14540, extra=f"[bridge]\nsetpoint_timeout_s = {value}\n")
        if ok:
            assert load_scenario(path).bridge.setpoint_timeout_s == float(value)
        else:
            with pytest.raises(ScenarioError, match="setpoint_timeout_s"):
                load_scenario(path)
