"""The agent's core without sockets (issue 20, item 2): ``Agent`` on in-process ``MemoryLink``
ends, against our socket-free kinematic autopilot (``sitl.kinematic_autopilot``), both on one
manual clock.  Every message goes through the real encoders and decoder, as on a UDP link; what
takes a real process several seconds of wall time here takes a fraction of a second, so a whole start-up
and a pilot's takeover are unit tests.  (The same start-up over real sockets and processes is in
``test_agent_process.py`` and ``tests/sitl/``.)"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.kinematic_autopilot import KinematicAutopilot, LinkSession, VehicleConfig
from vehicle_agent.agent import Agent, AgentConfig, AgentLinks
from vehicle_agent.clock import ManualClock
from vehicle_agent.flight_modes import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_AUTO_LOITER, set_mode_params
from vehicle_agent.links import MavlinkEncoder, MemoryLink
from vehicle_agent.mission import load_mission
from vehicle_agent.profiles import get_profile
from vehicle_agent.startup import Phase

from tests.vehicle_agent.test_agent_process import MISSION_YAML

STEP_S = 0.01  # the harness's step (mission s): the autopilot's physics rate, twice the control rate
GCS_SYSID = 255
EPOCH_UNIX_S = 1_798_000_000.0  # mission time 0 (a UNIX time: SYSTEM_TIME carries it)


class Bench:
    """Vehicle 1 of ``MISSION_YAML``: its agent and its kinematic autopilot joined by a memory
    link, its swarm and target links memory ends nobody speaks on, from mission time ``start_s``."""

    def __init__(self, tmp_path: Path, start_s: float = -10.0) -> None:
        path = tmp_path / "m.yaml"
        path.write_text(MISSION_YAML)
        mission = load_mission(path)
        self.clock = ManualClock(start_s=start_s)
        self.clock.epoch_unix_s = EPOCH_UNIX_S
        agent_end, self.vehicle_end = MemoryLink.pair("autopilot")
        swarm, self.swarm_far = MemoryLink.pair("swarm")
        target, _ = MemoryLink.pair("target")
        config = AgentConfig(sysid=1, mission=mission, profile=get_profile("kinematic"),
                             autopilot="memory", swarm="memory", target="memory")
        self.agent = Agent(config, self.clock, AgentLinks(agent_end, swarm, target))
        positions, headings = mission.initial_states()
        self.autopilot = KinematicAutopilot(
            VehicleConfig(sysid=1, speed_m_s=mission.vehicles.speed_m_s, tau_s=mission.vehicles.steering_tau_s,
                          home_lat_deg=mission.home.lat_deg, home_lon_deg=mission.home.lon_deg,
                          start_position_m=complex(positions[0]), start_heading_rad=float(headings[0])),
            boot_time_s=start_s, epoch_unix_s=self.clock.epoch_unix_s)
        self.session = LinkSession()
        self.encoder = MavlinkEncoder(1, 1)
        self.gcs = MavlinkEncoder(GCS_SYSID, 190)
        self.setpoints = 0
        self.phases: list[tuple[float, str]] = []

    def _to_agent(self, messages: list) -> None:
        for message in messages:
            self.vehicle_end.send_bytes(self.encoder.pack(message))

    def run_until(self, end_s: float) -> None:
        """Step both to mission time ``end_s``: the autopilot's telemetry to the agent, the agent's
        step, the agent's messages to the autopilot and its replies back."""
        while self.clock.now_s() < end_s - 1e-9:
            self.clock.advance(STEP_S)
            now_s = self.clock.now_s()
            self.autopilot.advance_to(now_s)
            self._to_agent(self.autopilot.take_statustexts() + self.autopilot.telemetry(self.session, now_s))
            self.agent.step(None)
            for message in self.vehicle_end.receive():
                self.setpoints += message.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                self._to_agent(self.autopilot.handle(message, self.session, now_s))
            if not self.phases or self.phases[-1][1] != self.agent.status.phase:
                self.phases.append((round(now_s, 3), str(self.agent.status.phase)))

    def pilot_sets_mode(self, *mode_params: float) -> list:
        """A ground station's DO_SET_MODE straight to the autopilot (a pilot's switch); its replies."""
        command = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, *mode_params, 0, 0, 0, 0)
        return self.autopilot.handle(self.decode(self.gcs.pack(command)), self.session, self.clock.now_s())

    @staticmethod
    def decode(data: bytes):
        a, b = MemoryLink.pair("decode")
        a.send_bytes(data)
        return b.receive()[0]


def test_a_whole_start_up_in_process_reaches_flying_in_the_profiles_order(tmp_path):
    """The kinematic profile's steps (``Kinematic.start_up_steps``: configuring, arming, mode,
    arming-after-mode, flying) in their order, each proved by the autopilot's own answer: the
    vehicle ends armed in OFFBOARD about a second (the pre-switch stream) after the first
    HEARTBEAT, and the agent streams the law's setpoints at the control rate."""
    bench = Bench(tmp_path)
    bench.run_until(0.5)
    agent, autopilot = bench.agent, bench.autopilot
    seen = [phase for _, phase in bench.phases]
    expected = [str(phase) for phase in get_profile("kinematic").sequence_phases]
    # (configuring is done in the step that starts it, and arming-after-mode only if the mode
    # switch disarmed it: a step already proved is passed through within one agent step)
    assert seen == [phase for phase in expected if phase in seen], bench.phases
    assert Phase.ARMING in seen and Phase.MODE in seen and seen[-1] == Phase.FLYING, bench.phases
    assert agent.status.phase == Phase.FLYING and agent.status.armed and agent.status.in_mode
    assert autopilot.armed and autopilot.mode_name == "OFFBOARD"
    # The start-up took less than its 1 s pre-switch stream plus a few retries, in mission time.
    flying_s = next(t for t, phase in bench.phases if phase == Phase.FLYING)
    assert flying_s < -10.0 + 5.0, bench.phases
    counters = agent.counters()
    assert counters["commands_sent"] >= 2 and counters["commands_refused"] == 0 and counters["acks"] >= 2
    assert counters["links"]["memory:autopilot:0"]["rejected"] == 0
    before = bench.setpoints
    bench.run_until(1.0)
    assert bench.setpoints - before >= 20  # the law's setpoints at the 50 Hz control rate (25 in 0.5 s)


def test_a_pilot_takes_over_in_process_the_agent_stops_and_says_so(tmp_path):
    """``vehicle_agent.startup``: a mode the agent did not ask for, in flight, is a pilot's: the
    phase becomes ``pilot in charge``, setpoints stop, ``pilot_takeovers`` counts it, and the agent
    never switches back by itself."""
    bench = Bench(tmp_path)
    bench.run_until(1.0)
    assert bench.agent.status.phase == Phase.FLYING
    replies = bench.pilot_sets_mode(*set_mode_params(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER))
    assert replies[0].result == mavlink2.MAV_RESULT_ACCEPTED and bench.autopilot.mode_name == "AUTO_LOITER"
    bench.run_until(3.0)  # (the next HEARTBEAT, at 1 Hz, shows the pilot's mode)
    agent = bench.agent
    assert agent.status.phase == Phase.PILOT, bench.phases
    assert agent.counters()["pilot_takeovers"] == 1
    taken_s = next(t for t, phase in bench.phases if phase == Phase.PILOT)
    assert 1.0 < taken_s <= 2.01, bench.phases
    before = bench.setpoints
    bench.run_until(8.0)
    assert bench.setpoints == before  # no setpoint while the pilot has it
    assert agent.status.phase == Phase.PILOT and bench.autopilot.mode_name == "AUTO_LOITER"


# ---------------------------------------------------------------------- the stop (vehicle_agent.safe_stop)


def _stop_until(bench: Bench, end_s: float, answer: bool = True) -> list:
    """Drive the agent's stop (``Agent.step_stopping``) to mission time ``end_s`` against the
    autopilot (``answer=False``: an autopilot that has gone silent); the messages the agent sent."""
    sent = []
    while bench.clock.now_s() < end_s - 1e-9 and not bench.agent.safe_stop.done:
        bench.clock.advance(STEP_S)
        now_s = bench.clock.now_s()
        bench.autopilot.advance_to(now_s)
        if answer:
            bench._to_agent(bench.autopilot.take_statustexts() + bench.autopilot.telemetry(bench.session, now_s))
        bench.agent.step_stopping()
        for message in bench.vehicle_end.receive():
            sent.append(message)
            if answer:
                bench._to_agent(bench.autopilot.handle(message, bench.session, now_s))
    return sent


def test_a_stop_in_flight_leaves_the_vehicle_in_hold_and_the_heartbeat_confirms_it(tmp_path):
    """``--on-stop hold`` (the default): DO_SET_MODE AUTO_LOITER (PX4's main 4, sub 3, as our SITL
    speaks it) until a HEARTBEAT shows it (the SITL's are 1 Hz: confirmed within about a second),
    no setpoint after the stop began, and the result in the agent's counters."""
    bench = Bench(tmp_path)
    bench.run_until(1.0)
    assert bench.agent.status.phase == Phase.FLYING and bench.autopilot.mode_name == "OFFBOARD"
    bench.agent.begin_stop()
    sent = _stop_until(bench, 4.0)
    stop = bench.agent.counters()["stop"]
    assert bench.agent.safe_stop.done and stop["confirmed"], stop
    assert stop["action"] == "hold" and stop["mode"] == "AUTO_LOITER" and stop["skipped"] is None
    assert 0.0 < stop["after_wall_s"] <= 1.0 + 2 * STEP_S, stop  # (the next 1 Hz HEARTBEAT)
    assert bench.autopilot.mode_name == "AUTO_LOITER" and bench.autopilot.armed
    assert [m.get_type() for m in sent] == ["COMMAND_LONG"] * len(sent) and 1 <= len(sent) == stop["requests"] <= 3
    assert (sent[0].command, sent[0].param2, sent[0].param3) == (mavlink2.MAV_CMD_DO_SET_MODE, 4, 3)
    assert bench.agent.counters()["phase"] == Phase.FLYING  # (how the flight ended; the stop is "stop")


def test_a_stop_with_rtl_flies_the_kinematic_vehicle_home(tmp_path):
    """``--on-stop rtl``: our SITL's AUTO_RTL flies to HOME_POSITION (the mission frame's origin)
    and circles it at NAV_LOITER_RAD (5 m)."""
    bench = Bench(tmp_path)
    bench.run_until(1.0)
    bench.agent.begin_stop("rtl")
    _stop_until(bench, 4.0)
    assert bench.agent.counters()["stop"]["confirmed"] and bench.autopilot.mode_name == "AUTO_RTL"
    speed_m_s = bench.autopilot.speed_m_s
    far_m = abs(bench.autopilot.position_m)
    # Fly on for long enough to reach home from there, and then some (the circle settles).
    radii = []
    for _ in range(int((far_m / speed_m_s + 60.0) / STEP_S)):
        bench.autopilot.advance_to(bench.autopilot.time_s + STEP_S)
        radii.append(abs(bench.autopilot.position_m))
    last_lap = radii[-int(2 * math.pi * 5.0 / speed_m_s / STEP_S):]
    assert max(last_lap) < 5.0 + 0.5 and min(last_lap) > 5.0 - 0.5, (min(last_lap), max(last_lap))


def test_a_stop_never_fights_the_pilot(tmp_path):
    """A vehicle a pilot took (``pilot in charge``) stays in the pilot's mode: nothing is sent."""
    bench = Bench(tmp_path)
    bench.run_until(1.0)
    bench.pilot_sets_mode(*set_mode_params(PX4_MAIN_OFFBOARD))  # (harmless: it is in OFFBOARD)
    bench.pilot_sets_mode(1, 4, 5)  # the pilot's RTL ... but not what the agent would ask for
    bench.run_until(3.0)
    assert bench.agent.status.phase == Phase.PILOT
    bench.agent.begin_stop("hold")
    sent = _stop_until(bench, 5.0)
    stop = bench.agent.counters()["stop"]
    assert sent == [] and stop["skipped"] == "the pilot has the vehicle" and not stop["confirmed"], stop
    assert bench.autopilot.mode_name == "AUTO_RTL"


def test_a_stop_that_no_heartbeat_confirms_gives_up_after_its_timeout_and_says_so(tmp_path, caplog):
    """An autopilot gone silent: the request goes out every 0.5 s until ``stop_timeout_wall_s``
    (here 2 s; the manual clock runs at speed-up 1), then the stop ends unconfirmed."""
    bench = Bench(tmp_path)
    bench.agent.config.stop_timeout_wall_s = 2.0
    bench.run_until(1.0)
    bench.agent.begin_stop()
    with caplog.at_level("WARNING", logger="swarmtrack.agent"):
        sent = _stop_until(bench, 10.0, answer=False)
    stop = bench.agent.counters()["stop"]
    assert bench.agent.safe_stop.done and not stop["confirmed"] and stop["after_wall_s"] is None, stop
    assert len(sent) == stop["requests"] == 4  # at 0, 0.5, 1.0 and 1.5 s
    assert bench.clock.now_s() == pytest.approx(3.0, abs=2 * STEP_S)
    assert any("AUTO_LOITER not confirmed in 2 s" in r.getMessage() for r in caplog.records)
