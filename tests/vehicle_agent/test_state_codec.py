"""Tests of vehicle_agent.state_codec: the peer-state ODOMETRY and the target FOLLOW_TARGET, through
real MAVLink 2 bytes (packed by ``vehicle_agent.links.MavlinkEncoder``, parsed by pymavlink's own
v20 parser), with the frame conventions of shared/DESIGN.md: north = y, east = x,
yaw = pi/2 - heading, yaw_rate = -turn rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import frames
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.state_codec import (
    AGENT_COMPONENT_ID,
    PeerState,
    Rejected,
    StateLimits,
    TargetSample,
    check_position,
    check_stamp,
    check_turn_rate,
    decode_follow_target,
    decode_odometry,
    encode_odometry,
    read_follow_target,
    read_odometry,
)

HOME_LAT, HOME_LON = 47.397742, 8.545594
EPOCH = 1_700_000_123.456789  # a realistic UNIX epoch with a fractional part


def _wire(message, sysid: int = 2, compid: int = AGENT_COMPONENT_ID):
    """Pack ``message`` as MAVLink 2 bytes and parse them back with pymavlink's v20 parser."""
    data = MavlinkEncoder(sysid, compid).pack(message)
    assert data[0] == 0xFD  # MAVLink 2 magic
    parser = mavlink2.MAVLink(None)
    parsed = parser.parse_buffer(data)
    assert parsed is not None and len(parsed) == 1
    msg = parsed[0]
    assert msg.get_type() == message.get_type()
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (sysid, compid)
    return msg


def _angle_error(a: float, b: float) -> float:
    return abs(float(frames.wrap_pi(a - b)))


STATES = [
    PeerState(2, 3.0 + 4.0j, 0.0, 0.0, 1.0, 0.0),
    PeerState(2, -12.5 + 7.25j, 1.2, 0.2, 1.0, 17.0),
    PeerState(3, 250.0 - 180.0j, -2.9, -0.35, 15.0, 123.456),
    PeerState(1, -0.001 + 0.002j, math.pi - 1e-3, 3.0, 0.5, 299.99),
    PeerState(7, 1500.0 + 1500.0j, -math.pi / 2, -1.5, 22.0, 1e4 + 0.25),
]


@pytest.mark.parametrize("state", STATES)
def test_odometry_round_trip_through_mavlink2_bytes(state):
    msg = _wire(encode_odometry(state, EPOCH, altitude_m=50.0), sysid=state.sysid)
    decoded = decode_odometry(msg, EPOCH)
    assert decoded is not None
    assert decoded.sysid == state.sysid  # from the MAVLink header, not a field
    # float32 positions: relative precision 6e-8
    tol_m = 1e-6 * max(1.0, abs(state.position_m))
    assert abs(decoded.position_m - state.position_m) <= tol_m
    assert _angle_error(decoded.heading_rad, state.heading_rad) < 1e-6
    assert decoded.turn_rate_rad_s == pytest.approx(state.turn_rate_rad_s, rel=1e-6, abs=1e-7)
    assert decoded.speed_m_s == pytest.approx(state.speed_m_s, rel=1e-6)
    # time_usec is a uint64 of UNIX microseconds on the mission clock: exact to the microsecond.
    assert decoded.stamp_s == pytest.approx(state.stamp_s, abs=1e-6)
    assert msg.time_usec == round((EPOCH + state.stamp_s) * 1e6)


def test_odometry_fields_follow_the_ned_conventions():
    """Mission (x east, y north, heading CCW from east, u > 0 left) -> NED fields."""
    heading, turn_rate = 0.3, 0.25
    state = PeerState(2, 3.0 + 4.0j, heading, turn_rate, 1.5, 10.0)
    msg = _wire(encode_odometry(state, EPOCH, altitude_m=42.0))
    assert msg.frame_id == mavlink2.MAV_FRAME_LOCAL_NED
    assert msg.child_frame_id == mavlink2.MAV_FRAME_BODY_FRD
    assert msg.x == pytest.approx(4.0)  # north = y
    assert msg.y == pytest.approx(3.0)  # east = x
    assert msg.z == pytest.approx(-42.0)  # down
    w, qx, qy, qz = msg.q
    assert (qx, qy) == (0.0, 0.0)  # level
    assert math.hypot(w, qz) == pytest.approx(1.0, abs=1e-6)
    yaw = 2.0 * math.atan2(qz, w)
    assert _angle_error(yaw, math.pi / 2 - heading) < 1e-6  # yaw = pi/2 - heading
    assert msg.yawspeed == pytest.approx(-turn_rate)  # yaw rate = -u
    assert (msg.vx, msg.vy, msg.vz) == (pytest.approx(1.5), 0.0, 0.0)  # body frame: forward speed
    assert (msg.rollspeed, msg.pitchspeed) == (0.0, 0.0)
    assert math.isnan(msg.pose_covariance[0]) and math.isnan(msg.velocity_covariance[0])
    assert msg.estimator_type == mavlink2.MAV_ESTIMATOR_TYPE_GPS


@pytest.mark.parametrize("heading, yaw", [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2),
                                          (-math.pi / 2, math.pi)])
def test_odometry_compass_points(heading, yaw):
    """East flies at yaw 90 deg, north at 0, west at -90, south at 180."""
    msg = _wire(encode_odometry(PeerState(2, 0j, heading, 0.0, 1.0, 0.0), EPOCH))
    w, _, _, qz = msg.q
    assert _angle_error(2.0 * math.atan2(qz, w), yaw) < 1e-6
    assert _angle_error(decode_odometry(msg, EPOCH).heading_rad, heading) < 1e-6


def test_odometry_from_a_foreign_sender_decodes_in_the_mission_frame():
    """An ODOMETRY built field by field (as another MAVLink tool would) maps NED -> mission."""
    yaw = math.radians(30.0)  # 30 deg east of north: heading 60 deg CCW from east
    msg = mavlink2.MAVLink_odometry_message(
        int((EPOCH + 5.5) * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 10.0, -20.0, -50.0,
        [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)], 2.0, 0.0, 0.0, 0.0, 0.0, 0.1,
        [math.nan] + [0.0] * 20, [math.nan] + [0.0] * 20, 0, mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100)
    state = decode_odometry(_wire(msg, sysid=3), EPOCH)
    assert state.sysid == 3
    assert state.position_m.real == pytest.approx(-20.0)  # x = east
    assert state.position_m.imag == pytest.approx(10.0)  # y = north
    assert _angle_error(state.heading_rad, math.radians(60.0)) < 1e-6
    assert state.turn_rate_rad_s == pytest.approx(-0.1)  # yawing right = turning right
    assert state.speed_m_s == pytest.approx(2.0)
    assert state.stamp_s == pytest.approx(5.5, abs=1e-6)


@pytest.mark.parametrize("frame_id", [mavlink2.MAV_FRAME_BODY_FRD, mavlink2.MAV_FRAME_LOCAL_FRD,
                                      mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_BODY_NED])
def test_odometry_in_another_frame_is_rejected(frame_id):
    message = encode_odometry(STATES[1], EPOCH)
    message.frame_id = frame_id
    assert decode_odometry(_wire(message), EPOCH) is None


@pytest.mark.parametrize("field, index", [("x", None), ("y", None), ("vx", None), ("yawspeed", None),
                                          ("q", 0), ("q", 3)])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_odometry_with_non_finite_fields_is_rejected(field, index, bad):
    message = encode_odometry(STATES[1], EPOCH)
    if index is None:
        setattr(message, field, bad)
    else:
        q = list(message.q)
        q[index] = bad
        message.q = q
    assert decode_odometry(_wire(message), EPOCH) is None


def test_odometry_with_a_degenerate_quaternion_is_rejected():
    message = encode_odometry(STATES[1], EPOCH)
    message.q = [0.0, 0.0, 0.0, 0.0]
    assert decode_odometry(_wire(message), EPOCH) is None


# ---------------------------------------------------------------------------------------------
# FOLLOW_TARGET


def _follow_target(position_m: complex, velocity_m_s: complex, stamp_ms: int, capabilities: int = 0b011,
                   home=(HOME_LAT, HOME_LON)):
    lat, lon = frames.local_to_global(position_m, *home)
    north, east = frames.mission_to_ned(velocity_m_s)
    zero3 = [0.0, 0.0, 0.0]
    return mavlink2.MAVLink_follow_target_message(
        stamp_ms, capabilities, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0.0,
        [float(north), float(east), 0.0], zero3, [1.0, 0.0, 0.0, 0.0], zero3, zero3, 0)


@pytest.mark.parametrize("position, velocity, stamp_ms", [
    (5.0 + 5.0j, 0.3 + 0.0j, 0),
    (-120.0 + 340.0j, 0.0 - 0.3j, 17_000),
    (800.0 - 650.0j, 2.0 * np.exp(1j * 2.2), 299_990),
])
def test_follow_target_decodes_position_velocity_and_stamp(position, velocity, stamp_ms):
    msg = _wire(_follow_target(position, velocity, stamp_ms), sysid=200, compid=1)
    sample = decode_follow_target(msg, HOME_LAT, HOME_LON)
    assert isinstance(sample, TargetSample)
    # lat/lon are integers of 1e-7 deg: 1.1 cm north, 0.75 cm east at this latitude
    assert abs(sample.position_m.imag - position.imag) <= 0.006
    assert abs(sample.position_m.real - position.real) <= 0.004
    assert sample.position_m == pytest.approx(complex(frames.global_to_local(msg.lat / 1e7, msg.lon / 1e7,
                                                                                 HOME_LAT, HOME_LON)), abs=1e-9)
    assert abs(sample.velocity_m_s - velocity) < 1e-6  # NED float32 -> mission
    assert sample.stamp_s == pytest.approx(stamp_ms / 1000.0, abs=1e-12)


def test_follow_target_velocity_ned_to_mission():
    """vel = [north, east, down]: 1 m/s north is +i in the mission frame, 2 m/s east is +2."""
    msg = _follow_target(0j, 0j, 1000)
    msg.vel = [1.0, 2.0, 0.5]
    sample = decode_follow_target(_wire(msg, 200, 1), HOME_LAT, HOME_LON)
    assert sample.velocity_m_s == pytest.approx(2.0 + 1.0j)
    assert sample.position_m == pytest.approx(0j, abs=1e-9)
    assert sample.stamp_s == 1.0


def test_follow_target_uses_the_given_home():
    """The same message is somewhere else in a mission with another home."""
    msg = _wire(_follow_target(100.0 + 50.0j, 0j, 0), 200, 1)
    sample = decode_follow_target(msg, HOME_LAT + 0.001, HOME_LON)
    assert sample.position_m.real == pytest.approx(100.0, abs=0.01)
    assert sample.position_m.imag == pytest.approx(50.0 - 111.2, abs=0.2)  # 0.001 deg of latitude ~ 111.2 m


@pytest.mark.parametrize("capabilities", [0b000, 0b001, 0b010, 0b100, 0b1100])
def test_follow_target_without_position_and_velocity_bits_is_rejected(capabilities):
    msg = _wire(_follow_target(5 + 5j, 0.3, 0, capabilities=capabilities), 200, 1)
    assert decode_follow_target(msg, HOME_LAT, HOME_LON) is None


@pytest.mark.parametrize("capabilities", [0b011, 0b111, 0b1111])
def test_follow_target_with_extra_capability_bits_is_accepted(capabilities):
    msg = _wire(_follow_target(5 + 5j, 0.3, 0, capabilities=capabilities), 200, 1)
    assert decode_follow_target(msg, HOME_LAT, HOME_LON) is not None


@pytest.mark.parametrize("index", [0, 1])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_follow_target_with_non_finite_velocity_is_rejected(index, bad):
    msg = _follow_target(5 + 5j, 0.3, 0)
    vel = list(msg.vel)
    vel[index] = bad
    msg.vel = vel
    assert decode_follow_target(_wire(msg, 200, 1), HOME_LAT, HOME_LON) is None


@pytest.mark.parametrize("lat_e7, lon_e7", [(900_000_001, 85_455_940), (-950_000_000, 85_455_940),
                                            (473_977_420, 1_800_000_001), (473_977_420, -2_000_000_000)])
def test_follow_target_with_absurd_coordinates_is_rejected(lat_e7, lon_e7):
    msg = _follow_target(5 + 5j, 0.3, 0)
    msg.lat, msg.lon = lat_e7, lon_e7
    assert decode_follow_target(_wire(msg, 200, 1), HOME_LAT, HOME_LON) is None


# ---------------------------------------------------------------------------------------------
# What an agent may use: read_odometry / read_follow_target and their reasons


LIMITS = StateLimits(sysids=frozenset({1, 2, 3}))
NOW_S = 100.0
GOOD = PeerState(2, 30.0 + 40.0j, 0.5, 0.1, 1.0, 99.5)


def _odometry_with(**changes):
    message = encode_odometry(GOOD, EPOCH)
    for name, value in changes.items():
        setattr(message, name, value)
    return message


@pytest.mark.parametrize("changes, sysid, reason", [
    ({}, 9, "unknown_sysid"),
    ({"x": 1e30}, 2, "out_of_range"),
    ({"x": 80_000.0, "y": 80_000.0}, 2, "out_of_range"),     # 113 km from home
    ({"vx": 1e30}, 2, "too_fast"),
    ({"vx": -1.0}, 2, "too_fast"),
    ({"yawspeed": 25.0}, 2, "turn_rate"),
    ({"time_usec": int((EPOCH + NOW_S + 1.5) * 1e6)}, 2, "from_the_future"),
    ({"time_usec": int((EPOCH + NOW_S - 3700.0) * 1e6)}, 2, "too_old"),
    ({"x": math.nan}, 2, "non_finite"),
    ({"frame_id": mavlink2.MAV_FRAME_GLOBAL}, 2, "wrong_frame"),
])
def test_an_implausible_peer_state_is_rejected_with_its_reason(changes, sysid, reason):
    with pytest.raises(Rejected) as refusal:
        read_odometry(_wire(_odometry_with(**changes), sysid=sysid), EPOCH, NOW_S, LIMITS)
    assert refusal.value.reason == reason


def test_a_plausible_peer_state_is_read_as_decoded():
    msg = _wire(_odometry_with(time_usec=int((EPOCH + NOW_S + 0.9) * 1e6)))  # 0.9 s ahead: within max_future_s
    assert read_odometry(msg, EPOCH, NOW_S, LIMITS) == decode_odometry(msg, EPOCH)


@pytest.mark.parametrize("position, velocity, stamp_ms, reason", [
    (5e6 + 0j, 0.3 + 0j, 99_000, "out_of_range"),
    (5 + 5j, 1e30 + 0j, 99_000, "too_fast"),
    (5 + 5j, 0.3 + 0j, 10 ** 15, "from_the_future"),
    (5 + 5j, 0.3 + 0j, 101_500, "from_the_future"),
])
def test_an_implausible_target_sample_is_rejected_with_its_reason(position, velocity, stamp_ms, reason):
    msg = _wire(_follow_target(position, velocity, stamp_ms), 200, 1)
    with pytest.raises(Rejected) as refusal:
        read_follow_target(msg, HOME_LAT, HOME_LON, NOW_S, LIMITS)
    assert refusal.value.reason == reason


def test_a_plausible_target_sample_is_read_as_decoded():
    msg = _wire(_follow_target(5 + 5j, 0.3 + 0j, 99_000), 200, 1)
    assert read_follow_target(msg, HOME_LAT, HOME_LON, NOW_S, LIMITS) == decode_follow_target(msg, HOME_LAT, HOME_LON)


def test_the_pieces_of_a_fix_are_checked_the_same_way():
    check_position(99_999.0 + 0j, LIMITS)
    check_stamp(NOW_S + 1.0, NOW_S, LIMITS)
    check_turn_rate(-20.0, LIMITS)
    for check, args, reason in ((check_position, (complex(math.nan, 0.0), LIMITS), "out_of_range"),
                                (check_stamp, (math.nan, NOW_S, LIMITS), "from_the_future"),
                                (check_turn_rate, (math.inf, LIMITS), "turn_rate")):
        with pytest.raises(Rejected, match=reason):
            check(*args)


def _through_the_wire(messages):
    from pymavlink.dialects.v20 import common as wire

    packed = b"".join(m.pack(wire.MAVLink(None, srcSystem=2, srcComponent=191)) for m in messages)
    return packed, wire.MAVLink(None).parse_buffer(packed)


def test_neighbour_ages_round_trip_in_one_trimmed_frame_per_58_peers():
    from vehicle_agent.state_codec import decode_neighbour_ages, encode_neighbour_ages

    ages = {1: 0.25, 3: 1.5, 30: 0.0}  # agent 2 of a team of 40 holds these three
    messages = encode_neighbour_ages(ages, team_size=40, stamp_us=12_340_000)
    packed, received = _through_the_wire(messages)
    assert len(received) == 1 and received[0].time_usec == 12_340_000
    assert len(packed) == 10 + (8 + 2 + 10 + 4 * 40) + 2  # header, payload, CRC: the zeros past the team trimmed
    assert decode_neighbour_ages(received[0], team_size=40) == ages  # NaN for those it does not hold
    # sysids past 58 go in a second frame (array_id 1); a block without any, no frame
    far = encode_neighbour_ages({2: 0.5, 130: 2.0}, team_size=130, stamp_us=0)
    assert [m.array_id for m in far] == [0, 2]
    decoded = [decode_neighbour_ages(m, 130) for m in _through_the_wire(far)[1]]
    assert decoded == [{2: 0.5}, {130: 2.0}]
    assert encode_neighbour_ages({}, team_size=3, stamp_us=0) == []


def test_other_debug_arrays_are_not_neighbour_ages():
    from pymavlink.dialects.v20 import common as wire

    from vehicle_agent.state_codec import decode_neighbour_ages

    other = wire.MAVLink_debug_float_array_message(0, b"battery", 0, [1.0] * 58)
    assert decode_neighbour_ages(_through_the_wire([other])[1][0], team_size=3) is None
