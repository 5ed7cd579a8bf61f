"""The SITL vehicle on the wire, driven by pymavlink's own client (mavutil) over loopback UDP:
every message and command the emulator claims to handle (see ``sitl/kinematic_autopilot.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.sitl.conftest import mavlink, px4_mode, unwrap_rate
from vehicle_agent import frames

HOME = (47.397742, 8.545594)
OFFBOARD = (6, 0)
LOITER = (4, 3)


def test_heartbeat_identifies_a_px4_fixed_wing_and_reflects_arming(sitl):
    client, _ = sitl()
    hb = client.recv("HEARTBEAT", condition=lambda m: m.get_srcSystem() == 1)
    assert hb.type == mavlink.MAV_TYPE_FIXED_WING and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert px4_mode(hb.custom_mode) == LOITER and hb.system_status == mavlink.MAV_STATE_STANDBY
    assert hb.get_srcComponent() == 1 and hb.mavlink_version == 3
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    armed = client.recv("HEARTBEAT", condition=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert armed.system_status == mavlink.MAV_STATE_ACTIVE
    text = client.recv("STATUSTEXT", condition=lambda m: "Armed" in m.text)
    assert text.severity == mavlink.MAV_SEVERITY_INFO
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, use_int=True).result == mavlink.MAV_RESULT_ACCEPTED
    client.recv("HEARTBEAT", condition=lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def test_sys_status_reports_no_fence_and_a_healthy_fence_bit_as_ardupilot_does(sitl):
    """Our SITL has no fence: MAV_SYS_STATUS_GEOFENCE neither present nor enabled, but healthy (as
    ArduPilot reports a fence that has not failed).  A ground station reads a clear health bit as
    a breach: MAVProxy said "fence breach" the moment it connected while the bit was left out."""
    client, _ = sitl()
    status = client.recv("SYS_STATUS", condition=lambda m: m.get_srcSystem() == 1)
    fence = mavlink.MAV_SYS_STATUS_GEOFENCE
    assert status.onboard_control_sensors_health & fence
    assert not status.onboard_control_sensors_present & fence and not status.onboard_control_sensors_enabled & fence


def test_a_set_mode_to_auto_rtl_is_accepted_and_shown(sitl):
    """AUTO_RTL (PX4's main 4, sub 5), which the team stop's ``--on-stop rtl`` asks for."""
    client, _ = sitl()
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 5).result == mavlink.MAV_RESULT_ACCEPTED
    client.recv("HEARTBEAT", condition=lambda m: px4_mode(m.custom_mode) == (4, 5))
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6).result == mavlink.MAV_RESULT_DENIED  # (no AUTO_LAND)


def test_default_telemetry_rates(sitl):
    """HEARTBEAT, SYS_STATUS, SYSTEM_TIME at 1 Hz; ATTITUDE, LOCAL_POSITION_NED,
    GLOBAL_POSITION_INT at 10 Hz of mission time (measured on time_boot_ms at speedup 4)."""
    client, _ = sitl("--speedup", "4")
    types = ["HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"]
    messages = client.collect(types, 2.5)  # ~10 s of mission time
    by_type = {t: [m for m in messages if m.get_type() == t] for t in types}
    for name in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        stamps = np.array([m.time_boot_ms for m in by_type[name]]) / 1000.0
        assert np.median(np.diff(stamps)) == pytest.approx(0.1, abs=0.011), name
    assert 6 <= len(by_type["HEARTBEAT"]) <= 13
    assert 6 <= len(by_type["SYS_STATUS"]) <= 13
    times = by_type["SYSTEM_TIME"]
    assert len(times) >= 6 and times[-1].time_boot_ms > times[0].time_boot_ms
    assert abs(times[-1].time_unix_usec / 1e6 - times[-1].time_boot_ms / 1e3 - times[0].time_unix_usec / 1e6
               + times[0].time_boot_ms / 1e3) < 0.05  # both clocks run at mission rate


def test_set_message_interval_is_per_message_and_get_reports_it(sitl):
    client, _ = sitl()
    ack = client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    client.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                      mavlink.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0)
    interval = client.recv("MESSAGE_INTERVAL", condition=lambda m: m.message_id == mavlink.MAVLINK_MSG_ID_ATTITUDE)
    assert interval.interval_us == 20_000
    client.collect("ATTITUDE", 0.3)  # let the new rate settle
    attitudes = client.collect("ATTITUDE", 2.0)
    stamps = np.array([m.time_boot_ms for m in attitudes]) / 1000.0
    assert np.median(np.diff(stamps)) == pytest.approx(0.02, abs=0.005)
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1).result == 0
    client.collect("ATTITUDE", 0.3)
    assert client.collect("ATTITUDE", 1.0) == []
    assert len(client.collect("GLOBAL_POSITION_INT", 1.0)) >= 7  # others untouched
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 0).result == 0
    assert len(client.collect("ATTITUDE", 1.0)) >= 7  # 0 restores the 10 Hz default
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000).result == mavlink.MAV_RESULT_DENIED


def test_request_message_home_and_autopilot_version(sitl):
    client, _ = sitl("--home", f"{HOME[0]},{HOME[1]}", "--start", "100,50,0")
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    home = client.recv("HOME_POSITION")
    assert (home.latitude, home.longitude) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7))
    # Home in the vehicle's local frame, whose origin is its start point (100 m east, 50 m north)
    # on GPS_GLOBAL_ORIGIN's 1e-7 degree grid (1.1 cm north, 0.75 cm east here).
    assert (home.x, home.y) == pytest.approx((-50.0, -100.0), abs=0.012)
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN).result == 0
    origin = client.recv("GPS_GLOBAL_ORIGIN")
    origin_m = frames.global_to_local(origin.latitude / 1e7, origin.longitude / 1e7, *HOME)
    assert (origin_m.imag, origin_m.real) == pytest.approx((50.0, 100.0), abs=0.012)
    assert (home.x, home.y) == pytest.approx((-origin_m.imag, -origin_m.real), abs=1e-4)  # the same origin
    # origin + LOCAL_POSITION_NED is the position, exactly (float32 metres), with no 1 cm grid
    local = client.recv("LOCAL_POSITION_NED")
    assert (origin_m.imag + local.x, origin_m.real + local.y) == pytest.approx((50.0, 100.0), abs=1e-4)
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    version = client.recv("AUTOPILOT_VERSION")
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert client.command(mavlink.MAV_CMD_GET_HOME_POSITION).result == 0
    client.recv("HOME_POSITION")
    assert client.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == 0
    client.recv("AUTOPILOT_VERSION")


def test_unsupported_commands_are_acked_unsupported(sitl):
    client, _ = sitl()
    for command in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_DO_REPOSITION, 31000):
        assert client.command(command).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, use_int=True).result == mavlink.MAV_RESULT_UNSUPPORTED
    # Modes we do not have are denied, not ignored.
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 1, 0).result == mavlink.MAV_RESULT_DENIED


def test_commands_for_another_system_are_ignored(sitl):
    client, _ = sitl()
    client.conn.mav.command_long_send(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert client.collect("COMMAND_ACK", 1.0) == []
    hb = client.recv("HEARTBEAT")
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_mission_request_list_gets_an_empty_mission(sitl):
    client, _ = sitl()
    client.conn.mav.mission_request_list_send(1, 1, 0)
    count = client.recv("MISSION_COUNT")
    assert count.count == 0 and count.target_system == 255


def _ground_track(client, duration_s: float, home=HOME):
    """(t_s, mission-frame position) from GLOBAL_POSITION_INT over ``duration_s`` of wall time."""
    fixes = client.collect("GLOBAL_POSITION_INT", duration_s)
    t = np.array([m.time_boot_ms for m in fixes]) / 1000.0
    p = frames.global_to_local(np.array([m.lat for m in fixes]) / 1e7, np.array([m.lon for m in fixes]) / 1e7, *home)
    return t, p


def test_parameters_list_read_set_and_change_the_simulation(sitl):
    client, _ = sitl("--speed-m-s", "1.0")
    client.conn.mav.param_request_list_send(1, 1)
    values = client.collect("PARAM_VALUE", 1.0)
    names = {m.param_id for m in values}
    assert {"SIM_SPEED", "SIM_TAU", "SIM_TURN_MAX", "COM_OF_LOSS_T", "NAV_LOITER_RAD"} <= names
    assert all(m.param_count == len(names) and m.param_type == mavlink.MAV_PARAM_TYPE_REAL32 for m in values)
    assert sorted(m.param_index for m in values) == list(range(len(names)))
    client.conn.mav.param_request_read_send(1, 1, b"SIM_SPEED", -1)
    assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_SPEED").param_value == 1.0

    client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.drain()
    client.conn.mav.param_set_send(1, 1, b"SIM_SPEED", 2.5, mavlink.MAV_PARAM_TYPE_REAL32)
    echoed = client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_SPEED")
    assert echoed.param_value == pytest.approx(2.5)
    client.collect("GLOBAL_POSITION_INT", 0.3)
    t, p = _ground_track(client, 2.0)
    speed = np.abs(np.diff(p)) / np.diff(t)
    assert np.median(speed) == pytest.approx(2.5, rel=0.05)  # the running simulation flies faster
    client.drain()
    fix = client.recv("GLOBAL_POSITION_INT")
    assert math.hypot(fix.vx, fix.vy) / 100.0 == pytest.approx(2.5, abs=0.02)

    client.conn.mav.param_set_send(1, 1, b"MAV_SYS_ID", 9.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "MAV_SYS_ID").param_value == 1.0
    client.conn.mav.param_set_send(1, 1, b"SIM_SPEED", -3.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_SPEED").param_value == pytest.approx(2.5)
    client.recv("STATUSTEXT", condition=lambda m: "SIM_SPEED must be in" in m.text)


def _arm_and_offboard(client, yaw_rate_rad_s: float, frame=mavlink.MAV_FRAME_LOCAL_NED) -> None:
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    client.yaw_rate_setpoint(yaw_rate_rad_s, frame)
    ack = client.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    for _ in range(60):  # stream at ~20 Hz until a heartbeat shows OFFBOARD
        client.yaw_rate_setpoint(yaw_rate_rad_s, frame)
        if any(px4_mode(m.custom_mode) == OFFBOARD for m in client.collect("HEARTBEAT", 0.05)):
            return
    raise AssertionError("no OFFBOARD heartbeat")


def test_offboard_needs_a_setpoint_stream_first(sitl):
    client, _ = sitl()
    client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = client.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED


@pytest.mark.parametrize("frame", [mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED])
def test_a_commanded_left_turn_turns_left_on_the_map(sitl, frame):
    """NED yaw rate -0.4 rad/s is a left (counter-clockwise) turn: the mission-frame heading
    from the GLOBAL_POSITION_INT track rises at +0.4 rad/s, ATTITUDE yaw falls at 0.4 rad/s."""
    client, _ = sitl("--speed-m-s", "2.0", "--tau-s", "0")
    _arm_and_offboard(client, -0.4, frame)
    for _ in range(40):  # stream at ~20 Hz while measuring
        client.yaw_rate_setpoint(-0.4, frame)
        client.collect(["ATTITUDE", "GLOBAL_POSITION_INT"], 0.05)
    attitudes, track_t, track_p = [], [], []
    for _ in range(40):
        client.yaw_rate_setpoint(-0.4, frame)
        for m in client.collect(["ATTITUDE", "GLOBAL_POSITION_INT"], 0.05):
            if m.get_type() == "ATTITUDE":
                attitudes.append(m)
            else:
                track_t.append(m.time_boot_ms / 1000.0)
                track_p.append(complex(frames.global_to_local(m.lat / 1e7, m.lon / 1e7, *HOME)))
    yaw_rate = unwrap_rate([m.time_boot_ms / 1000.0 for m in attitudes], [m.yaw for m in attitudes])
    assert yaw_rate == pytest.approx(-0.4, abs=0.02)
    assert np.median([m.yawspeed for m in attitudes]) == pytest.approx(-0.4, abs=1e-6)
    track_heading = np.angle(np.diff(track_p))
    heading_rate = unwrap_rate(np.asarray(track_t[1:]), track_heading)
    assert heading_rate == pytest.approx(0.4, abs=0.03)  # counter-clockwise on the map
    assert all(m.roll < 0 for m in attitudes)  # a left turn banks left


def test_setpoint_timeout_falls_back_to_loiter_and_resumes(sitl):
    """No setpoint for COM_OF_LOSS_T: AUTO_LOITER in HEARTBEAT plus a warning STATUSTEXT;
    setpoints again: OFFBOARD resumes, with a STATUSTEXT."""
    client, _ = sitl("--setpoint-timeout-s", "0.5")
    _arm_and_offboard(client, -0.2)
    lost = client.recv("STATUSTEXT", timeout_s=3.0, condition=lambda m: "Setpoints lost" in m.text)
    assert lost.severity == mavlink.MAV_SEVERITY_WARNING
    loiter = client.recv("HEARTBEAT", timeout_s=2.0, condition=lambda m: px4_mode(m.custom_mode) == LOITER)
    assert loiter.base_mode & mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    client.yaw_rate_setpoint(-0.2)
    client.recv("STATUSTEXT", timeout_s=2.0, condition=lambda m: "resumed" in m.text)
    modes = []
    for _ in range(30):  # keep streaming at ~20 Hz: it stays in OFFBOARD
        client.yaw_rate_setpoint(-0.2)
        modes += [px4_mode(m.custom_mode) for m in client.collect("HEARTBEAT", 0.05)]
    assert modes and all(mode == OFFBOARD for mode in modes[1:])


def test_attitude_target_bank_is_a_coordinated_turn(sitl):
    """A 20 degree right bank at 10 m/s: yaw rate g tan(20 deg) / V = 0.357 rad/s."""
    client, _ = sitl("--speed-m-s", "10", "--tau-s", "0")
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    roll = math.radians(20.0)
    q = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]

    def bank():
        client.conn.mav.set_attitude_target_send(0, 1, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                                                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                                                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE, q, 0, 0, 0, 0.5)

    bank()
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
    rates = []
    for _ in range(20):
        bank()
        rates += [m.yawspeed for m in client.collect("ATTITUDE", 0.05)]
    expected = 9.80665 * math.tan(roll) / 10.0
    assert np.median(rates[-10:]) == pytest.approx(expected, rel=1e-4)
    attitude = client.recv("ATTITUDE")
    assert attitude.roll == pytest.approx(roll, abs=1e-3)  # reported bank is the commanded one


def test_turn_rate_follows_the_first_order_lag(sitl):
    """Eq. (31): after a step command u, omega(t) = u (1 - exp(-t/tau)); tau = 1 s."""
    client, _ = sitl("--tau-s", "1.0", "--speed-m-s", "1.0")
    client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000)
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    client.yaw_rate_setpoint(0.0)
    client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    for _ in range(60):  # 3 s at zero rate: loiter's turn decays away
        client.yaw_rate_setpoint(0.0)
        client.collect("ATTITUDE", 0.05)
    samples = []
    for _ in range(60):
        client.yaw_rate_setpoint(-0.5)
        samples += client.collect("ATTITUDE", 0.05)
    t = np.array([m.time_boot_ms for m in samples]) / 1000.0
    w = np.array([m.yawspeed for m in samples])
    started = t[np.argmax(w < -0.01)] - 0.02
    model = -0.5 * (1.0 - np.exp(-(t - started) / 1.0))
    after = t > started + 0.1
    assert np.max(np.abs(w[after] - model[after])) < 0.03  # within one 20 ms sample of the model
    assert w[-1] == pytest.approx(-0.5 * (1 - math.exp(-(t[-1] - started))), abs=0.02)


def test_local_and_global_positions_agree(sitl):
    client, _ = sitl("--start", "100,50,1.5708", "--home", f"{HOME[0]},{HOME[1]}")
    fix = client.recv("GLOBAL_POSITION_INT")
    local = client.recv("LOCAL_POSITION_NED")
    position = complex(frames.global_to_local(fix.lat / 1e7, fix.lon / 1e7, *HOME))
    assert position == pytest.approx(100 + 50j, abs=0.02)  # GLOBAL_POSITION_INT is 1e-7 deg ~ 1 cm
    assert (local.x, local.y) == pytest.approx((0.0, 0.0), abs=0.012)  # local origin: its start point, on the 1e-7 deg grid
    assert fix.hdg == 0  # heading pi/2 (north) is yaw 0
    assert fix.relative_alt == 50_000


def test_turn_rate_limit_parameter_caps_the_command(sitl):
    client, _ = sitl("--tau-s", "0", "--turn-max-rad-s", "0.5")
    _arm_and_offboard(client, 2.0)
    rates = []
    for _ in range(20):
        client.yaw_rate_setpoint(2.0)
        rates += [m.yawspeed for m in client.collect("ATTITUDE", 0.05)]
    assert np.median(rates[-8:]) == pytest.approx(0.5, abs=1e-6)
    # POSITION_TARGET_LOCAL_NED reports the setpoint being flown, after the limit.
    client.drain()
    client.yaw_rate_setpoint(2.0)
    target = client.recv("POSITION_TARGET_LOCAL_NED")
    assert target.yaw_rate == pytest.approx(0.5, abs=1e-6) and target.type_mask == 1479
    client.conn.mav.param_set_send(1, 1, b"SIM_TURN_MAX", 1.5, mavlink.MAV_PARAM_TYPE_REAL32)
    client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_TURN_MAX")
    client.drain()
    rates = []
    for _ in range(20):
        client.yaw_rate_setpoint(2.0)
        rates += [m.yawspeed for m in client.collect("ATTITUDE", 0.05)]
    assert np.median(rates[-8:]) == pytest.approx(1.5, abs=1e-6)


def test_velocity_only_setpoint_steers_onto_its_course(sitl):
    """SET_POSITION_TARGET_LOCAL_NED with velocity but yaw rate ignored: the aircraft turns
    onto the velocity's course (here due east, yaw pi/2) at its own constant speed."""
    client, _ = sitl("--start", "0,0,1.5708", "--speed-m-s", "3")  # heading north
    mask = 0b0000110111000111  # position, acceleration, yaw and yaw rate ignored
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0

    def east():
        client.conn.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                           0, 0, 0, 0.0, 5.0, 0, 0, 0, 0, 0, 0)

    east()
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == 0
    for _ in range(100):
        east()
        client.collect("ATTITUDE", 0.05)
    client.drain()
    attitude = client.recv("ATTITUDE")
    assert attitude.yaw == pytest.approx(math.pi / 2, abs=0.01)
    fix = client.recv("GLOBAL_POSITION_INT")
    assert (fix.vx, fix.vy) == pytest.approx((0, 300), abs=3)  # cm/s: 3 m/s east, not 5


def test_mission_file_and_vehicle_index_set_the_start(sitl, tmp_path):
    """``--mission FILE --vehicle K`` takes home, speed, lag and vehicle K's start."""
    mission = tmp_path / "m.yaml"
    mission.write_text(
        "home: {lat_deg: 10.0, lon_deg: 20.0}\n"
        "control: {law: beacon}\n"
        "vehicles:\n  speed_m_s: 4.0\n  steering_tau_s: 0.5\n  initial:\n"
        "    - {position_m: [0, 0], heading_rad: 0}\n    - {position_m: [30, -40], heading_rad: 3.1416}\n"
    )
    client, _ = sitl("--mission", str(mission), "--vehicle", "2")
    hb = client.recv("HEARTBEAT")
    assert hb.get_srcSystem() == 2  # sysid defaults to the vehicle index
    fix = client.recv("GLOBAL_POSITION_INT", condition=lambda m: m.get_srcSystem() == 2)
    assert complex(frames.global_to_local(fix.lat / 1e7, fix.lon / 1e7, 10.0, 20.0)) == pytest.approx(30 - 40j, abs=0.02)
    assert fix.hdg == pytest.approx(27000, abs=1)  # heading west
    client.conn.mav.param_request_read_send(2, 1, b"SIM_SPEED", -1)
    assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_SPEED").param_value == 4.0
    client.conn.mav.param_request_read_send(2, 1, b"SIM_TAU", -1)
    assert client.recv("PARAM_VALUE", condition=lambda m: m.param_id == "SIM_TAU").param_value == 0.5


def test_speedup_and_shared_epoch_set_the_mission_clock(sitl):
    """``--speedup 5 --epoch E``: mission time (SYSTEM_TIME.time_unix_usec - E) runs 5x wall time."""
    import time as wall

    epoch = wall.time() - 2.0
    client, _ = sitl("--speedup", "5", "--epoch", repr(epoch))
    first = client.recv("SYSTEM_TIME")
    first_wall = wall.time()
    client.collect("SYSTEM_TIME", 1.5)
    last = client.recv("SYSTEM_TIME")
    last_wall = wall.time()
    mission = (last.time_unix_usec - first.time_unix_usec) / 1e6
    assert mission / (last_wall - first_wall) == pytest.approx(5.0, rel=0.15)
    # Mission time now is (wall - epoch) * speedup, the same in every process given that epoch.
    assert (last.time_unix_usec / 1e6 - epoch) == pytest.approx((last_wall - epoch) * 5.0, abs=1.0)


def test_garbage_on_the_port_is_counted_and_the_vehicle_keeps_flying(sitl):
    import random
    import socket

    client, child = sitl("-v")
    client.recv("HEARTBEAT")
    (vehicle_address,) = client.conn.clients  # where the vehicle's datagrams come from
    rng = random.Random(1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(500):
            s.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), vehicle_address)
        s.sendto(b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00", vehicle_address)  # truncated v2 frame
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    client.recv("HEARTBEAT", condition=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    from tests.processes import ChildProcesses

    _, err = ChildProcesses().stop(child)
    stats = err.strip().splitlines()[-1]
    bad = int(stats.split('"bad_frames": ')[1].split(",")[0])
    assert bad >= 400  # nearly every garbage datagram is at least one bad frame
