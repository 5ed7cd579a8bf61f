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

Or, with ``comms.state_message: compact``, ``SWARM_STATE`` (msg 53100, ``vehicle_agent.dialect``):
``time_usec`` as above, ``x``/``y`` north/east of home (m), ``yaw`` and ``yawspeed`` as in
ODOMETRY, ``speed`` forward (m/s): 40 bytes on the wire instead of 245.  Receivers take either
(``read_odometry`` reads both), whatever their own mission sends.

Target: ``FOLLOW_TARGET`` (msg 144) from the target emulator (or a real onboard sensor):
``timestamp`` mission milliseconds of the sample, lat/lon (1e7 deg), ``vel`` NED m/s.

Mission-frame states are ``(position_m complex, heading_rad, turn_rate_rad_s)``; conversions go
through ``vehicle_agent.frames`` only.

Validation lives here too, in one place: ``decode_*`` return None for a message that is not a
state at all (wrong frame, missing capability bits, non-finite fields); ``read_odometry`` and
``read_follow_target`` also check that the state is plausible now (``StateLimits``: within range
of the mission home, a speed and a turn rate an aircraft can have, a stamp neither from the
future nor from long ago, a sysid of the mission) and raise :class:`Rejected` with the reason an
agent counts.  ``check_position``, ``check_stamp`` and ``check_turn_rate`` check the pieces of
the agent's own fix the same way.  A state outside the limits is refused, never clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import dialect, frames
from vehicle_agent.conventions import AGENT_COMPONENT_ID

NAN_COVARIANCE = [math.nan] + [0.0] * 20


class Rejected(ValueError):
    """A message whose state cannot be used; ``reason`` names the counter (``non_finite``,
    ``wrong_frame``, ``no_position``, ``out_of_range``, ``too_fast``, ``turn_rate``,
    ``from_the_future``, ``too_old``, ``unknown_sysid``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class StateLimits:
    """What a received state may be before an agent uses it.  Times are mission seconds;
    ``sysids`` are the systems whose peer states are taken (None: any)."""

    max_range_m: float = 100_000.0       # from the mission home (a mission spans metres to km)
    max_speed_m_s: float = 100.0         # the SITL's SIM_SPEED maximum
    max_turn_rate_rad_s: float = 20.0    # the SITL's SIM_TURN_MAX maximum
    max_future_s: float = 1.0            # a stamp this far ahead of the receiver's clock is from the future
    max_age_s: float = 3600.0            # ... and this far behind it, from long ago
    sysids: frozenset[int] | None = None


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


#: DEBUG_FLOAT_ARRAY.name of an agent's report of its neighbour ages, to the logger.
NEIGHBOUR_AGES = "nbr_age"
#: Peers per DEBUG_FLOAT_ARRAY frame (the length of its ``data``).
NEIGHBOUR_AGES_PER_FRAME = 58


def encode_neighbour_ages(ages_s: dict[int, float], team_size: int, stamp_us: int) -> list:
    """An agent's neighbour ages (s, by peer sysid 1..``team_size``) as DEBUG_FLOAT_ARRAY
    ``nbr_age`` messages: ``data[i]`` is peer ``58 array_id + i + 1``, NaN where it holds none;
    the entries past the team are 0, which MAVLink 2 trims off the wire.  One frame for a team
    of up to 58 (one NAMED_VALUE_FLOAT per peer made that N - 1 frames a report, N (N - 1) at
    the logger).  ``stamp_us``: the mission time of the ages, microseconds."""
    frames = []
    for first in range(1, team_size + 1, NEIGHBOUR_AGES_PER_FRAME):
        last = min(first + NEIGHBOUR_AGES_PER_FRAME, team_size + 1)
        if not any(s in ages_s for s in range(first, last)):
            continue
        data = [float(ages_s.get(s, math.nan)) for s in range(first, last)]
        data += [0.0] * (NEIGHBOUR_AGES_PER_FRAME - len(data))
        frames.append(mavlink2.MAVLink_debug_float_array_message(
            stamp_us, NEIGHBOUR_AGES.encode(), (first - 1) // NEIGHBOUR_AGES_PER_FRAME, data))
    return frames


def char_field(value: bytes | str) -> str:
    """A MAVLink ``char[n]`` field (NAMED_VALUE_FLOAT.name, DEBUG_FLOAT_ARRAY.name) as text: up
    to its first NUL, stripped (pymavlink gives bytes or str depending on the message)."""
    text = value.decode("ascii", "replace") if isinstance(value, bytes) else str(value)
    return text.split("\x00", 1)[0].strip()


def decode_neighbour_ages(msg, team_size: int) -> dict[int, float] | None:
    """The ages (s, by peer sysid 1..``team_size``) a DEBUG_FLOAT_ARRAY ``nbr_age`` carries
    (entries that are not finite left out); None for any other DEBUG_FLOAT_ARRAY."""
    if char_field(msg.name) != NEIGHBOUR_AGES:
        return None
    first = NEIGHBOUR_AGES_PER_FRAME * msg.array_id + 1
    return {first + i: float(value) for i, value in enumerate(msg.data)
            if first + i <= team_size and math.isfinite(value)}


def encode_odometry(state: PeerState, epoch_unix_s: float, altitude_m: float = 0.0):
    """ODOMETRY for ``state`` (the sysid is the encoder's, not a field)."""
    north, east = state.position_m.imag, state.position_m.real  # (frames.mission_to_ned of one position)
    yaw = frames.heading_to_yaw_one(state.heading_rad)
    q = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
    return mavlink2.MAVLink_odometry_message(
        _unix_us(state, epoch_unix_s), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
        float(north), float(east), -altitude_m, q, state.speed_m_s, 0.0, 0.0, 0.0, 0.0,
        frames.turn_rate_to_yaw_rate_one(state.turn_rate_rad_s), NAN_COVARIANCE, NAN_COVARIANCE, 0,
        mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100)


def _unix_us(state: PeerState, epoch_unix_s: float) -> int:
    """The UNIX microseconds of the instant ``state`` describes (its mission-time stamp)."""
    return int(round((epoch_unix_s + state.stamp_s) * 1e6))


def encode_compact_state(state: PeerState, epoch_unix_s: float):
    """SWARM_STATE for ``state`` (the sysid is the encoder's, not a field)."""
    return dialect.MAVLink_swarm_state_message(
        _unix_us(state, epoch_unix_s), float(state.position_m.imag), float(state.position_m.real),
        frames.heading_to_yaw_one(state.heading_rad), frames.turn_rate_to_yaw_rate_one(state.turn_rate_rad_s),
        state.speed_m_s)


#: An agent's HEARTBEAT on the swarm link comes this often (mission seconds, at whole multiples).
SWARM_HEARTBEAT_PERIOD_S = 1.0


def swarm_heartbeat():
    """The HEARTBEAT an agent sends on the swarm link (a component's, MAV_TYPE_ONBOARD_CONTROLLER):
    it lets the relay learn the agent before t = 0."""
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                              0, 0, mavlink2.MAV_STATE_ACTIVE, 3)


def swarm_frame_bytes(message: str, signed: bool) -> tuple[int, int]:
    """Bytes on the wire of an agent's state broadcast (``comms.state_message``) and of its swarm
    HEARTBEAT, MAVLink 2, with the 13-byte signature when ``signed``: what the radio model
    (``sitl.radio``) charges airtime for."""
    state = PeerState(1, 0j, 0.0, 0.0, 1.0, 0.0)
    packer = mavlink2.MAVLink(None, srcSystem=1, srcComponent=AGENT_COMPONENT_ID)
    extra = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0
    return (len(encode_state(state, 0.0, message).pack(packer)) + extra,
            len(swarm_heartbeat().pack(packer)) + extra)


#: The MAVLink message types that carry a peer state.
STATE_TYPES = frozenset({"ODOMETRY", "SWARM_STATE"})


def encode_state(state: PeerState, epoch_unix_s: float, message: str = "odometry", altitude_m: float = 0.0):
    """The state broadcast ``comms.state_message`` names (``odometry`` or ``compact``)."""
    if message == "compact":
        return encode_compact_state(state, epoch_unix_s)
    return encode_odometry(state, epoch_unix_s, altitude_m)


def decode_odometry(msg, epoch_unix_s: float) -> PeerState | None:
    """The peer state in an ODOMETRY or SWARM_STATE message, or None if it is not one we can
    use (wrong frame, non-finite values)."""
    try:
        return _peer_state(msg, epoch_unix_s)
    except Rejected:
        return None


def decode_follow_target(msg, home_lat_deg: float, home_lon_deg: float) -> TargetSample | None:
    """The target sample in a FOLLOW_TARGET message (position and velocity required)."""
    try:
        return _follow_target_sample(msg, home_lat_deg, home_lon_deg)
    except Rejected:
        return None


def read_odometry(msg, epoch_unix_s: float, now_s: float, limits: StateLimits) -> PeerState:
    """The peer state in an ODOMETRY or SWARM_STATE message if an agent may use it at mission
    time ``now_s``; raises :class:`Rejected` otherwise."""
    state = _peer_state(msg, epoch_unix_s)
    if limits.sysids is not None and state.sysid not in limits.sysids:
        raise Rejected("unknown_sysid")
    check_position(state.position_m, limits)
    if not 0.0 <= state.speed_m_s <= limits.max_speed_m_s:
        raise Rejected("too_fast")
    check_turn_rate(state.turn_rate_rad_s, limits)
    check_stamp(state.stamp_s, now_s, limits)
    return state


def read_follow_target(msg, home_lat_deg: float, home_lon_deg: float, now_s: float,
                       limits: StateLimits) -> TargetSample:
    """The target sample in a FOLLOW_TARGET message if an agent may use it at ``now_s``; raises
    :class:`Rejected` otherwise."""
    sample = _follow_target_sample(msg, home_lat_deg, home_lon_deg)
    check_position(sample.position_m, limits)
    if not abs(sample.velocity_m_s) <= limits.max_speed_m_s:
        raise Rejected("too_fast")
    check_stamp(sample.stamp_s, now_s, limits)
    return sample


def check_position(position_m: complex, limits: StateLimits) -> None:
    """Raise :class:`Rejected` unless ``position_m`` is within ``max_range_m`` of home."""
    if not abs(position_m) <= limits.max_range_m:  # (NaN fails too)
        raise Rejected("out_of_range")


def check_turn_rate(turn_rate_rad_s: float, limits: StateLimits) -> None:
    if not abs(turn_rate_rad_s) <= limits.max_turn_rate_rad_s:
        raise Rejected("turn_rate")


def check_stamp(stamp_s: float, now_s: float, limits: StateLimits) -> None:
    """Raise :class:`Rejected` for a stamp more than ``max_future_s`` after ``now_s`` or more
    than ``max_age_s`` before it."""
    if not stamp_s <= now_s + limits.max_future_s:
        raise Rejected("from_the_future")
    if not stamp_s >= now_s - limits.max_age_s:
        raise Rejected("too_old")


def _peer_state(msg, epoch_unix_s: float) -> PeerState:
    return _odometry_state(msg, epoch_unix_s) if msg.get_type() == "ODOMETRY" else _compact_state(msg, epoch_unix_s)


def _compact_state(msg, epoch_unix_s: float) -> PeerState:
    if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.yaw, msg.yawspeed, msg.speed)):
        raise Rejected("non_finite")
    return _ned_state(msg, msg.yaw, msg.speed, epoch_unix_s)


def _ned_state(msg, yaw_rad: float, speed_m_s: float, epoch_unix_s: float) -> PeerState:
    """The mission-frame state of a state message's ``x``/``y`` (NED), ``yawspeed`` and
    ``time_usec``, with its yaw and speed (each message carries those its own way)."""
    return PeerState(
        sysid=msg.get_srcSystem(),
        position_m=frames.ned_to_mission_one(msg.x, msg.y),
        heading_rad=frames.yaw_to_heading_one(yaw_rad),
        turn_rate_rad_s=frames.yaw_rate_to_turn_rate_one(msg.yawspeed),
        speed_m_s=float(speed_m_s),
        stamp_s=msg.time_usec / 1e6 - epoch_unix_s,
    )


def _odometry_state(msg, epoch_unix_s: float) -> PeerState:
    if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
        raise Rejected("wrong_frame")
    values = (msg.x, msg.y, msg.vx, msg.yawspeed, *msg.q)
    if not all(math.isfinite(v) for v in values):
        raise Rejected("non_finite")
    w, _, _, z = msg.q
    if w * w + z * z < 1e-6:
        raise Rejected("non_finite")  # no heading in a null quaternion
    return _ned_state(msg, 2.0 * math.atan2(z, w), msg.vx, epoch_unix_s)


def _follow_target_sample(msg, home_lat_deg: float, home_lon_deg: float) -> TargetSample:
    if msg.est_capabilities & 0b011 != 0b011:
        raise Rejected("no_position")
    if not all(math.isfinite(v) for v in (msg.vel[0], msg.vel[1])):
        raise Rejected("non_finite")
    if not (-90e7 <= msg.lat <= 90e7 and -180e7 <= msg.lon <= 180e7):
        raise Rejected("out_of_range")
    position = complex(frames.global_to_local(msg.lat / 1e7, msg.lon / 1e7, home_lat_deg, home_lon_deg))
    return TargetSample(position_m=position, velocity_m_s=frames.ned_to_mission_one(msg.vel[0], msg.vel[1]),
                        stamp_s=msg.timestamp / 1000.0)
