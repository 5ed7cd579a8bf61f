"""Autopilot profiles: how a turn-rate command becomes what a given autopilot takes.

A profile says which mode to ask for and how, whether to take off first, and how to encode a
turn-rate setpoint (mission frame, rad/s, left positive) at the vehicle's speed:

    kinematic         our SITL (PX4 custom modes): SET_POSITION_TARGET_LOCAL_NED, BODY_NED,
                      type_mask 1479 (velocity + yaw rate), forward speed V, yaw_rate = -u;
                      OFFBOARD via DO_SET_MODE(custom, 6)
    px4               the same setpoint and mode; the agent streams setpoints before the mode
                      switch, as PX4 requires (>= 2 Hz for about a second)
    ardupilot-copter  GUIDED (custom mode 4), takeoff to the mission altitude first;
                      SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, velocity V along the heading
                      (north = V cos yaw, east = V sin yaw) plus yaw_rate, type_mask 1479
    ardupilot-plane   GUIDED (custom mode 15); SET_ATTITUDE_TARGET with bank
                      phi = atan(V * yaw_rate / g) (coordinated turn), level pitch, the
                      body rates ignored, thrust 0.5

Encoders are pure: ``setpoint(turn_rate_rad_s, heading_rad, speed_m_s, target_system)`` returns
one pymavlink message; tests decode each profile's bytes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import frames

GRAVITY_M_S2 = 9.80665
VELOCITY_YAW_RATE_MASK = 1479  # use vx, vy, vz and yaw_rate; ignore position, acceleration, yaw
ATTITUDE_ONLY_MASK = (
    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
AUTOPILOT_COMPONENT_ID = 1


def _body_velocity_yaw_rate(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPONENT_ID, mavlink2.MAV_FRAME_BODY_NED, VELOCITY_YAW_RATE_MASK,
        0.0, 0.0, 0.0, speed_m_s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(frames.turn_rate_to_yaw_rate(turn_rate_rad_s)))


def _local_velocity_yaw_rate(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int):
    yaw = float(frames.heading_to_yaw(heading_rad))
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPONENT_ID, mavlink2.MAV_FRAME_LOCAL_NED, VELOCITY_YAW_RATE_MASK,
        0.0, 0.0, 0.0, speed_m_s * math.cos(yaw), speed_m_s * math.sin(yaw), 0.0, 0.0, 0.0, 0.0, 0.0,
        float(frames.turn_rate_to_yaw_rate(turn_rate_rad_s)))


def bank_angle_rad(turn_rate_rad_s: float, speed_m_s: float) -> float:
    """Coordinated-turn bank for a mission-frame turn rate: phi = atan(V * yaw_rate / g),
    positive (right wing down) for a right turn."""
    return math.atan(speed_m_s * float(frames.turn_rate_to_yaw_rate(turn_rate_rad_s)) / GRAVITY_M_S2)


def _bank_attitude(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int):
    roll = bank_angle_rad(turn_rate_rad_s, speed_m_s)
    q = [math.cos(roll / 2.0), math.sin(roll / 2.0), 0.0, 0.0]
    return mavlink2.MAVLink_set_attitude_target_message(0, target_system, AUTOPILOT_COMPONENT_ID, ATTITUDE_ONLY_MASK,
                                                        q, 0.0, 0.0, 0.0, 0.5)


@dataclass(frozen=True)
class Profile:
    name: str
    #: DO_SET_MODE params (base mode, custom mode, custom sub mode) of the guided/offboard mode.
    mode_params: tuple[float, float, float]
    #: The HEARTBEAT custom_mode value that means we are in that mode.
    custom_mode: int
    takeoff_first: bool
    arm_before_mode: bool
    setpoint: Callable[[float, float, float, int], object]


PROFILES: dict[str, Profile] = {
    "kinematic": Profile("kinematic", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0), 6 << 16, False, True,
                         _body_velocity_yaw_rate),
    "px4": Profile("px4", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0), 6 << 16, False, True,
                   _body_velocity_yaw_rate),
    "ardupilot-copter": Profile("ardupilot-copter", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0), 4, True, False,
                                _local_velocity_yaw_rate),
    "ardupilot-plane": Profile("ardupilot-plane", (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 0), 15, False, True,
                               _bank_attitude),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; expected one of {', '.join(PROFILES)}") from None
