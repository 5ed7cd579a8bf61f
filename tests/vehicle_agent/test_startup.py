"""vehicle_agent.startup on MAVLink messages as an autopilot sends them (packed and parsed by
pymavlink, fed in order): each profile's steps and the message that moves each one on, refusals
logged by name, a HEARTBEAT that undoes a step, and the pilot staying in charge in flight."""

from __future__ import annotations

import logging

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.agent import AgentStatus
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.profiles import get_profile
from vehicle_agent.startup import PILOT, Startup

SYSID = 2
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
STABILIZE, GUIDED, LOITER = 0, 4, 5
PX4_OFFBOARD, PX4_POSCTL = 6 << 16, 3 << 16


def _wire(message):
    """As the autopilot sends it (sysid SYSID, compid 1), parsed back."""
    return mavlink2.MAVLink(None).parse_buffer(MavlinkEncoder(SYSID, 1).pack(message))[0]


def heartbeat(custom_mode: int, armed: bool):
    return _wire(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                    ARMED if armed else DISARMED, custom_mode, 4, 3))


def ack(command: int, result: int):
    return _wire(mavlink2.MAVLink_command_ack_message(command, result, 0, 0, 0, 0))


def ready_messages():
    prearm = 0x10000000
    return [_wire(mavlink2.MAVLink_sys_status_message(prearm, prearm, prearm, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0)),
            _wire(mavlink2.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 100, 100, 0, 0, 10))]


class Bench:
    """A Startup with what it sends and says recorded; the clock is ``now`` (wall = mission)."""

    def __init__(self, profile: str, retake_after_pilot_s: float | None = None) -> None:
        self.status = AgentStatus(phase="configuring")
        self.sent, self.said, self.now = [], [], 0.0
        self.startup = Startup(get_profile(profile), self.status, SYSID, 10.0, 0.05, send=self.sent.append,
                               say=lambda severity, text, swarm: self.said.append((text, swarm)),
                               wall_s=lambda mission_s: mission_s, retake_after_pilot_s=retake_after_pilot_s)

    def feed(self, *messages, advance: bool = True, dt: float = 0.1) -> str:
        self.now += dt
        for message in messages:
            self.startup.take(message, self.now)
        if advance and self.status.phase not in ("flying", PILOT):
            self.startup.advance(self.now)
        return self.status.phase

    def commands(self, command: int) -> list:
        return [m for m in self.sent if m.get_type() == "COMMAND_LONG" and m.command == command]


def test_ardupilot_copter_steps_and_their_proofs(caplog):
    bench = Bench("ardupilot-copter")
    assert bench.feed(heartbeat(STABILIZE, False)) == "waiting for ready"  # (configured at once)
    asked = {m.param1 for m in bench.commands(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)}
    assert {mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT} <= asked
    assert bench.feed(*ready_messages()) == "waiting for ready"  # (no EKF origin yet)
    bench.startup.view.origin_known = True  # (the agent sets it on GPS_GLOBAL_ORIGIN)
    assert bench.feed() == "mode"
    mode = bench.commands(mavlink2.MAV_CMD_DO_SET_MODE)
    assert len(mode) == 1 and (mode[0].param1, mode[0].param2) == (1, GUIDED)
    assert bench.feed(heartbeat(GUIDED, False)) == "arming"
    with caplog.at_level(logging.WARNING, logger="swarmtrack.agent"):
        bench.feed(ack(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_RESULT_FAILED),
                   _wire(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_CRITICAL, b"Arm: Need Position Estimate")))
    assert "autopilot refused MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_FAILED" in caplog.text
    assert "autopilot says [CRITICAL]: Arm: Need Position Estimate" in caplog.text
    assert bench.feed(dt=1.0) == "arming" and len(bench.commands(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)) == 2  # resent after 1 s
    assert bench.feed(heartbeat(GUIDED, True)) == "takeoff"
    takeoff = bench.commands(mavlink2.MAV_CMD_NAV_TAKEOFF)
    assert len(takeoff) == 1 and takeoff[0].param7 == pytest.approx(10.0)
    assert bench.feed(ack(mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_RESULT_ACCEPTED)) == "climbing"
    assert bench.startup.stream() == "none"  # (a velocity setpoint would end the take-off)
    bench.startup.position_seen(9.0)
    assert bench.feed() == "climbing"
    bench.startup.position_seen(9.6)
    assert bench.feed() == "flying" and bench.startup.stream() == "law"


def test_a_disarm_before_flying_sends_the_sequence_back_to_arming():
    bench = Bench("ardupilot-copter")
    bench.feed(heartbeat(STABILIZE, False), *ready_messages())
    bench.startup.view.origin_known = True
    bench.feed(heartbeat(GUIDED, False))
    bench.feed(heartbeat(GUIDED, True))
    assert bench.feed(ack(mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_RESULT_ACCEPTED)) == "climbing"
    assert bench.feed(heartbeat(GUIDED, False)) == "arming"  # (ArduCopter disarmed itself: DISARM_DELAY)
    bench.feed(heartbeat(GUIDED, True))
    assert bench.status.phase == "takeoff" and len(bench.commands(mavlink2.MAV_CMD_NAV_TAKEOFF)) == 2


def _flying(profile: str, mode: int, **kwargs) -> Bench:
    bench = Bench(profile, **kwargs)
    bench.status.phase = "flying"
    bench.startup.setpoint_sent(0.0)
    bench.feed(heartbeat(mode, True), advance=False)
    return bench


def test_a_pilot_takes_over_and_hands_back():
    bench = _flying("ardupilot-copter", GUIDED)
    bench.now = 5.0
    bench.startup.setpoint_sent(bench.now)
    assert bench.feed(heartbeat(LOITER, True), advance=False) == PILOT
    assert bench.startup.stream() == "none" and bench.status.counters.pilot_takeovers == 1
    assert bench.said and bench.said[-1][0].startswith("pilot took over: LOITER") and bench.said[-1][1]  # (to the swarm)
    for _ in range(30):  # the agent leaves the pilot's mode alone
        assert bench.feed(heartbeat(LOITER, True), advance=False, dt=1.0) == PILOT
    assert not bench.commands(mavlink2.MAV_CMD_DO_SET_MODE)
    assert bench.feed(heartbeat(GUIDED, True), advance=False) == "flying"  # handed back
    assert bench.said[-1][0].startswith("pilot handed back")


def test_retake_after_pilot_redoes_the_start_up_from_the_mode():
    bench = _flying("ardupilot-copter", GUIDED, retake_after_pilot_s=3.0)
    bench.now = 5.0
    bench.startup.setpoint_sent(bench.now)
    assert bench.feed(heartbeat(LOITER, True), advance=False) == PILOT
    assert bench.feed(heartbeat(LOITER, True), advance=False, dt=2.0) == PILOT
    assert bench.feed(heartbeat(LOITER, True), advance=False, dt=1.5) == "mode"
    assert bench.feed() == "mode" and bench.commands(mavlink2.MAV_CMD_DO_SET_MODE)[-1].param2 == GUIDED


def test_a_mode_change_after_the_agents_own_stall_is_the_failsafe_on_px4_only():
    """PX4 leaves OFFBOARD when the setpoints stop: after 2 s without ours, its position mode is
    its failsafe, and the agent asks for OFFBOARD again; ArduPilot's GUIDED needs no stream, so
    there the same change is the pilot's."""
    px4 = _flying("px4-copter", PX4_OFFBOARD)
    px4.now = 5.0  # (the last setpoint at 0 s)
    assert px4.feed(heartbeat(PX4_POSCTL, True), advance=False) == "mode"
    assert px4.status.counters.pilot_takeovers == 0
    copter = _flying("ardupilot-copter", GUIDED)
    copter.now = 5.0
    assert copter.feed(heartbeat(LOITER, True), advance=False) == PILOT


def test_after_a_lost_link_a_vehicle_in_the_pilots_mode_stays_the_pilots():
    bench = _flying("ardupilot-copter", GUIDED)
    bench.startup.restart(was_flying=True)  # (the agent's link came back)
    assert bench.status.phase == "configuring"
    assert bench.feed(heartbeat(LOITER, True)) == PILOT
    assert not bench.commands(mavlink2.MAV_CMD_DO_SET_MODE)


def _param_value(name: str, value: float, param_type: int):
    return _wire(mavlink2.MAVLink_param_value_message(name.encode(), value, param_type, 100, 1))


def test_the_autopilots_own_fence_is_set_before_arming_and_read_back(caplog):
    """The fence step (``startup.fence_step``, from ``profiles.autopilot_fence``): after configuring,
    every parameter is sent (an integer as INT32: PX4 takes its four bytes, ``bytewise_params``)
    and sent again each second until its PARAM_VALUE echoes the value; only then the start-up goes
    on to readiness and arming."""
    import struct

    from vehicle_agent.mission import Safety, Fence
    from vehicle_agent.profiles import autopilot_fence

    fence = autopilot_fence(get_profile("px4-copter"), Safety(fence=Fence(radius_m=100.0)), start_distance_m=6.0)
    assert fence == (("GF_MAX_VER_DIST", 130.0, False), ("GF_MAX_HOR_DIST", 116.0, False), ("GF_ACTION", 3, True))
    bench = Bench("px4-copter")
    bench.startup = Startup(get_profile("px4-copter"), bench.status, SYSID, 10.0, 0.05, send=bench.sent.append,
                            say=lambda severity, text, swarm: None, wall_s=lambda mission_s: mission_s, fence=fence)
    assert bench.feed(heartbeat(PX4_POSCTL, False)) == "fence"
    sets = {m.param_id: m for m in bench.sent if m.get_type() == "PARAM_SET"}
    assert set(sets) == {"GF_MAX_VER_DIST", "GF_MAX_HOR_DIST", "GF_ACTION"}
    assert sets["GF_ACTION"].param_type == mavlink2.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", sets["GF_ACTION"].param_value))[0] == 3  # byte-wise
    assert sets["GF_MAX_HOR_DIST"].param_value == 116.0 and sets["GF_MAX_HOR_DIST"].param_type == mavlink2.MAV_PARAM_TYPE_REAL32
    assert not any(m.get_type() == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM for m in bench.sent)
    # Two read back, the third not yet: still the fence step; a second later only that one is sent again.
    bytes_of_3 = struct.unpack("<f", struct.pack("<i", 3))[0]
    bench.feed(_param_value("GF_MAX_VER_DIST", 130.0, mavlink2.MAV_PARAM_TYPE_REAL32),
               _param_value("GF_ACTION", bytes_of_3, mavlink2.MAV_PARAM_TYPE_INT32))
    before = len(bench.sent)
    assert bench.feed(dt=1.1) == "fence"
    assert [m.param_id for m in bench.sent[before:] if m.get_type() == "PARAM_SET"] == ["GF_MAX_HOR_DIST"]
    assert bench.feed(_param_value("GF_MAX_HOR_DIST", 116.0, mavlink2.MAV_PARAM_TYPE_REAL32)) == "waiting for ready"


def test_ardupilot_fence_parameters_are_its_fence_type_bits_and_rtl():
    from vehicle_agent.mission import Fence, Safety
    from vehicle_agent.profiles import autopilot_fence

    ceiling_only = autopilot_fence(get_profile("ardupilot-copter"), Safety(), start_distance_m=3.0)
    assert ceiling_only == (("FENCE_ALT_MAX", 130.0, False), ("FENCE_TYPE", 1, True), ("FENCE_ACTION", 1, True),
                            ("FENCE_ENABLE", 1, True))
    circle = dict((n, v) for n, v, _ in autopilot_fence(get_profile("ardupilot-plane"),
                                                         Safety(fence=Fence(radius_m=500.0), ceiling_m=200.0), 30.0))
    assert circle == {"FENCE_ALT_MAX": 210.0, "FENCE_RADIUS": 540.0, "FENCE_TYPE": 3, "FENCE_ACTION": 1,
                      "FENCE_ENABLE": 1}
    assert autopilot_fence(get_profile("kinematic"), Safety(fence=Fence(radius_m=50.0)), 0.0) == ()  # (no fence in our SITL)


def test_an_agent_started_beside_a_vehicle_armed_in_the_pilots_mode_leaves_it_to_the_pilot():
    """A companion must not fight the pilot, also when its agent (re)starts mid-flight (systemd's
    Restart=, a reboot): on ArduPilot, whose GUIDED stays without setpoints, an armed vehicle in
    another mode was put there by someone else, and the agent yields at once.  On PX4, whose
    offboard-loss failsafe leaves OFFBOARD by itself, the same sight may be that failsafe, and a
    restarted agent takes the vehicle back (docs/deploy.md: stop the unit before taking a vehicle)."""
    copter = Bench("ardupilot-copter")
    assert copter.feed(heartbeat(LOITER, True)) == PILOT
    assert not copter.commands(mavlink2.MAV_CMD_DO_SET_MODE)
    assert copter.said[-1][0].startswith("pilot took over") and "before the agent started" in copter.said[-1][0]
    disarmed = Bench("ardupilot-copter")  # the usual start: on the ground, disarmed
    assert disarmed.feed(heartbeat(LOITER, False)) != PILOT
    in_guided = Bench("ardupilot-copter")  # restarted while flying its mode: it goes on
    assert in_guided.feed(heartbeat(GUIDED, True)) != PILOT
    px4 = Bench("px4-copter")
    assert px4.feed(heartbeat(PX4_POSCTL, True)) != PILOT and px4.status.counters.pilot_takeovers == 0
