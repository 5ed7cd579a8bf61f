"""sitl/kinematic_autopilot.py against bad values (the logic, no sockets): what it refuses never reaches its
state, each refusal is counted with its reason, and a flood of bad requests is not echoed as
STATUSTEXT.  (tests/reliability/test_fuzz.py floods the real process.)"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.kinematic_autopilot import KinematicAutopilot, LinkSession, VehicleConfig
from vehicle_agent.links import USED

SYSID = 1
BAD = [math.nan, math.inf, -math.inf, 1e30, -1e30]
DENIED = mavlink2.MAV_RESULT_DENIED


def _flying() -> tuple[KinematicAutopilot, LinkSession]:
    """An armed aircraft in OFFBOARD, turning at 0.1 rad/s."""
    autopilot = KinematicAutopilot(VehicleConfig(sysid=SYSID, speed_m_s=2.0), boot_time_s=0.0)
    session = LinkSession()
    autopilot.handle(_command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1), session, 0.0)
    autopilot.handle(_yaw_rate(-0.1), session, 0.0)
    autopilot.handle(_command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0), session, 0.0)
    assert autopilot.armed and autopilot.mode_name == "OFFBOARD"
    return autopilot, session


def _command(number: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink2.MAVLink_command_long_message(SYSID, 1, number, 0, *p)


def _yaw_rate(value: float):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, SYSID, 1, mavlink2.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, value)


ARM, MODE = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE
SET_INTERVAL, GET_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL
#: A good parameter list per command; each case below spoils one parameter.
GOOD_PARAMS = {ARM: [1.0], MODE: [1.0, 6.0, 0.0], SET_INTERVAL: [float(mavlink2.MAVLINK_MSG_ID_ATTITUDE), 20_000.0],
               GET_INTERVAL: [30.0], mavlink2.MAV_CMD_REQUEST_MESSAGE: [148.0]}
BAD_PARAMS = ([(command, 0, value) for command in GOOD_PARAMS for value in BAD + [0.5]]
              + [(ARM, 0, 2.0), (MODE, 1, math.nan), (MODE, 1, 300.0), (MODE, 2, -1.0), (SET_INTERVAL, 1, -2.0)]
              + [(SET_INTERVAL, 1, value) for value in BAD + [0.5]])


@pytest.mark.parametrize("command, position, value", BAD_PARAMS)
def test_a_command_with_a_bad_parameter_is_denied_and_changes_nothing(command, position, value):
    """A NaN DO_SET_MODE used to kill the process (int(nan)); a NaN ARM_DISARM disarmed it."""
    autopilot, session = _flying()
    params = list(GOOD_PARAMS[command])
    params[position] = value
    before = (autopilot.armed, autopilot.mode, dict(session.interval_s), autopilot.setpoint_turn_rate_rad_s)
    replies, verdict = autopilot.handle_counted(_command(command, *params), session, 0.1)
    assert verdict.kind == "rejected" and verdict.reason == "bad_params"
    assert [m.get_type() for m in replies] == ["COMMAND_ACK"] and replies[0].result == DENIED
    assert (autopilot.armed, autopilot.mode, dict(session.interval_s), autopilot.setpoint_turn_rate_rad_s) == before
    assert autopilot.counters["commands_denied"] == 1


@pytest.mark.parametrize("value", BAD)
@pytest.mark.parametrize("name", ["SIM_SPEED", "SIM_TAU", "SIM_TURN_MAX", "COM_OF_LOSS_T", "NAV_LOITER_RAD"])
def test_a_bad_parameter_value_is_refused_and_the_old_value_reported(name, value):
    autopilot, session = _flying()
    old = autopilot.params[name].value
    message = mavlink2.MAVLink_param_set_message(SYSID, 1, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32)
    replies, verdict = autopilot.handle_counted(message, session, 0.1)
    assert verdict.kind == "rejected" and verdict.reason == "param_out_of_range"
    assert autopilot.params[name].value == old
    assert [(m.param_id, m.param_value) for m in replies] == [(name, pytest.approx(old))]


ABSURD_SETPOINTS = [
    *[pytest.param(_yaw_rate(v), id=f"yaw_rate={v:g}") for v in BAD + [2e4]],
    *[pytest.param(mavlink2.MAVLink_set_position_target_local_ned_message(
        0, SYSID, 1, mavlink2.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, v, 0.0, 0, 0, 0, 0, 0, 0), id=f"vx={v:g}") for v in BAD],
    *[pytest.param(mavlink2.MAVLink_set_attitude_target_message(0, SYSID, 1, 0, q, 0, 0, 0, 0.5), id=f"q={name}")
      for name, q in (("nan", [math.nan, 0, 0, 0]), ("inf", [math.inf, 0, 0, 0]), ("zero", [0, 0, 0, 0]),
                      ("huge", [1e30, -1e30, 1e30, -1e30]), ("norm2", [2.0, 0, 0, 0]))],
    *[pytest.param(mavlink2.MAVLink_set_attitude_target_message(
        0, SYSID, 1, mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0, 0, 0], 0, 0, v, 0.5),
        id=f"body_yaw_rate={v:g}") for v in BAD],
]


@pytest.mark.parametrize("message", ABSURD_SETPOINTS)
def test_an_absurd_setpoint_is_refused_and_the_last_one_kept(message):
    autopilot, session = _flying()
    replies, verdict = autopilot.handle_counted(message, session, 0.5)
    assert (replies, verdict.kind, verdict.reason) == ([], "rejected", "bad_setpoint")
    assert autopilot.setpoint_turn_rate_rad_s == pytest.approx(0.1) and autopilot.last_setpoint_s == 0.0
    autopilot.advance_to(1.0)
    assert math.isfinite(autopilot.position_m.real) and math.isfinite(autopilot.heading_rad)
    assert autopilot.counters["setpoints_unsupported"] == 1


def test_sane_setpoints_are_used_and_a_huge_finite_turn_rate_is_clipped():
    autopilot, session = _flying()
    assert autopilot.handle_counted(_yaw_rate(-5e3), session, 0.5) == ([], USED)
    assert autopilot.commanded_turn_rate_rad_s() == autopilot.params["SIM_TURN_MAX"].value
    quaternion = [math.cos(0.2), math.sin(0.2), 0.0, 0.0]  # a 0.4 rad right bank, unit norm
    message = mavlink2.MAVLink_set_attitude_target_message(0, SYSID, 1, 0, quaternion, 0, 0, 0, 0.5)
    assert autopilot.handle_counted(message, session, 0.6) == ([], USED)
    assert autopilot.setpoint_turn_rate_rad_s == pytest.approx(-9.80665 * math.tan(0.4) / 2.0)


def test_messages_for_others_are_ignored_and_unknown_requests_rejected():
    autopilot, session = _flying()
    other = mavlink2.MAVLink_command_long_message(77, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    assert autopilot.handle_counted(other, session, 0.1)[1].reason == "other_target" and autopilot.armed
    heartbeat = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert autopilot.handle_counted(heartbeat, session, 0.1)[1].reason == "unhandled"
    unknown = mavlink2.MAVLink_param_request_read_message(SYSID, 1, b"NO_SUCH", -1)
    replies, verdict = autopilot.handle_counted(unknown, session, 0.1)
    assert replies == [] and verdict.reason == "unknown_param"
    replies, verdict = autopilot.handle_counted(_command(31999), session, 0.1)
    assert verdict.reason == "unsupported_command" and replies[0].result == mavlink2.MAV_RESULT_UNSUPPORTED


def test_a_flood_of_bad_parameter_sets_says_so_once_a_second():
    autopilot, session = _flying()
    autopilot.take_statustexts()
    for i in range(100):  # 100 in half a second of mission time, then one more a second later
        autopilot.handle(mavlink2.MAVLink_param_set_message(SYSID, 1, f"JUNK{i}".encode(), 1.0, 9), session, i * 0.005)
    autopilot.handle(mavlink2.MAVLink_param_set_message(SYSID, 1, b"JUNK", 1.0, 9), session, 1.6)
    texts = [t.text for t in autopilot.take_statustexts()]
    assert texts == ["Unknown parameter JUNK0", "Unknown parameter JUNK"]
    assert autopilot.counters["warnings_suppressed"] == 99 and autopilot.counters["params_refused"] == 101
