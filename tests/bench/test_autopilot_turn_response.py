"""``bench/autopilot_turn_response.py`` flies the agent's own setpoints (``vehicle_agent.profiles``)
for ArduCopter, PX4 copters and ArduPlane: checked here field by field against the encodings the
bench documents (its docstring's table), without flying."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "autopilot_turn_response.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("autopilot_turn_response", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


class _Link:
    """What the encoders read of a link: the target system and the last ATTITUDE (yaw, NED rad)."""

    def __init__(self, bench, yaw_rad: float) -> None:
        self.target = 7
        self.tm = bench.Telemetry()
        self.tm.attitude.append((0.0, 12.0, yaw_rad, 0.0))


@pytest.mark.parametrize("profile, mask, z_m", [("ardupilot-copter", 1479, None), ("px4-copter", 1475, -30.0)])
def test_the_copter_setpoint_is_velocity_along_the_yaw_and_the_yaw_rate_of_the_turn(bench, profile, mask, z_m):
    yaw_rad, turn_rate_rad_s, speed_m_s = 0.7, 0.2, 5.0
    state = {"velocity": "yaw", "profile": profile} | ({} if z_m is None else {"z_m": z_m})
    m = bench._copter_setpoint(_Link(bench, yaw_rad), turn_rate_rad_s, speed_m_s, state)
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == 7 and m.type_mask == mask
    assert m.coordinate_frame == 1  # MAV_FRAME_LOCAL_NED
    assert m.vx == pytest.approx(speed_m_s * math.cos(yaw_rad), abs=1e-12)
    assert m.vy == pytest.approx(speed_m_s * math.sin(yaw_rad), abs=1e-12)
    assert m.yaw_rate == pytest.approx(-turn_rate_rad_s, abs=1e-12)  # mission frame: left positive; NED: right
    assert m.z == pytest.approx(0.0 if z_m is None else z_m, abs=1e-12)


def test_the_arduplane_setpoint_is_the_coordinated_bank_as_roll_alone(bench):
    turn_rate_rad_s, speed_m_s = 0.2, 20.0
    m = bench._arduplane_setpoint(_Link(bench, 0.3), turn_rate_rad_s, speed_m_s, {})
    roll = math.atan(speed_m_s * -turn_rate_rad_s / 9.80665)  # phi = atan(V yaw_rate / g), right wing down > 0
    assert m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == 198 and m.thrust == 0.0
    assert m.q == pytest.approx([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0], abs=1e-12)
