"""What agents say to each other, and what the target sensor says to them, as MAVLink 2.

Peer state: ``ODOMETRY`` (msg 331), sent by agent k as sysid k, compid 191
(MAV_COMP_ID_ONBOARD_COMPUTER):

    time_usec        UNIX microseconds on the mission clock at which the state was measured
    frame_id         MAV_FRAME_LOCAL_NED: x north, y east, z down, metres from the mission home
    child_frame_id   MAV_FRAME_BODY_FRD (velocity and rates in the body frame)
    x, y, z          position (north, east, -altitude)
    q                attitude quaternion [w, x, y, z], yaw = pi/2 - heading, level
    vx, vy, vz       body-frame velocity: forward speed, 0, 0
    yawspeed         yaw rate, rad/s (NED: -turn rate)
    pose_covariance, velocity_covariance: NaN in the first element (unknown), as the spec allows
    estimator_type   MAV_ESTIMATOR_TYPE_GPS

Target: ``FOLLOW_TARGET`` (msg 144) from the target emulator (or a real onboard sensor):
``timestamp`` mission milliseconds of the sample, lat/lon (1e7 deg), ``vel`` NED m/s.

Mission-frame states are ``(position_m complex, heading_rad, turn_rate_rad_s)``; conversions go
through ``vehicle_agent.frames`` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import frames

AGENT_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
NAN_COVARIANCE = [math.nan] + [0.0] * 20


@dataclass(frozen=True)
class PeerState:
    """A vehicle's state as another agent learns it."""

    sysid: int
    position_m: complex
    heading_rad: float
    turn_rate_rad_s: float
    speed_m_s: float
    stamp_s: float  # mission time of the measurement


@dataclass(frozen=True)
class TargetSample:
    position_m: complex
    velocity_m_s: complex
    stamp_s: float  # mission time of the sample


def encode_odometry(state: PeerState, epoch_unix_s: float, altitude_m: float = 0.0):
    """ODOMETRY for ``state`` (the sysid is the encoder's, not a field)."""
    north, east = frames.mission_to_ned(state.position_m)
    yaw = float(frames.heading_to_yaw(state.heading_rad))
    q = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
    return mavlink2.MAVLink_odometry_message(
        int(round((epoch_unix_s + state.stamp_s) * 1e6)), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
        float(north), float(east), -altitude_m, q, state.speed_m_s, 0.0, 0.0, 0.0, 0.0,
        float(frames.turn_rate_to_yaw_rate(state.turn_rate_rad_s)), NAN_COVARIANCE, NAN_COVARIANCE, 0,
        mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100)


def decode_odometry(msg, epoch_unix_s: float) -> PeerState | None:
    """The peer state in an ODOMETRY message, or None if it is not one we can use (wrong
    frame, non-finite values)."""
    if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
        return None
    values = (msg.x, msg.y, msg.vx, msg.yawspeed, *msg.q)
    if not all(math.isfinite(v) for v in values):
        return None
    w, _, _, z = msg.q
    if w * w + z * z < 1e-6:
        return None
    yaw = 2.0 * math.atan2(z, w)
    return PeerState(
        sysid=msg.get_srcSystem(),
        position_m=complex(frames.ned_to_mission([msg.x, msg.y])),
        heading_rad=float(frames.yaw_to_heading(yaw)),
        turn_rate_rad_s=float(frames.yaw_rate_to_turn_rate(msg.yawspeed)),
        speed_m_s=float(msg.vx),
        stamp_s=msg.time_usec / 1e6 - epoch_unix_s,
    )


def decode_follow_target(msg, home_lat_deg: float, home_lon_deg: float) -> TargetSample | None:
    """The target sample in a FOLLOW_TARGET message (position and velocity required)."""
    if msg.est_capabilities & 0b011 != 0b011:
        return None
    values = (msg.vel[0], msg.vel[1])
    if not all(math.isfinite(v) for v in values) or not (-90e7 <= msg.lat <= 90e7 and -180e7 <= msg.lon <= 180e7):
        return None
    position = complex(frames.global_to_local(msg.lat / 1e7, msg.lon / 1e7, home_lat_deg, home_lon_deg))
    return TargetSample(position_m=position, velocity_m_s=complex(frames.ned_to_mission([msg.vel[0], msg.vel[1]])),
                        stamp_s=msg.timestamp / 1000.0)
