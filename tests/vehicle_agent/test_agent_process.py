"""The vehicle agent as a real process (``python -m vehicle_agent``) against real SITL processes
(``python -m sitl vehicle`` and ``python -m sitl target``) on 127.0.0.1, every child stopped by pid.

One flight of a 3-vehicle beacon mission (tau 0, broadcast period 1 s, no delay, target speed
0.3 m/s, control at 50 Hz) at speedup 2, with only vehicle 1 in the air.  The test plays the rest
of the world: it listens on the agent's swarm link (SWARM, a raw socket and pymavlink's parser, as
the relay does) and on a second telemetry link of the vehicle (WATCH, a pymavlink mavutil client),
and after a while it plays peer 2, sending ODOMETRY to the address the agent's own ODOMETRY came
from.  From the recording it checks arming and OFFBOARD before mission time 0, the ODOMETRY stamps
and positions, and that the vehicle flies eq. (2) with the beacon term (34) evaluated on what the
agent should believe: its own state, peers at their mission initial states (since no peer speaks)
or the fake peer once heard, a seeded peer dropped once silent for the 5 s silence timeout, and the
target's latest sensor sample.
"""

from __future__ import annotations

import json
import math
import re
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.target import TargetTrajectory
from sitl.target_emulator import follow_target_message
from gcs.mission_plan import PROCESS_RT_PRIORITY, TICK_RT_PRIORITY
from tests.processes import ChildProcesses, free_udp_port
from tests.sitl.conftest import Client, mavlink
from vehicle_agent import frames
from vehicle_agent.laws import turn_rate_command
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.mission import Mission, load_mission
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, decode_follow_target, decode_odometry, \
    encode_odometry

SPEEDUP = 2.0
EPOCH_LEAD_S = 3.0  # wall seconds from start to mission time 0
FLIGHT_END_S = 7.0  # mission time the recording stops
INJECT_FROM_S = 2.5  # mission time the fake peer 2 starts speaking
INJECT_EVERY_S = 0.5  # ... and speaks again this often (mission s)
SILENCE_TIMEOUT_S = 5.0  # the agent's default --silence-timeout-s
FAKE_PEER = PeerState(2, 10.0 + 40.0j, math.pi / 2, 0.0, 1.0, 0.0)  # far from vehicle 2's initial state
OFFBOARD = 6 << 16

MISSION_YAML = """\
name: agent-process-test
duration_s: 60.0
dt_s: 0.01
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  heading_rad: 0.0
  sensor_period_s: 1.0
vehicles:
  speed_m_s: 1.0
  steering_tau_s: 0.0
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [3.0, 0.0], heading_rad: 1.5708}
    - {position_m: [0.0, 3.0], heading_rad: 3.1416}
control: {law: beacon, K: 0.5, alpha: 0.3, omega0: 0.2, Ks: 0.1, rate_hz: 50, estimator: hold}
comms: {period_s: 1.0, delay_s: 0.0, jitter_s: 0.0, loss: 0.0}
"""


@dataclass
class Flight:
    """What one flight recorded (wall times are ``time.time()`` at reception)."""

    mission: Mission
    mission_path: Path
    epoch: float
    watch: list = field(default_factory=list)  # (wall_s, msg) from the vehicle's WATCH link
    swarm: list = field(default_factory=list)  # (wall_s, msg, sender) on SWARM
    peer2_sent_mission_s: list = field(default_factory=list)  # when the test spoke as peer 2
    peer2: PeerState = FAKE_PEER  # ... and what it said (stamps aside)
    agent_returncode: int | None = None
    agent_stderr: str = ""
    _track: tuple = ()

    def mission_time(self, wall_s: float) -> float:
        return (wall_s - self.epoch) * SPEEDUP

    def of_type(self, kind: str) -> list:
        return [m for _, m in self.watch if m.get_type() == kind]

    def boot_to_mission_s(self) -> float:
        """Mission time = time_boot_ms / 1000 + this, from the vehicle's SYSTEM_TIME."""
        offsets = [(m.time_unix_usec / 1e6 - self.epoch) - m.time_boot_ms / 1e3 for m in self.of_type("SYSTEM_TIME")]
        assert offsets, "no SYSTEM_TIME on WATCH"
        return float(np.median(offsets))

    def own_track(self):
        """``(position times, positions, heading times, unwrapped headings)`` of the vehicle from
        GLOBAL_POSITION_INT and ATTITUDE (50 Hz on WATCH), times in mission seconds."""
        offset = self.boot_to_mission_s()
        home = self.mission.home
        gpi = self.of_type("GLOBAL_POSITION_INT")
        t_pos = np.array([m.time_boot_ms / 1e3 + offset for m in gpi])
        pos = np.array([complex(frames.global_to_local(m.lat / 1e7, m.lon / 1e7, home.lat_deg, home.lon_deg))
                        for m in gpi])
        att = self.of_type("ATTITUDE")
        t_att = np.array([m.time_boot_ms / 1e3 + offset for m in att])
        heading = np.unwrap([float(frames.yaw_to_heading(m.yaw)) for m in att])
        return t_pos, pos, t_att, heading

    def own_state_at(self, t_s: float) -> tuple[complex, float]:
        t_pos, pos, t_att, heading = self._track
        position = complex(np.interp(t_s, t_pos, pos.real), np.interp(t_s, t_pos, pos.imag))
        return position, float(np.interp(t_s, t_att, heading))

    def prepare(self) -> None:
        self._track = self.own_track()


def drain_watch(client: Client, flight: Flight) -> None:
    while True:
        msg = client.conn.recv_match(blocking=False)
        if msg is None:
            return
        if msg.get_type() != "BAD_DATA":
            flight.watch.append((time.time(), msg))


def _drain_swarm(sock: socket.socket, parser, flight: Flight) -> None:
    while True:
        try:
            data, sender = sock.recvfrom(65535)
        except BlockingIOError:
            return
        for msg in parser.parse_buffer(data) or ():
            flight.swarm.append((time.time(), msg, sender))


def _agent_swarm_address(flight: Flight):
    for _, msg, sender in flight.swarm:
        if msg.get_type() == "ODOMETRY" and msg.get_srcSystem() == 1:
            return sender
    return None


def start_vehicle_and_target(children: ChildProcesses, mission_path: Path, ap_port: int, sensor_port: int,
                             watch_port: int, clock: list[str]) -> None:
    """SITL vehicle 1 (to the agent's autopilot port and to WATCH) and the target emulator (to the
    agent's sensor port), at their SCHED_FIFO priorities in missions (``gcs.mission_runner``)."""
    children.start("sitl", "vehicle", "--mission", str(mission_path), "--vehicle", "1",
                   "--out", f"udpout:127.0.0.1:{ap_port}", "--out", f"udpout:127.0.0.1:{watch_port}", *clock,
                   "--rt-priority", str(PROCESS_RT_PRIORITY))
    children.start("sitl", "target", "--mission", str(mission_path), "--out", f"udpout:127.0.0.1:{sensor_port}", *clock,
                   "--rt-priority", str(TICK_RT_PRIORITY))


def ask_watch_rates(watch: Client) -> None:
    """Once the vehicle knows the WATCH client (it answers whoever speaks): HEARTBEAT at 10 Hz and
    the state and setpoint at the agent's 50 Hz, on this link only."""
    for msg_id, interval_us in ((mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100_000),
                                (mavlink.MAVLINK_MSG_ID_ATTITUDE, 20_000),
                                (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20_000),
                                (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 20_000)):
        watch.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us,
                                         0, 0, 0, 0, 0)


def _fly(children: ChildProcesses, tmp: Path) -> Flight:
    mission_path = tmp / "beacon-3.yaml"
    mission_path.write_text(MISSION_YAML)
    mission = load_mission(mission_path)
    ap_port, sensor_port = free_udp_port(), free_udp_port()
    watch = Client()
    swarm = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    swarm.bind(("127.0.0.1", 0))
    swarm.setblocking(False)
    swarm_port = swarm.getsockname()[1]
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    fake_encoder = MavlinkEncoder(2, AGENT_COMPONENT_ID)
    epoch = round(time.time() + EPOCH_LEAD_S, 6)
    flight = Flight(mission=mission, mission_path=mission_path, epoch=epoch)
    clock = ["--epoch", f"{epoch:.6f}", "--speedup", f"{SPEEDUP:g}"]
    try:
        start_vehicle_and_target(children, mission_path, ap_port, sensor_port, watch.port, clock)
        agent = children.start("vehicle_agent", "--sysid", "1", "--mission", str(mission_path),
                               "--autopilot", f"udpin:127.0.0.1:{ap_port}", "--swarm", f"udpout:127.0.0.1:{swarm_port}",
                               "--target", f"udpin:127.0.0.1:{sensor_port}", *clock,
                               "--rt-priority", str(TICK_RT_PRIORITY), "-v")  # as in missions
        rates_set = False
        next_fake_s = INJECT_FROM_S
        end_wall = epoch + FLIGHT_END_S / SPEEDUP
        while time.time() < end_wall:
            if agent.poll() is not None:
                break
            readable, _, _ = select.select([watch.conn.port, swarm], [], [], 0.01)
            if watch.conn.port in readable:
                drain_watch(watch, flight)
            if swarm in readable:
                _drain_swarm(swarm, parser, flight)
            if not rates_set and flight.watch:
                ask_watch_rates(watch)
                rates_set = True
            now_s = flight.mission_time(time.time())
            address = _agent_swarm_address(flight)
            if now_s >= next_fake_s and address is not None:
                stamp = round(now_s, 3)
                state = PeerState(FAKE_PEER.sysid, FAKE_PEER.position_m, FAKE_PEER.heading_rad,
                                  FAKE_PEER.turn_rate_rad_s, FAKE_PEER.speed_m_s, stamp)
                swarm.sendto(fake_encoder.pack(encode_odometry(state, epoch, 50.0)), address)
                flight.peer2_sent_mission_s.append(now_s)
                next_fake_s += INJECT_EVERY_S
        drain_watch(watch, flight)
        _drain_swarm(swarm, parser, flight)
        _, flight.agent_stderr = children.stop(agent)
        flight.agent_returncode = agent.returncode
    finally:
        watch.close()
        swarm.close()
    flight.prepare()
    return flight


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """One recorded flight, shared by the checks below.  Every child is stopped by pid (SIGTERM,
    then SIGKILL), whatever happens."""
    children = ChildProcesses()
    try:
        yield _fly(children, tmp_path_factory.mktemp("agent-process"))
    finally:
        children.stop_all()


def _believed(flight: Flight, t_s: float):
    """What agent 1 should believe at mission time ``t_s``: (positions, headings) in sysid order,
    or None when ``t_s`` is too close to a change of belief to say."""
    positions, headings = flight.mission.initial_states()
    first_fake = flight.peer2_sent_mission_s[0] if flight.peer2_sent_mission_s else math.inf
    own_position, own_heading = flight.own_state_at(t_s)
    if abs(t_s - first_fake) < 0.2 or abs(t_s - SILENCE_TIMEOUT_S) < 0.2:
        return None
    table = [(1, own_position, own_heading)]
    if t_s < first_fake:
        table.append((2, complex(positions[1]), float(headings[1])))
    else:
        table.append((2, flight.peer2.position_m, flight.peer2.heading_rad))
    if t_s < SILENCE_TIMEOUT_S:  # vehicle 3 never speaks: dropped once silent for the timeout
        table.append((3, complex(positions[2]), float(headings[2])))
    return np.array([p for _, p, _ in table]), np.array([h for _, _, h in table])


def _target_sample(flight: Flight, k: int):
    """The FOLLOW_TARGET sample of mission second ``k`` exactly as the agent decodes it."""
    msg = follow_target_message(TargetTrajectory(flight.mission.target), flight.mission, float(k))
    parsed = mavlink2.MAVLink(None).parse_buffer(MavlinkEncoder(200, 1).pack(msg))[0]
    return decode_follow_target(parsed, flight.mission.home.lat_deg, flight.mission.home.lon_deg)


def _expected_command(flight: Flight, t_s: float, peer2=None) -> float | None:
    believed = _believed(flight, t_s)
    if believed is None:
        return None
    positions, headings = believed
    if peer2 is not None:
        positions, headings = positions.copy(), headings.copy()
        positions[1], headings[1] = peer2
    control = flight.mission.control
    sample = _target_sample(flight, int(math.floor(t_s)))
    return float(turn_rate_command("beacon", 0, positions[0], headings[0], positions, headings, sample.position_m,
                                   sample.velocity_m_s, flight.mission.vehicles.speed_m_s, control.K, control.alpha,
                                   control.omega0, control.Ks))


def _commands(flight: Flight):
    """``(mission time, commanded turn rate)`` the vehicle reports flying (POSITION_TARGET_LOCAL_NED
    yaw_rate = -u), between the first and last telemetry fix."""
    offset = flight.boot_to_mission_s()
    t_pos = flight._track[0]
    out = []
    for msg in flight.of_type("POSITION_TARGET_LOCAL_NED"):
        t = msg.time_boot_ms / 1e3 + offset
        if 0.1 <= t <= min(FLIGHT_END_S, t_pos[-1]):
            out.append((t, float(frames.yaw_rate_to_turn_rate(msg.yaw_rate))))
    return out


CONTROL_PERIOD_S = 0.02


def _agreement(flight: Flight, t_s: float, u: float, peer2=None) -> float | None:
    """|u - law| at the agent's tick that produced the setpoint the vehicle flies at ``t_s``:
    the last 50 Hz tick before ``t_s`` or one of the two before it (latency, a late loop); None near a
    target sample (the agent may still hold the previous one) or a change of belief."""
    if t_s - math.floor(t_s) < 0.1:
        return None
    tick = math.floor(t_s / CONTROL_PERIOD_S + 1e-9) * CONTROL_PERIOD_S
    errors = []
    for t in (tick, tick - CONTROL_PERIOD_S, tick - 2 * CONTROL_PERIOD_S):
        expected = _expected_command(flight, t, peer2)
        if expected is None:
            return None
        errors.append(abs(u - expected))
    return min(errors)


def agreement_after(flight: Flight, from_s: float, other_peer2: tuple[complex, float]):
    """For each setpoint the vehicle flew from ``from_s`` on (but near a change of belief or a
    target sample): ``(times, |u - law on what the agent should believe|, |u - law with peer 2 at
    other_peer2 = (position, heading)|)``, as arrays."""
    rows = []
    for t, u in _commands(flight):
        if t >= from_s and (error := _agreement(flight, t, u)) is not None:
            rows.append((t, error, _agreement(flight, t, u, peer2=other_peer2)))
    return tuple(np.array(column) for column in zip(*rows)) if rows else (np.array([]),) * 3


def check_flies_the_law(errors, errors_if_other, label: str, min_setpoints: int) -> None:
    """The vehicle flew the law on what the agent should believe (98 % of setpoints within 0.01
    rad/s, every one within 0.05: on a loaded machine a setpoint now and then comes from a tick
    later than the two the comparison allows for), and the other peer 2 would have made a
    difference the test can see (the two laws cross now and then as the vehicle turns away, hence
    the median)."""
    assert len(errors) >= min_setpoints
    print(f"{label}: {len(errors)} setpoints, |u - law| max {max(errors):.2e} rad/s; vs the law with the other "
          f"peer 2: min {min(errors_if_other):.3f} median {np.median(errors_if_other):.3f} "
          f"max {max(errors_if_other):.3f} rad/s")
    assert np.quantile(errors, 0.98) < 0.01 and max(errors) < 0.05
    assert np.median(errors_if_other) > 0.2


# ---------------------------------------------------------------------------------------------


def test_vehicle_is_armed_and_offboard_before_mission_time_zero(flight):
    heartbeats = [(w, m) for w, m in flight.watch if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    assert heartbeats, "no HEARTBEAT from the vehicle on WATCH"
    flying = [(w, m) for w, m in heartbeats
              if m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == OFFBOARD]
    assert flying, f"never armed in OFFBOARD; agent stderr:\n{flight.agent_stderr}"
    first_wall = flying[0][0]
    print(f"armed + OFFBOARD seen at mission time {flight.mission_time(first_wall):.2f} s")
    assert flight.mission_time(first_wall) < 0.0
    # and it stays so while the agent streams setpoints
    after = [m for w, m in heartbeats if w > first_wall]
    assert after and all(m.custom_mode == OFFBOARD and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in after)
    acks = [m for m in flight.of_type("COMMAND_ACK") if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert len(acks) == 4 and all(m.result == mavlink.MAV_RESULT_ACCEPTED for m in acks)


def test_odometry_once_per_mission_second_stamped_on_the_period(flight):
    odometry = [(w, m) for w, m, _ in flight.swarm if m.get_type() == "ODOMETRY"]
    assert odometry, f"no ODOMETRY on SWARM; agent stderr:\n{flight.agent_stderr}"
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (1, AGENT_COMPONENT_ID) for _, m in odometry)
    stamps = np.array([m.time_usec / 1e6 - flight.epoch for _, m in odometry])
    ks = np.round(stamps).astype(int)
    print(f"ODOMETRY stamps - k: max {np.max(np.abs(stamps - ks)) * 1e6:.1f} us over k = {ks.tolist()}")
    assert ks.tolist() == list(range(len(ks)))  # k = 0, 1, 2, ...: none missed, none repeated
    assert len(ks) >= int(FLIGHT_END_S) - 1
    assert np.max(np.abs(stamps - ks)) < 1e-3
    # sent when due: at mission time k (a little after), not batched
    sent = np.array([flight.mission_time(w) for w, _ in odometry])
    lateness = sent - ks
    print(f"ODOMETRY arrival after its stamp: max {np.max(lateness) * 1e3:.1f} ms of mission time")
    assert np.all(lateness > -0.01) and np.all(lateness < 0.25)


def test_odometry_position_agrees_with_the_vehicle_telemetry(flight):
    odometry = [m for _, m, _ in flight.swarm if m.get_type() == "ODOMETRY" and m.get_srcSystem() == 1]
    t_pos = flight._track[0]
    errors, heading_errors = [], []
    for msg in odometry:
        state = decode_odometry(msg, flight.epoch)
        assert state is not None and state.sysid == 1
        assert state.speed_m_s == pytest.approx(1.0)
        if not t_pos[0] <= state.stamp_s <= t_pos[-1]:
            continue
        position, heading = flight.own_state_at(state.stamp_s)
        errors.append(abs(state.position_m - position))
        heading_errors.append(abs(float(frames.wrap_pi(state.heading_rad - heading))))
    assert len(errors) >= int(FLIGHT_END_S) - 1
    print(f"ODOMETRY vs GLOBAL_POSITION_INT: max {max(errors) * 100:.2f} cm, heading max {max(heading_errors):.4f} rad")
    assert max(errors) < 0.05
    assert max(heading_errors) < 0.01
    # and the vehicle has really flown, from its start at the origin
    assert abs(flight.own_state_at(FLIGHT_END_S - 1.0)[0]) > 2.0


def test_vehicle_flies_the_beacon_tracking_law_on_what_the_agent_believes(flight):
    commands = _commands(flight)
    phase_a = [(t, u) for t, u in commands if t < (flight.peer2_sent_mission_s or [math.inf])[0]]
    assert len(phase_a) >= 50, "too few setpoints before the fake peer spoke"
    errors = [e for e in (_agreement(flight, t, u) for t, u in phase_a) if e is not None]
    assert len(errors) >= 40
    spread = max(u for _, u in phase_a) - min(u for _, u in phase_a)
    print(f"before the peer: {len(errors)} setpoints, |u - law| max {max(errors):.2e} median "
          f"{np.median(errors):.2e} rad/s (command range {spread:.3f} rad/s)")
    assert max(errors) < 0.01
    assert spread > 0.01  # the command moves with the vehicle and the target


def test_fake_peer_changes_the_command(flight):
    """Peer 2's ODOMETRY, sent to the agent's own swarm port: the agent now flies with peer 2 at
    the fake position (and, past the silence timeout, without the never-heard vehicle 3)."""
    assert flight.peer2_sent_mission_s, "the agent never broadcast, so the fake peer had nowhere to speak"
    first_fake = flight.peer2_sent_mission_s[0]
    positions, headings = flight.mission.initial_states()
    seed2 = (complex(positions[1]), float(headings[1]))
    _, errors, errors_if_unheard = agreement_after(flight, first_fake, seed2)
    check_flies_the_law(errors, errors_if_unheard, "after the fake peer (the other: peer 2 unheard)", 60)


def test_agent_stops_cleanly_on_sigterm_with_counters(flight):
    assert flight.agent_returncode == 0, flight.agent_stderr
    lines = [line for line in flight.agent_stderr.splitlines() if "agent 1 stopped: " in line]
    assert len(lines) == 1, flight.agent_stderr
    counters = json.loads(re.search(r"agent 1 stopped: (\{.*\})\s*$", lines[0]).group(1))
    print(f"agent counters: {json.dumps({k: v for k, v in counters.items() if k != 'links'})}")
    assert counters["sysid"] == 1 and counters["phase"] == "flying"
    assert counters["broadcasts"] >= int(FLIGHT_END_S) - 1
    assert counters["peer_states"] >= 1
    # every fake state was taken (the last may still be in flight when SIGTERM arrives)
    assert len(flight.peer2_sent_mission_s) - 1 <= counters["peer_states"] <= len(flight.peer2_sent_mission_s)
    assert counters["peer_rejected"] == 0 and counters["stale_peer_states"] == 0
    assert counters["target_samples"] >= int(FLIGHT_END_S) - 1 and counters["target_rejected"] == 0
    assert counters["peers_dropped"] == 1  # vehicle 3, never heard, after the silence timeout
    assert counters["ticks"] > 0 and counters["setpoints"] > 0


# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["bad-autopilot", "sysid-out-of-mission", "missing-mission", "key-readable-by-others",
                                  "key-wrong-length"])
def test_bad_flags_exit_2_with_one_stderr_line(case, processes, tmp_path):  # noqa: F811
    mission = tmp_path / "m.yaml"
    mission.write_text(MISSION_YAML)
    flags = {"--sysid": "1", "--mission": str(mission), "--autopilot": f"udpin:127.0.0.1:{free_udp_port()}",
             "--swarm": "udpout:127.0.0.1:9", "--target": f"udpin:127.0.0.1:{free_udp_port()}"}
    expected = {"bad-autopilot": "bogus", "sysid-out-of-mission": "sysid 9", "missing-mission": "no such file",
                "key-readable-by-others": "(mode 0644); run: chmod 600", "key-wrong-length": "got 31 bytes"}[case]
    if case == "bad-autopilot":
        flags["--autopilot"] = "bogus"
    elif case == "sysid-out-of-mission":
        flags["--sysid"] = "9"
    elif case.startswith("key-"):
        key = tmp_path / "team.key"
        key.write_bytes(bytes(range(1, 33 if case == "key-readable-by-others" else 32)))
        key.chmod(0o644 if case == "key-readable-by-others" else 0o600)
        flags["--signing-key"] = str(key)
    else:
        flags["--mission"] = str(tmp_path / "absent.yaml")
    child = processes.start("vehicle_agent", *[item for pair in flags.items() for item in pair])
    try:
        out, err = child.communicate(timeout=15)
    finally:
        processes.stop(child)
    assert child.returncode == 2, err
    assert out == ""
    assert len(err.splitlines()) == 1 and err.endswith("\n"), err
    assert "error:" in err and expected in err, err


# ---------------------------------------------------------------------------------------------
# Source bugs found while writing the above (each test fails until the source is fixed).


def _receiver() -> socket.socket:
    """A loopback socket that waits up to 2 s for a datagram."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    return receiver


def in_process_agent(tmp_path: Path, start_s: float, **links: str):
    """Agent 1 of MISSION_YAML on a manual clock at ``start_s``, its links on free loopback ports
    unless given (``autopilot``, ``swarm``, ``target``)."""
    from vehicle_agent.agent import Agent, AgentConfig, open_agent_links
    from vehicle_agent.clock import ManualClock
    from vehicle_agent.profiles import get_profile

    mission_path = tmp_path / "m.yaml"
    mission_path.write_text(MISSION_YAML)
    defaults = {"autopilot": f"udpin:127.0.0.1:{free_udp_port()}", "swarm": f"udpout:127.0.0.1:{free_udp_port()}",
                "target": f"udpin:127.0.0.1:{free_udp_port()}"}
    config = AgentConfig(sysid=1, mission=load_mission(mission_path), profile=get_profile("kinematic"),
                         **{**defaults, **links})
    return Agent(config, ManualClock(start_s=start_s), open_agent_links(config))


def test_broadcast_state_is_the_state_at_its_stamp_even_when_the_fix_is_newer(tmp_path):
    """Agent docstring, item 4: ODOMETRY is "stamped with the mission time the state describes".
    A broadcast due at k P that runs a little late (here 50 ms of mission time: 5 ms of wall time
    at speedup 10) may already hold a fix newer than k P (GLOBAL_POSITION_INT comes at 50 Hz).
    ``Agent.own_state`` clamps the propagation age at 0, so the ODOMETRY stamped k P carries the
    newer fix unchanged: 4 cm and 8 mrad off here (V = 1 m/s, u = 0.2 rad/s), growing with the
    lateness.  Expected: the fix carried back along its arc to k P."""
    from vehicle_agent.agent import OwnFix
    from vehicle_agent.kinematics import propagate_arc

    receiver = _receiver()
    agent = in_process_agent(tmp_path, 5.05, swarm=f"udpout:127.0.0.1:{receiver.getsockname()[1]}")
    try:
        agent.status.armed = True
        agent.fix = OwnFix(position_m=10.0 + 20.0j, heading_rad=0.5, turn_rate_rad_s=0.2, stamp_s=5.04,
                           boot_to_mission_s=0.0)
        agent.step()  # the broadcast of t = 5 s, 50 ms late
        data, _ = receiver.recvfrom(65535)
    finally:
        agent.close()
        receiver.close()
    msg = mavlink2.MAVLink(None).parse_buffer(data)[0]
    state = decode_odometry(msg, 0.0)
    assert state.stamp_s == pytest.approx(5.0, abs=1e-6)
    position, heading = propagate_arc(10.0 + 20.0j, 0.5, 0.2, 1.0, 5.0 - 5.04)
    assert abs(state.position_m - complex(position)) < 1e-4, \
        f"ODOMETRY stamped 5.0 s is {abs(state.position_m - complex(position)) * 100:.1f} cm from the state at 5.0 s"
    assert abs(float(frames.wrap_pi(state.heading_rad - float(heading)))) < 1e-5


@pytest.mark.parametrize("late_wall_ms, revised", [(0.2, True), (3.0, False)])
def test_a_sample_due_at_the_tick_but_handed_over_just_after_it_revises_that_tick(tmp_path, late_wall_ms, revised):
    """Agent docstring, item 3 (ties): the simulator uses a target sample taken at t = 5 s in the
    control tick at 5 s (``sitl/simulator.py``: deliveries and samples due by t, then control).
    The sample reaches the agent a fraction of a millisecond after its tick; within the input
    guard (1 ms of wall time) the tick's command is recomputed with it and sent again, later
    than that it waits for the next tick, 20 ms on.  Speedup 5: 0.2 ms of wall time is 1 ms of
    mission time, 3 ms is 15 ms."""
    from vehicle_agent.agent import Agent, AgentConfig, open_agent_links, OwnFix
    from vehicle_agent.clock import ManualClock
    from vehicle_agent.profiles import get_profile

    mission_path = tmp_path / "m.yaml"
    mission_path.write_text(MISSION_YAML)
    mission = load_mission(mission_path)
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.bind(("127.0.0.1", 0))
    autopilot.setblocking(False)
    sensor_port = free_udp_port()
    config = AgentConfig(sysid=1, mission=mission, profile=get_profile("kinematic"),
                         autopilot=f"udpout:127.0.0.1:{autopilot.getsockname()[1]}",
                         swarm=f"udpout:127.0.0.1:{free_udp_port()}", target=f"udpin:127.0.0.1:{sensor_port}")
    clock = ManualClock(start_s=5.0, speedup=5.0)
    agent = Agent(config, clock, open_agent_links(config))
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    parser = mavlink2.MAVLink(None)

    def yaw_rates() -> list[float]:
        rates = []
        while True:
            try:
                data = autopilot.recv(65535)
            except BlockingIOError:
                return rates
            rates += [m.yaw_rate for m in parser.parse_buffer(data) or () if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

    try:
        agent.status.phase, agent.status.armed, agent.status.in_mode = "flying", True, True
        agent.fix = OwnFix(position_m=1.0 + 2.0j, heading_rad=0.3, turn_rate_rad_s=0.0, stamp_s=5.0,
                           boot_to_mission_s=0.0)
        agent.step()  # the tick at 5 s, before the sample of 5 s is here (it holds the t = 0 state)
        time.sleep(0.1)
        before = yaw_rates()
        assert len(before) == 1 and before[-1] != 0.0
        trajectory = TargetTrajectory(mission.target)
        sample = follow_target_message(trajectory, mission, 5.0)
        sensor.sendto(sample.pack(mavlink2.MAVLink(None, srcSystem=200, srcComponent=1)), ("127.0.0.1", sensor_port))
        time.sleep(0.05)  # it is in the agent's socket; on the mission clock it arrives late_wall_ms after 5 s
        clock.advance(late_wall_ms * 1e-3 * clock.speedup)
        agent.step()
        time.sleep(0.05)
        after = yaw_rates()
    finally:
        counters = agent.close()
        autopilot.close()
        sensor.close()
    assert counters["target_samples"] == 1
    assert counters["tick_revisions"] == (1 if revised else 0)
    assert len(after) == (1 if revised else 0)
    if revised:  # the command from the new sample: not the one sent at the tick
        assert after[0] != pytest.approx(before[-1], abs=1e-6)


def test_own_position_is_the_ekf_origin_plus_local_position_not_the_1e7_degree_grid(tmp_path):
    """Agent docstring, item 1: GLOBAL_POSITION_INT carries 1e-7 degree (1.1 cm north here), so
    once GPS_GLOBAL_ORIGIN is known the position is origin + LOCAL_POSITION_NED (float metres),
    and a later GLOBAL_POSITION_INT no longer moves it.  Real messages over a real socket."""
    from vehicle_agent.agent import Agent, AgentConfig, open_agent_links
    from vehicle_agent.clock import ManualClock
    from vehicle_agent.profiles import get_profile

    mission_path = tmp_path / "m.yaml"
    mission_path.write_text(MISSION_YAML)
    mission = load_mission(mission_path)
    home = (mission.home.lat_deg, mission.home.lon_deg)
    port = free_udp_port()
    config = AgentConfig(sysid=1, mission=mission, profile=get_profile("kinematic"), autopilot=f"udpin:127.0.0.1:{port}",
                         swarm=f"udpout:127.0.0.1:{free_udp_port()}", target=f"udpin:127.0.0.1:{free_udp_port()}")
    agent = Agent(config, ManualClock(start_s=1.0), open_agent_links(config))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    true_position = 3.21234 + 4.56789j
    origin_lat, origin_lon = frames.local_to_global(0.004 + 0.003j, *home)  # off the grid: rounded
    origin_e7 = (int(round(float(origin_lat) * 1e7)), int(round(float(origin_lon) * 1e7)))
    origin_m = complex(frames.global_to_local(origin_e7[0] / 1e7, origin_e7[1] / 1e7, *home))
    north, east = frames.mission_to_ned(true_position - origin_m)
    lat, lon = frames.local_to_global(true_position, *home)
    gpi = mavlink2.MAVLink_global_position_int_message(1000, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
                                                        538000, 50000, 0, 0, 0, 0)

    def deliver(*messages) -> None:
        for message in messages:
            vehicle.sendto(message.pack(mav), ("127.0.0.1", port))
        time.sleep(0.05)
        agent.step()

    try:
        deliver(mavlink2.MAVLink_system_time_message(int(1e6), 0), gpi)
        before_origin = agent.fix.position_m
        deliver(mavlink2.MAVLink_gps_global_origin_message(*origin_e7, 488000, 0),
                mavlink2.MAVLink_local_position_ned_message(1000, float(north), float(east), -50.0, 0, 0, 0))
        with_origin = agent.fix.position_m
        deliver(gpi)
        after_gpi = agent.fix.position_m
    finally:
        agent.close()
        vehicle.close()
    assert 1e-3 < abs(before_origin - true_position) < 0.012  # the grid's error, up to ~1 cm
    assert abs(with_origin - true_position) < 1e-5  # float32 metres
    assert after_gpi == with_origin


def _command_params(msg) -> list[float]:
    """param1..param7 of a COMMAND_LONG, or of a COMMAND_INT (whose 5-7 are x, y, z)."""
    if msg.get_type() == "COMMAND_INT":
        return [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]


def test_ardupilot_copter_profile_takes_off_before_flying(processes, tmp_path):  # noqa: F811
    """profiles.py: ardupilot-copter is "GUIDED (custom mode 4), takeoff to the mission altitude
    first" and ``Profile.takeoff_first`` is True, but nothing in the agent reads it: against an
    ArduCopter-like autopilot (played here over UDP) the agent sets GUIDED, arms, and goes straight
    to velocity setpoints on the ground; it never sends MAV_CMD_NAV_TAKEOFF (a real ArduCopter
    would sit on the ground and disarm itself).  (The start-up now waits for the autopilot to be
    ready first: the played autopilot says so; tests/autopilots fly the real one.)"""
    mission = tmp_path / "m.yaml"
    mission.write_text(MISSION_YAML)
    ap_port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    encoder = MavlinkEncoder(1, 1)
    parser = mavlink2.MAVLink(None)
    agent = processes.start("vehicle_agent", "--sysid", "1", "--mission", str(mission),
                            "--autopilot", f"udpin:127.0.0.1:{ap_port}",
                            "--swarm", f"udpout:127.0.0.1:{free_udp_port()}",
                            "--target", f"udpin:127.0.0.1:{free_udp_port()}",
                            "--profile", "ardupilot-copter", "--alt-m", "30", "-v")
    armed, mode = False, 0  # STABILIZE
    commands = []  # (command, params, armed, mode) in arrival order
    setpoints_after_arming = 0
    params_set: dict[str, tuple[float, bool]] = {}  # name -> (value, armed when set)
    armed_at = None
    deadline = time.time() + 8.0
    next_heartbeat = 0.0
    try:
        while time.time() < deadline and agent.poll() is None:
            if time.time() >= next_heartbeat:
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
                sock.sendto(encoder.pack(mavlink2.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, mode,
                    mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY, 3)), ("127.0.0.1", ap_port))
                # what the start-up waits for (vehicle_agent.startup): pre-arm checks pass, a 3D fix,
                # the EKF origin (at the mission's home)
                prearm = 0x10000000
                sock.sendto(encoder.pack(mavlink2.MAVLink_sys_status_message(
                    prearm, prearm, prearm, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0)), ("127.0.0.1", ap_port))
                sock.sendto(encoder.pack(mavlink2.MAVLink_gps_raw_int_message(
                    0, 3, 473977420, 85455940, 488000, 100, 100, 0, 0, 10)), ("127.0.0.1", ap_port))
                sock.sendto(encoder.pack(mavlink2.MAVLink_gps_global_origin_message(
                    473977420, 85455940, 488000)), ("127.0.0.1", ap_port))
                next_heartbeat = time.time() + 0.2
            select.select([sock], [], [], 0.02)
            while True:
                try:
                    data, sender = sock.recvfrom(65535)
                except BlockingIOError:
                    break
                for msg in parser.parse_buffer(data) or ():
                    if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and armed:
                        setpoints_after_arming += 1
                    if msg.get_type() == "PARAM_SET":  # (its own fence, before arming: echoed as ArduPilot does)
                        params_set[msg.param_id] = (msg.param_value, armed)
                        sock.sendto(encoder.pack(mavlink2.MAVLink_param_value_message(
                            msg.param_id.encode(), msg.param_value, msg.param_type, 1, 0)), sender)
                    if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
                        continue
                    params = _command_params(msg)
                    commands.append((msg.command, params, armed, mode))
                    if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                        armed = params[0] > 0.5
                        armed_at = armed_at or time.time()
                    elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                        mode = int(params[1])
                    sock.sendto(encoder.pack(mavlink2.MAVLink_command_ack_message(
                        msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 0, 0)), sender)
            if any(c == mavlink.MAV_CMD_NAV_TAKEOFF for c, *_ in commands):
                break
            if armed_at is not None and time.time() > armed_at + 2.5:
                break  # armed in GUIDED for 2.5 s: a takeoff would have been asked for by now
    finally:
        sock.close()
        processes.stop(agent)
    kinds = [c for c, *_ in commands]
    assert mavlink.MAV_CMD_DO_SET_MODE in kinds and mavlink.MAV_CMD_COMPONENT_ARM_DISARM in kinds, kinds
    assert mode == 4 and armed  # GUIDED, armed: the agent got that far
    # its own fence (vehicle_agent.profiles.autopilot_fence): the mission's 120 m ceiling + 10 m, RTL, set disarmed
    assert {name: value for name, (value, _) in params_set.items()} == {
        "FENCE_ALT_MAX": 130.0, "FENCE_TYPE": 1.0, "FENCE_ACTION": 1.0, "FENCE_ENABLE": 1.0}, params_set
    assert not any(was_armed for _, was_armed in params_set.values())
    takeoffs = [(p, was_armed, was_mode) for c, p, was_armed, was_mode in commands if c == mavlink.MAV_CMD_NAV_TAKEOFF]
    assert takeoffs, (f"no MAV_CMD_NAV_TAKEOFF: commands {kinds}, then {setpoints_after_arming} velocity setpoints "
                      "on the ground")
    params, was_armed, was_mode = takeoffs[0]
    assert was_armed and was_mode == 4  # ArduCopter takes off in GUIDED, armed
    assert params[6] == pytest.approx(30.0)  # to the flight altitude (--alt-m)


def test_a_non_finite_command_is_never_sent(tmp_path, monkeypatch):
    """agent.py: should the law ever return a non-finite turn rate, the agent sends the last good
    command again instead (and counts it in ``bad_commands``)."""
    from vehicle_agent.agent import OwnFix

    autopilot = _receiver()
    agent = in_process_agent(tmp_path, 1.0, autopilot=f"udpout:127.0.0.1:{autopilot.getsockname()[1]}")
    try:
        agent.status.phase, agent.status.armed = "flying", True
        agent.fix = OwnFix(position_m=0j, heading_rad=0.0, turn_rate_rad_s=0.0, stamp_s=1.0, boot_to_mission_s=0.0)
        agent.command_rad_s = 0.25
        monkeypatch.setattr(agent, "compute_command", lambda now_s, own: math.nan)
        agent.step()
        sent = []
        while not any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in sent):
            data, _ = autopilot.recvfrom(65535)  # (it also asks for GPS_GLOBAL_ORIGIN)
            sent += mavlink2.MAVLink(None).parse_buffer(data) or []
    finally:
        agent.close()
        autopilot.close()
    (setpoint,) = [m for m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert setpoint.yaw_rate == pytest.approx(-0.25)  # the held command, NED
    assert agent.status.counters.bad_commands == 1 and agent.command_rad_s == 0.25


def test_agent_asks_for_its_position_and_attitude_at_the_control_rate_and_the_global_fix_slower(tmp_path):
    """Agent docstring, item 1: ATTITUDE and LOCAL_POSITION_NED at ``control.rate_hz`` (50 Hz:
    20 000 us), GLOBAL_POSITION_INT at ``GLOBAL_POSITION_RATE_HZ`` (5 Hz: only its altitude is
    used once the EKF origin is known), SYSTEM_TIME at 1 Hz; MAV_CMD_SET_MESSAGE_INTERVAL to the
    autopilot, read back here over a real loopback socket."""
    from vehicle_agent.startup import GLOBAL_POSITION_RATE_HZ

    autopilot = _receiver()
    agent_port = free_udp_port()
    agent = in_process_agent(tmp_path, -5.0, autopilot=f"udpin:127.0.0.1:{agent_port}")
    agent_address = ("127.0.0.1", agent_port)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    intervals: dict[int, float] = {}
    try:
        heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_PX4, 0, 0,
                                                       mavlink2.MAV_STATE_STANDBY, 3).pack(mav)
        deadline = time.monotonic() + 5.0
        while len(intervals) < 4 and time.monotonic() < deadline:
            autopilot.sendto(heartbeat, agent_address)
            time.sleep(0.01)
            agent.step()
            autopilot.settimeout(0.05)
            try:
                while True:
                    for message in mavlink2.MAVLink(None).parse_buffer(autopilot.recv(65535)) or []:
                        if message.get_type() == "COMMAND_LONG" and message.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                            intervals[int(message.param1)] = message.param2
            except socket.timeout:
                pass
    finally:
        agent.close()
        autopilot.close()
    assert intervals == {mavlink2.MAVLINK_MSG_ID_ATTITUDE: 20_000, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20_000,
                         mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1e6 / GLOBAL_POSITION_RATE_HZ,
                         mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000}
    assert GLOBAL_POSITION_RATE_HZ == 5.0


def test_an_autopilot_of_another_sysid_is_said_once_and_not_taken(tmp_path, caplog):
    """An agent whose ``--sysid`` is not its autopilot's (SYSID_THISMAV / MAV_SYS_ID) waits for its
    own, and says once what it hears instead: otherwise the only sign is a counter."""
    from vehicle_agent.agent import Agent, AgentConfig, open_agent_links
    from vehicle_agent.clock import ManualClock
    from vehicle_agent.profiles import get_profile

    mission_path = tmp_path / "m.yaml"
    mission_path.write_text(MISSION_YAML)
    port = free_udp_port()
    config = AgentConfig(sysid=1, mission=load_mission(mission_path), profile=get_profile("kinematic"),
                         autopilot=f"udpin:127.0.0.1:{port}", swarm=f"udpout:127.0.0.1:{free_udp_port()}",
                         target=f"udpin:127.0.0.1:{free_udp_port()}")
    agent = Agent(config, ManualClock(start_s=-5.0), open_agent_links(config))
    other = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
    ground = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as vehicle, caplog.at_level("WARNING", "swarmtrack.agent"):
        try:
            for _ in range(3):
                vehicle.sendto(heartbeat.pack(other), ("127.0.0.1", port))
                vehicle.sendto(ground.pack(gcs), ("127.0.0.1", port))
                time.sleep(0.05)
                agent.step()
        finally:
            agent.close()
    said = [r.getMessage() for r in caplog.records if "autopilot of system" in r.getMessage()]
    assert said == ["agent 1: the autopilot link carries the autopilot of system 2, not 1: --sysid must be its "
                    "SYSID_THISMAV (ArduPilot) or MAV_SYS_ID (PX4); waiting for system 1"]
    assert agent.status.phase == "waiting for autopilot"
    assert agent.autopilot.stats.ignored_by_reason["other_system"] == 6
