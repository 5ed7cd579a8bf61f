"""Tests of vehicle_agent.profiles: each autopilot profile's turn-rate setpoint, packed to MAVLink 2
bytes and decoded by pymavlink, field by field; each profile's mode request; and our own SITL's
autopilot logic (in-process) flying the decoded setpoints at the commanded turn rate."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.kinematic_autopilot import KinematicAutopilot, LinkSession, VehicleConfig
from vehicle_agent import frames
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.profiles import GRAVITY_M_S2, PROFILES, bank_angle_rad, get_profile
from vehicle_agent.state_codec import AGENT_COMPONENT_ID

SYSID = 3
TURN_RATES = [0.3, -0.25, 0.0, 1.2]
HEADINGS = [0.0, 1.0, -2.5, math.pi / 2]

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (common.xml POSITION_TARGET_TYPEMASK)
POSITION_BITS = 0b111
VELOCITY_BITS = 0b111 << 3
ACCELERATION_BITS = 0b111 << 6
FORCE_BIT = 1 << 9
YAW_BIT = 1 << 10
YAW_RATE_BIT = 1 << 11


def _wire(message):
    """Pack as the agent does (sysid, compid 191) and parse with pymavlink's v20 parser."""
    data = MavlinkEncoder(SYSID, AGENT_COMPONENT_ID).pack(message)
    assert data[0] == 0xFD
    parsed = mavlink2.MAVLink(None).parse_buffer(data)
    assert parsed is not None and len(parsed) == 1
    return parsed[0]


def _roll_pitch_yaw(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _velocity_setpoint(profile: str, u: float, heading: float, speed: float, frame: int):
    """The profile's setpoint off the wire, checked for what every velocity + yaw-rate form shares:
    SET_POSITION_TARGET_LOCAL_NED to the autopilot, in ``frame``, type_mask 1479 (velocity and yaw
    rate used; position, acceleration, force, yaw ignored), yaw rate -u (NED yaw rate = -u)."""
    msg = _wire(get_profile(profile).setpoint(u, heading, speed, SYSID))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (msg.target_system, msg.target_component) == (SYSID, 1)
    assert msg.coordinate_frame == frame
    assert msg.type_mask == 1479
    assert msg.type_mask & (POSITION_BITS | ACCELERATION_BITS | YAW_BIT) == POSITION_BITS | ACCELERATION_BITS | YAW_BIT
    assert msg.type_mask & (VELOCITY_BITS | YAW_RATE_BIT | FORCE_BIT) == 0
    assert msg.yaw_rate == pytest.approx(-u, rel=1e-6, abs=1e-9)
    return msg


@pytest.mark.parametrize("u", TURN_RATES)
@pytest.mark.parametrize("heading", HEADINGS)
def test_body_velocity_yaw_rate_setpoint(u, heading):
    speed = 12.0
    msg = _velocity_setpoint("kinematic", u, heading, speed, mavlink2.MAV_FRAME_BODY_NED)
    assert (msg.vx, msg.vy, msg.vz) == (pytest.approx(speed), 0.0, 0.0)  # body frame: forward


@pytest.mark.parametrize("u", TURN_RATES)
@pytest.mark.parametrize("heading", HEADINGS)
def test_ardupilot_copter_local_velocity_yaw_rate_setpoint(u, heading):
    speed = 5.0
    msg = _velocity_setpoint("ardupilot-copter", u, heading, speed, mavlink2.MAV_FRAME_LOCAL_NED)
    yaw = math.pi / 2 - heading
    assert msg.vx == pytest.approx(speed * math.cos(yaw), abs=1e-5)  # north
    assert msg.vy == pytest.approx(speed * math.sin(yaw), abs=1e-5)  # east
    assert msg.vz == 0.0
    # the same in mission terms: velocity V e^{i heading}, north = y, east = x
    assert complex(frames.ned_to_mission([msg.vx, msg.vy])) == pytest.approx(speed * complex(math.cos(heading),
                                                                                               math.sin(heading)),
                                                                               abs=1e-5)


@pytest.mark.parametrize("name", ["px4-copter", "px4"])
@pytest.mark.parametrize("u", TURN_RATES)
@pytest.mark.parametrize("heading", HEADINGS)
def test_px4_copter_setpoint_holds_the_altitude(name, u, heading):
    """PX4 offboard: LOCAL_NED velocity along the heading and yaw rate, with the altitude as position
    z (a velocity-only setpoint lets PX4's altitude drift); x and y ignored."""
    speed, altitude = 3.0, 12.5
    msg = _wire(get_profile(name).setpoint(u, heading, speed, SYSID, altitude_m=altitude))
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and (msg.target_system, msg.target_component) == (SYSID, 1)
    assert msg.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED
    assert msg.type_mask == 1475
    assert msg.type_mask & POSITION_BITS == 0b011  # x, y ignored; z used
    assert msg.type_mask & (VELOCITY_BITS | YAW_RATE_BIT) == 0 and msg.type_mask & YAW_BIT
    assert msg.z == pytest.approx(-altitude)
    assert complex(frames.ned_to_mission([msg.vx, msg.vy])) == pytest.approx(speed * complex(math.cos(heading),
                                                                                               math.sin(heading)),
                                                                               abs=1e-5)
    assert msg.vz == 0.0 and msg.yaw_rate == pytest.approx(-u, rel=1e-6, abs=1e-9)
    hold = _wire(get_profile(name).hold_setpoint(heading, altitude, SYSID))
    assert (hold.vx, hold.vy, hold.yaw_rate, hold.z, hold.type_mask) == (0.0, 0.0, 0.0, pytest.approx(-altitude), 1475)
    # once the point where the hold began is known: a hover over it, facing the heading
    anchored = _wire(get_profile(name).hold_setpoint(heading, altitude, SYSID, hold_ned_m=(3.25, -1.5)))
    assert anchored.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_NED and anchored.type_mask == 2552
    assert anchored.type_mask & POSITION_BITS == 0 and anchored.type_mask & VELOCITY_BITS == VELOCITY_BITS
    assert anchored.type_mask & YAW_BIT == 0 and anchored.type_mask & YAW_RATE_BIT
    assert (anchored.x, anchored.y, anchored.z) == (pytest.approx(3.25), pytest.approx(-1.5), pytest.approx(-altitude))
    assert anchored.yaw == pytest.approx(float(frames.heading_to_yaw(heading)), abs=1e-6)


@pytest.mark.parametrize("u", TURN_RATES + [-1.2])
@pytest.mark.parametrize("speed", [1.0, 10.0, 25.0])
def test_ardupilot_plane_bank_setpoint(u, speed):
    msg = _wire(get_profile("ardupilot-plane").setpoint(u, 0.7, speed, SYSID))
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert (msg.target_system, msg.target_component) == (SYSID, 1)
    roll, pitch, yaw = _roll_pitch_yaw(msg.q)
    assert roll == pytest.approx(math.atan(speed * (-u) / GRAVITY_M_S2), abs=1e-6)
    assert roll == pytest.approx(bank_angle_rad(u, speed), abs=1e-6)
    assert pitch == pytest.approx(0.0, abs=1e-7) and yaw == pytest.approx(0.0, abs=1e-7)
    assert math.sqrt(sum(c * c for c in msg.q)) == pytest.approx(1.0, abs=1e-6)
    # ArduPlane's reading of type_mask 198 (its GCS_Mavlink.cpp inverts the mask; with bit 7 set,
    # bits 0-2 clear select the quaternion's axes): the roll alone; pitch, yaw and throttle stay
    # with the autopilot (which holds altitude and airspeed).
    assert msg.type_mask == 198
    assert not msg.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE  # roll used
    assert msg.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE  # pitch not forced
    assert msg.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE  # yaw (rudder) not forced
    assert msg.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE  # throttle not forced


@pytest.mark.parametrize("u", [0.3, -0.2, 0.0])
@pytest.mark.parametrize("altitude_error_m, pitch_deg", [(0.0, 0.0), (2.0, 6.0), (-1.0, -3.0), (30.0, 15.0), (-30.0, -15.0)])
def test_px4_plane_bank_pitch_and_thrust(u, altitude_error_m, pitch_deg):
    """PX4 fixed-wing offboard: the coordinated-turn bank, pitch 3 deg per metre below the flight
    altitude (clipped at 15 deg), throttle 0.6, type_mask 7 (attitude and thrust used)."""
    speed = 10.0
    msg = _wire(get_profile("px4-plane").setpoint(u, 0.7, speed, SYSID, altitude_m=40.0,
                                                  measured_altitude_m=40.0 - altitude_error_m))
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.type_mask == 0b111
    roll, pitch, yaw = _roll_pitch_yaw(msg.q)
    assert roll == pytest.approx(bank_angle_rad(u, speed), abs=1e-6)
    assert math.degrees(pitch) == pytest.approx(pitch_deg, abs=1e-4)
    assert yaw == pytest.approx(0.0, abs=1e-6)
    assert msg.thrust == pytest.approx(0.6)


def test_ardupilot_plane_left_turn_banks_left():
    """u > 0 is a left turn; in the body frame (FRD) a left bank is a negative roll."""
    left = _roll_pitch_yaw(_wire(get_profile("ardupilot-plane").setpoint(0.2, 0.0, 15.0, SYSID)).q)[0]
    right = _roll_pitch_yaw(_wire(get_profile("ardupilot-plane").setpoint(-0.2, 0.0, 15.0, SYSID)).q)[0]
    assert left < 0.0 < right
    assert left == pytest.approx(-right)
    assert math.degrees(abs(left)) == pytest.approx(math.degrees(math.atan(15.0 * 0.2 / 9.80665)), abs=1e-4)


@pytest.mark.parametrize("name, mode_params, custom_mode, takeoff_first, phases", [
    ("kinematic", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0), 6 << 16, False,
     ("configuring", "arming", "mode", "arming-after-mode", "flying")),
    ("px4-copter", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0), 6 << 16, False,
     ("configuring", "waiting for ready", "mode", "arming", "climbing", "flying")),
    ("ardupilot-copter", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0), 4, True,
     ("configuring", "waiting for ready", "mode", "arming", "takeoff", "climbing", "flying")),
    ("px4-plane", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0), 6 << 16, True,
     ("configuring", "waiting for ready", "takeoff", "arming", "climbing", "mode", "flying")),
    ("ardupilot-plane", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0), 15, False,
     ("configuring", "waiting for ready", "parameter", "takeoff-mode", "arming", "climbing", "mode", "flying")),
])
def test_mode_params_and_custom_mode(name, mode_params, custom_mode, takeoff_first, phases):
    """DO_SET_MODE params and the HEARTBEAT custom_mode: PX4 OFFBOARD (main mode 6, encoded
    main << 16), ArduCopter GUIDED (4), ArduPlane GUIDED (15); and each start-up's steps
    (``vehicle_agent.startup``)."""
    profile = get_profile(name)
    assert profile.name == name
    assert tuple(profile.mode_params) == mode_params
    assert profile.custom_mode == custom_mode
    assert profile.takeoff_first is takeoff_first
    assert profile.sequence_phases == phases
    assert set(PROFILES) >= {"kinematic", "px4", "px4-copter", "px4-plane", "ardupilot-copter", "ardupilot-plane"}


def test_px4_is_px4_copter():
    assert get_profile("px4") is get_profile("px4-copter")


@pytest.mark.parametrize("name", ["", "KINEMATIC", "ardupilot", "px5", "plane"])
def test_unknown_profile_raises_value_error(name):
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile(name)


# ---------------------------------------------------------------------------------------------
# Our SITL's autopilot logic flies the decoded setpoints at the commanded rate.


def _offboard_autopilot(speed_m_s: float, first_setpoint) -> tuple[KinematicAutopilot, LinkSession]:
    autopilot = KinematicAutopilot(VehicleConfig(sysid=SYSID, speed_m_s=speed_m_s, tau_s=0.0,
                                                 start_position_m=10 + 20j, start_heading_rad=0.4), boot_time_s=0.0)
    session = LinkSession()
    arm = _wire(mavlink2.MAVLink_command_long_message(SYSID, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                      1, 0, 0, 0, 0, 0, 0))
    assert autopilot.handle(arm, session, 0.0)[0].result == mavlink2.MAV_RESULT_ACCEPTED
    assert autopilot.handle(first_setpoint, session, 0.0) == []
    mode = _wire(mavlink2.MAVLink_command_long_message(SYSID, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0,
                                                       *get_profile("kinematic").mode_params, 0, 0, 0, 0))
    assert autopilot.handle(mode, session, 0.0)[0].result == mavlink2.MAV_RESULT_ACCEPTED
    assert autopilot.armed and autopilot.mode_name == "OFFBOARD"
    return autopilot, session


@pytest.mark.parametrize("name", ["kinematic", "px4", "ardupilot-plane"])
@pytest.mark.parametrize("u", [0.3, -0.25, 0.05])
def test_sitl_autopilot_turns_at_the_commanded_rate(name, u):
    speed = 10.0
    profile = get_profile(name)
    setpoint = _wire(profile.setpoint(u, 0.4, speed, SYSID))
    autopilot, _ = _offboard_autopilot(speed, setpoint)
    assert autopilot.commanded_turn_rate_rad_s() == pytest.approx(u, abs=1e-6)
    autopilot.advance_to(0.5)
    start_time, start_heading, start_position = autopilot.time_s, autopilot.heading_rad, autopilot.position_m
    autopilot.advance_to(2.5)
    elapsed = autopilot.time_s - start_time
    assert elapsed == pytest.approx(2.0, abs=0.011)
    measured = (autopilot.heading_rad - start_heading) / elapsed
    assert measured == pytest.approx(u, abs=1e-6)
    assert autopilot.turn_rate_rad_s == pytest.approx(u, abs=1e-6)
    # on the circle of radius V/u about the centre left (u > 0) or right of the track
    centre = start_position + 1j * (speed / u) * complex(math.cos(start_heading), math.sin(start_heading))
    assert abs(autopilot.position_m - centre) == pytest.approx(speed / abs(u), rel=1e-6)
    # and the autopilot reports the turn it is flying as NED yaw rate -u
    target = autopilot.message(mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, autopilot.time_s)
    assert target.yaw_rate == pytest.approx(-u, abs=1e-6)
    attitude = autopilot.message(mavlink2.MAVLINK_MSG_ID_ATTITUDE, autopilot.time_s)
    assert attitude.yawspeed == pytest.approx(-u, abs=1e-6)
    assert attitude.roll == pytest.approx(bank_angle_rad(u, speed), abs=1e-6)  # coordinated turn


def test_sitl_autopilot_follows_a_changed_plane_setpoint():
    """A left-bank setpoint after a right-bank one: the SITL turns left at the new rate."""
    speed = 10.0
    plane = get_profile("ardupilot-plane")
    autopilot, session = _offboard_autopilot(speed, _wire(plane.setpoint(-0.2, 0.0, speed, SYSID)))
    autopilot.advance_to(1.0)
    assert autopilot.handle(_wire(plane.setpoint(0.15, 0.0, speed, SYSID)), session, 1.0) == []
    start_time, start_heading = autopilot.time_s, autopilot.heading_rad
    autopilot.advance_to(2.0)
    assert (autopilot.heading_rad - start_heading) / (autopilot.time_s - start_time) == pytest.approx(0.15, abs=1e-6)
