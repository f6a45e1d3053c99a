"""``law.v_max`` against ``kinematics.speed_max_mps``: the law may not command more than the vehicle flies.

The bridge drops a setpoint as absurd only past 1.5 x ``speed_max_mps`` (adapters.zenoh_io.SPEED_MARGIN),
to absorb rounding of setpoints saturated at ``v_max``; a ``v_max`` above the vehicle's limit is a
configuration error, refused at load in one line naming the file and both keys.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from guidance.contracts.scenario import ScenarioError, load_scenario
from tests.guidance.contracts.test_scenario import MINIMAL, write


def test_v_max_above_the_vehicles_speed_limit_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, MINIMAL + "[law]\nv_max = 5.0\n[kinematics]\nspeed_max_mps = 4.0\n")
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg
    assert "law.v_max" in msg and "kinematics.speed_max_mps (4.0)" in msg


def test_v_max_at_the_vehicles_speed_limit_loads(tmp_path: Path) -> None:
    sc = load_scenario(write(tmp_path, MINIMAL + "[law]\nv_max = 4.0\n[kinematics]\nspeed_max_mps = 4.0\n"))
    assert sc.law.v_max == sc.kinematics.speed_max_mps == 4.0
