"""The agent flies real autopilots (ArduCopter SITL, PX4 SIH quadcopter) from power-on: the whole
start-up of its profile (``vehicle_agent.startup``), then the law's turn-rate setpoints, with the
autopilot's own estimate and (PX4) its simulator's truth watched on a ground-station link; then a
pilot on that link takes the vehicle and the agent yields (and flies again when handed back).

The instances start together, once for this module (ArduCopter's EKF takes about 45 s to use its GPS;
PX4 is armable in 4 s), each with its agent; the tests take turns on them.  Tolerances, from what
was measured here (30 s of setpoints; figures in docs/autopilots.md):

* yaw rate: ATTITUDE's heading rate against the negated command (NED yaw rate = -u) reported on the
  agent's log link, shifted by the autopilot's response lag (0.1 s ArduCopter, 0.3 s PX4).  ArduCopter
  followed with an RMS error of 0.0044 rad/s, PX4 SIH with 0.030 rad/s (its simulated gyro noise);
  the tolerances are 0.02 and 0.08 rad/s (ArduPlane, 0.012-0.086 measured: 0.15), and at most half
  the commands' mean magnitude (a vehicle not turning at all would be off by that);
* altitude, for --alt-m 10: ArduCopter held 9.87-9.91 m (GLOBAL_POSITION_INT relative_alt): within
  0.5 m here; PX4's estimate (-LOCAL_POSITION_NED.z) 9.77-10.28 m and the simulator's truth 9.20-11.10 m
  above home: within 1.0 and 2.0 m (a velocity-only setpoint drifted 3.6 m in 20 s).
"""

from __future__ import annotations

import math
import statistics
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE, Home, SitlNotFound, free_instance, \
    sitl_directory, start_ardupilot, start_px4
from tests.autopilots.conftest import skip_or_fail
from tests.autopilots.flight import AgentFlight, heading_rate_rad_s, interpolate
from vehicle_agent.startup import PILOT

HOME = Home(47.397742, 8.545594, 488.0, 0.0)
ALT_M = 10.0
#: ArduPlane flies the law at about its cruise speed (ArduPlane SITL: 21-27 m/s over the ground).
#: (px4-plane is not flown here: with the agent's own pitch and throttle its tracking varied from
#: run to run, RMS 0.027-0.109 rad/s, altitude within 9 m; docs/autopilots.md.)
PLANE_SPEED_M_S = {"ardupilot-plane": 22.0}
PLANE_ALT_M = 40.0
STARTUP_TIMEOUT_S = 150.0
SETPOINTS_S = 8.0
#: The first instance numbers tried (free_instance takes the first whose ports are free): away from
#: the low numbers a mission on this machine uses (PX4 sends to 14540+I whoever listens there, so
#: two benches on one PX4 instance number hear each other's vehicle).
FIRST_INSTANCE = {"ardupilot": 10, "px4": 6}
ARDUCOPTER_GUIDED, ARDUCOPTER_LOITER = 4, 5
ARDUPLANE_GUIDED, ARDUPLANE_LOITER = 15, 12
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)


@pytest.fixture(scope="module")
def copters(tmp_path_factory):
    """Every available autopilot (ArduCopter, PX4 quadcopter, ArduPlane) started at once with its
    agent: ``{profile: AgentFlight or (variable, why it is missing)}``; all stopped by pid at the end of this module
    (not of the session: the next module's team mission needs the cores)."""
    started, flights = [], {}
    folder = tmp_path_factory.mktemp("copters")
    try:
        for profile, variable, start in (
                ("ardupilot-copter", ARDUPILOT_DIR_VARIABLE,
                 lambda d: start_ardupilot("copter", free_instance("ardupilot", FIRST_INSTANCE["ardupilot"]), home=HOME, sysid=1,
                                           directory=d, run_dir=folder / "arducopter")),
                ("px4-copter", PX4_DIR_VARIABLE,
                 lambda d: start_px4("quadx", free_instance("px4", FIRST_INSTANCE["px4"]), home=HOME, directory=d,
                                     run_dir=folder / "px4")),
                ("ardupilot-plane", ARDUPILOT_DIR_VARIABLE,
                 lambda d: start_ardupilot("plane", free_instance("ardupilot", FIRST_INSTANCE["ardupilot"]), home=HOME, sysid=1,
                                           directory=d, run_dir=folder / "arduplane"))):
            try:
                directory = sitl_directory(variable)
            except SitlNotFound as missing:
                flights[profile] = (variable, missing)
                continue
            sitl = start(directory)
            started.append(sitl)
            plane = profile.endswith("plane")
            flights[profile] = AgentFlight(sitl, profile, folder / profile, alt_m=PLANE_ALT_M if plane else ALT_M,
                                           speed_m_s=PLANE_SPEED_M_S[profile] if plane else 1.0)
        yield flights
    finally:
        for flight in flights.values():
            if isinstance(flight, AgentFlight):
                flight.stop()
                if flight.sitl not in started:  # (an instance a test started in place of a killed one)
                    flight.sitl.stop()
        for sitl in started:
            sitl.stop()


def _flight(copters, profile: str) -> AgentFlight:
    flight = copters[profile]
    if isinstance(flight, tuple):
        skip_or_fail(*flight)
    return flight


def _flying(flight: AgentFlight) -> float:
    """Wait for the agent to fly the law (once per session); the mission time it started."""
    if not hasattr(flight, "flying_at_s"):
        try:
            flight.flying_at_s = flight.wait_for_phase("flying", STARTUP_TIMEOUT_S)
        except AssertionError as failure:
            flight.flying_at_s = failure  # (the next test on it fails at once, with the same reason)
    if isinstance(flight.flying_at_s, AssertionError):
        raise flight.flying_at_s
    return flight.flying_at_s


def _undisturbed_window(flight: AgentFlight, flying_at: float, guided_mode: int) -> tuple[float, float]:
    """``SETPOINTS_S`` of mission time, from now on, in which the agent flew throughout (no lost
    autopilot link, no mode change: a machine loaded by other work has starved PX4 into its
    offboard-loss failsafe for a second); tries three times."""
    for _ in range(3):
        before = flight.stats()
        start = max(flying_at + 2.0, flight.observer.mission_now_s())  # (2 s: the climb's end settles)
        time.sleep(max(0.0, start + SETPOINTS_S - flight.observer.mission_now_s()))
        end = flight.observer.mission_now_s() - 0.5
        after = flight.stats()
        modes = {m.custom_mode for t, m in flight.observer.get("HEARTBEAT") if start - 1.0 <= t <= end}
        if after.get("phase") == "flying" and modes == {guided_mode} and all(
                after[k] == before[k] for k in ("autopilot_link_losses", "pilot_takeovers")):
            return start, end
        print(f"{flight.sitl.vehicle}: disturbed window (modes {modes}, phase {after.get('phase')}): again")
    raise AssertionError(f"no undisturbed {SETPOINTS_S} s: {flight.log_text()[-2000:]}")


@pytest.mark.parametrize("profile, guided_mode, max_lag_s, rms_tolerance", [
    ("ardupilot-copter", ARDUCOPTER_GUIDED, 0.3, 0.02), ("px4-copter", PX4_OFFBOARD, 0.6, 0.08),
    ("ardupilot-plane", ARDUPLANE_GUIDED, 0.6, 0.15)])
def test_start_up_then_the_yaw_rate_follows_the_law(copters, profile, guided_mode, max_lag_s, rms_tolerance):
    flight = _flight(copters, profile)
    flying_at = _flying(flight)
    stats = flight.stats()
    print(f"{profile}: flying at {flying_at:.1f} s after the agent started (first setpoint {stats['first_setpoint_s']:.1f} s)")
    start, end = _undisturbed_window(flight, flying_at, guided_mode)
    commands = flight.commands(start - 2.0, end + 0.5)
    assert len(commands) >= 0.8 * 10 * (end - start), "the agent's cmd_rate reports (10 Hz) did not come"
    rates = [(t, heading_rate_rad_s(m)) for t, m in flight.observer.get("ATTITUDE") if start <= t <= end]
    assert len(rates) >= 5 * (end - start), f"too few ATTITUDE samples ({len(rates)})"
    by_lag = {}
    for lag_s in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6):
        if lag_s <= max_lag_s:
            errors = [rate + command for t, rate in rates if (command := interpolate(commands, t - lag_s)) is not None]
            by_lag[lag_s] = math.sqrt(statistics.mean(e * e for e in errors))
    lag_s, rms = min(by_lag.items(), key=lambda item: item[1])
    mean_command = statistics.mean(abs(v) for _, v in commands)
    print(f"{profile}: {len(rates)} ATTITUDE samples over {end - start:.1f} s: heading rate vs -command RMS "
          f"{rms:.4f} rad/s at a lag of {lag_s} s ({', '.join(f'{k}: {v:.3f}' for k, v in by_lag.items())}); "
          f"commands |u| mean {mean_command:.3f} rad/s")
    assert mean_command > 0.03
    assert rms < min(rms_tolerance, 0.5 * mean_command)  # (and so it tells turning from not turning)
    assert flight.stats()["phase"] == "flying" and flight.agent.poll() is None


def test_arducopter_holds_the_altitude(copters):
    flight = _flight(copters, "ardupilot-copter")
    flying_at = _flying(flight)
    time.sleep(max(0.0, flying_at + 6.0 - flight.observer.mission_now_s()))
    alts = [m.relative_alt / 1e3 for t, m in flight.observer.get("GLOBAL_POSITION_INT") if t >= flying_at + 2.0]
    print(f"ArduCopter altitude {min(alts):.2f}-{max(alts):.2f} m for {ALT_M} m")
    assert len(alts) >= 20 and all(abs(a - ALT_M) < 0.5 for a in alts)


def test_arduplane_holds_altitude_and_speed_while_banking(copters):
    """ArduPlane keeps pitch and throttle (type_mask 198: roll only): its TECS holds the altitude and
    the airspeed through the law's turns (measured 44-55 m for 50 m and 20-27 m/s, banking up to 64
    deg: within 10 m, and above 15 m/s: no stall, no dive)."""
    flight = _flight(copters, "ardupilot-plane")
    flying_at = _flying(flight)
    time.sleep(max(0.0, flying_at + 10.0 - flight.observer.mission_now_s()))
    fixes = [m for t, m in flight.observer.get("GLOBAL_POSITION_INT") if t >= flying_at + 2.0]
    alts = [m.relative_alt / 1e3 for m in fixes]
    speeds = [math.hypot(m.vx, m.vy) / 100 for m in fixes]
    rolls = [abs(math.degrees(m.roll)) for t, m in flight.observer.get("ATTITUDE") if t >= flying_at + 2.0]
    print(f"ArduPlane: altitude {min(alts):.1f}-{max(alts):.1f} m for {PLANE_ALT_M} m, ground speed "
          f"{min(speeds):.1f}-{max(speeds):.1f} m/s, bank up to {max(rolls):.0f} deg, turn-rate ratio "
          f"{flight.stats().get('turn_rate_ratio')}")
    assert len(alts) >= 40 and all(abs(a - PLANE_ALT_M) < 10.0 for a in alts) and min(speeds) > 15.0
    assert max(rolls) > 5.0  # (it banks: the law's turns reach the autopilot)


def test_px4_copter_holds_the_altitude(copters):
    flight = _flight(copters, "px4-copter")
    flying_at = _flying(flight)
    time.sleep(max(0.0, flying_at + 8.0 - flight.observer.mission_now_s()))
    estimate = [-m.z for t, m in flight.observer.get("LOCAL_POSITION_NED") if t >= flying_at + 2.0]
    truth = [m.alt / 1e3 - HOME.alt_m for t, m in flight.observer.get("HIL_STATE_QUATERNION") if t >= flying_at + 2.0]
    print(f"PX4 altitude: estimate {min(estimate):.2f}-{max(estimate):.2f} m, truth {min(truth):.2f}-{max(truth):.2f} m "
          f"for {ALT_M} m")
    assert len(estimate) >= 20 and all(abs(a - ALT_M) < 1.0 for a in estimate)
    assert len(truth) >= 20 and all(abs(a - ALT_M) < 2.0 for a in truth)


@pytest.mark.parametrize("profile, pilot_mode, pilot_params, guided_params", [
    ("ardupilot-copter", ARDUCOPTER_LOITER, (1, ARDUCOPTER_LOITER, 0), (1, ARDUCOPTER_GUIDED, 0)),
    # (PX4 refuses OFFBOARD without a setpoint stream, and the agent streams none while the pilot
    # has it: a ground station cannot hand it back; --retake-after-pilot is the way there)
    ("px4-copter", PX4_AUTO_LOITER, (1, 4, 3), None),
])
def test_pilot_takes_over_and_the_agent_yields(copters, profile, pilot_mode, pilot_params, guided_params):
    """A ground station on the autopilot's other link switches the flying vehicle to LOITER: the
    agent stops its setpoints, says "pilot took over" to its peers and its logger, and leaves the
    mode alone; when the ground station switches back to the guided mode it flies the law again."""
    flight = _flight(copters, profile)
    _flying(flight)
    observer = flight.observer
    deadline = time.monotonic() + 10.0
    asked = -math.inf
    while flight.stats().get("phase") != PILOT:  # (the ground station asks again each second, as one does)
        acks = [(m.command, m.result) for t, m in observer.get("COMMAND_ACK")]
        assert time.monotonic() < deadline, f"the agent never yielded (ACKs {acks}): {flight.log_text()[-2000:]}"
        if time.monotonic() - asked > 1.0 and (observer.latest("HEARTBEAT") is None
                                                or observer.latest("HEARTBEAT").custom_mode != pilot_mode):
            observer.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, *pilot_params)
            asked = time.monotonic()
        time.sleep(0.1)
    took_over = observer.mission_now_s()
    setpoints = flight.stats()["setpoints"]
    time.sleep(5.0)
    stats = flight.stats()
    modes = [m.custom_mode for t, m in observer.get("HEARTBEAT") if t > took_over + 0.5]
    print(f"{profile}: pilot took over; HEARTBEAT modes since {sorted(set(modes))}, setpoints {setpoints} -> "
          f"{stats['setpoints']}")
    assert stats["phase"] == PILOT and stats["pilot_takeovers"] >= 1
    assert stats["setpoints"] == setpoints  # none sent while the pilot has it
    assert modes and all(mode == pilot_mode for mode in modes)  # and the agent did not switch back
    assert any(text.startswith("pilot took over") for text in flight.swarm_statustexts)
    assert any(text.startswith("pilot took over") for text in flight.statustexts)
    assert "pilot took over: " in flight.log_text() and "LOITER" in flight.log_text()
    if guided_params is None:
        return
    observer.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, *guided_params)  # the pilot hands it back
    deadline = time.monotonic() + 5.0
    while flight.stats().get("phase") != "flying":
        assert time.monotonic() < deadline, f"not flying again: {flight.log_text()[-2000:]}"
        time.sleep(0.1)
    time.sleep(1.0)
    assert flight.stats()["setpoints"] > setpoints


def test_a_restarted_autopilot_is_flown_again(copters):
    """Issue item 5 on one vehicle: the PX4 instance is killed in flight and a fresh one (same
    instance, same ports, on the ground, disarmed) comes up: the agent says the link is lost, stops,
    says it is back, and goes through the whole start-up again to fly the law."""
    flight = _flight(copters, "px4-copter")
    _flying(flight)
    before = flight.stats()
    old = flight.sitl
    old.stop(grace_s=0.0)  # (SIGKILL at once: a crash)
    deadline = time.monotonic() + 10.0
    while flight.stats().get("autopilot_link_losses", 0) == before["autopilot_link_losses"]:
        assert time.monotonic() < deadline, f"the agent never noticed: {flight.log_text()[-1500:]}"
        time.sleep(0.1)
    assert flight.stats()["phase"] == "autopilot link lost"
    fresh = start_px4(old.vehicle, old.instance, home=old.home, run_dir=old.run_dir.parent / "px4-restarted")
    try:
        restarted_at = flight.observer.mission_now_s()
        deadline = time.monotonic() + 60.0
        while not (flight.stats().get("phase") == "flying"
                   and flight.stats()["autopilot_link_recoveries"] > before["autopilot_link_recoveries"]):
            assert time.monotonic() < deadline, f"not flying again: {flight.log_text()[-2000:]}"
            time.sleep(0.2)
        flying_again = flight.observer.mission_now_s()
        log = flight.log_text()
        print(f"px4-copter: restarted instance flown again {flying_again - restarted_at:.1f} s after it started")
        assert "autopilot link lost" in log and "autopilot link back" in log
        heartbeats = [m for t, m in flight.observer.get("HEARTBEAT") if t > restarted_at]
        assert any(not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in heartbeats)  # (it came back on the ground)
        assert heartbeats[-1].custom_mode == PX4_OFFBOARD and heartbeats[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    except BaseException:
        fresh.stop()
        raise
    flight.sitl = fresh  # (flown on by the tests after this one; the module's fixture stops it)


#: The autopilot's own fence the agent sets from the solo mission (ceiling 120 m, fence 300 m about
#: home): 10 m beyond each, RTL on a breach (``profiles.autopilot_fence``); the circle also grows by
#: the vehicle's start's distance from home (the solo mission starts sysid k 3 (k - 1) m out).
OWN_FENCE = {"ardupilot-copter": {"FENCE_ALT_MAX": 130.0, "FENCE_RADIUS": 310.0, "FENCE_TYPE": 3, "FENCE_ACTION": 1,
                                  "FENCE_ENABLE": 1},
             "px4-copter": {"GF_MAX_VER_DIST": 130.0, "GF_MAX_HOR_DIST": 310.0, "GF_ACTION": 3}}
OWN_FENCE["ardupilot-plane"] = OWN_FENCE["ardupilot-copter"]


@pytest.mark.parametrize("profile", ["ardupilot-copter", "px4-copter", "ardupilot-plane"])
def test_the_autopilots_own_fence_is_set_from_the_mission(copters, profile):
    """Read back by a ground station on the autopilot's other link (PARAM_REQUEST_READ), not from
    the agent: the fence parameters the agent set before arming (its ``fence`` step)."""
    import struct

    flight = _flight(copters, profile)
    _flying(flight)
    observer, got = flight.observer, {}
    deadline = time.monotonic() + 15.0
    while set(got) != set(OWN_FENCE[profile]) and time.monotonic() < deadline:
        for name in set(OWN_FENCE[profile]) - set(got):
            observer.send(mavlink.MAVLink_param_request_read_message(flight.sitl.sysid, 1, name.encode(), -1))
        time.sleep(1.0)
        for _, m in observer.get("PARAM_VALUE"):
            name = m.param_id.rstrip("\x00")
            value = m.param_value
            if profile.startswith("px4") and m.param_type == mavlink.MAV_PARAM_TYPE_INT32:
                value = struct.unpack("<i", struct.pack("<f", value))[0]  # (PX4: the integer's own bytes)
            got[name] = value
    got = {name: got[name] for name in OWN_FENCE[profile] if name in got}
    print(f"{profile}: its own fence, read back: {got}")
    start_m = 3.0 * (flight.sitl.sysid - 1)
    expected = {name: value + (start_m if name in ("FENCE_RADIUS", "GF_MAX_HOR_DIST") else 0.0)
                for name, value in OWN_FENCE[profile].items()}
    assert got == pytest.approx(expected), (got, flight.log_text()[-1500:])


#: The hold each profile's stop asks for (``Profile.stop_modes["hold"]``), as HEARTBEAT shows it.
HOLD_MODE = {"ardupilot-copter": ARDUCOPTER_LOITER, "px4-copter": PX4_AUTO_LOITER, "ardupilot-plane": ARDUPLANE_LOITER}


@pytest.mark.parametrize("profile", ["ardupilot-copter", "px4-copter", "ardupilot-plane"])
def test_stopping_the_agent_leaves_its_vehicle_in_hold(copters, profile):
    """The team stop on real autopilots (``vehicle_agent.safe_stop``; last in this module: it ends
    each agent): SIGTERM to the agent, which asks for the profile's hold (ArduCopter LOITER, PX4
    AUTO.LOITER, ArduPlane LOITER) and exits once a HEARTBEAT shows it; the ground-station observer
    (another link of the autopilot, not the agent) sees the vehicle in that mode, armed, after the
    agent is gone.  A vehicle a pilot has (the pilot test above may leave one so) is left alone."""
    flight = _flight(copters, profile)
    _flying(flight)
    before = flight.stats()
    stopped_at = flight.observer.mission_now_s()
    began = time.monotonic()
    flight._kill_agent()  # SIGTERM; the agent stops its vehicle first (at most --stop-timeout-s, 5 s)
    took_s = time.monotonic() - began
    time.sleep(2.0)  # (the autopilot's HEARTBEATs after the agent left)
    stats = flight.stats()
    stop = stats["stop"]
    heartbeats = [(t, m) for t, m in flight.observer.get("HEARTBEAT") if t > stopped_at]
    print(f"{profile}: stop {stop}; agent gone after {took_s:.1f} s; HEARTBEAT modes after the stop "
          f"{sorted({m.custom_mode for t, m in heartbeats})}")
    assert flight.agent.returncode == 0, flight.log_text()[-2000:]
    if before.get("phase") == PILOT:
        assert stop["skipped"] == "the pilot has the vehicle" and stop["requests"] == 0, stop
        return
    assert stop["confirmed"] and stop["action"] == "hold", (stop, flight.log_text()[-2000:])
    assert stop["after_wall_s"] <= 5.0 and took_s < 10.0
    last = heartbeats[-1][1]
    assert last.custom_mode == HOLD_MODE[profile] and last.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
