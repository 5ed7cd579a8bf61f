"""Bad input on every port (issue 5, item 1): each real process (SITL vehicle, target emulator,
relay, agent) gets 100 000 fuzz datagrams (the relay 50 000 at half the rate) (``tests/fuzz.py``: random bytes, truncated, oversized,
bit-flipped and unknown-id frames, MAVLink 1 frames, valid frames with absurd values) over
loopback UDP, paced at 10 000 per second with the last 20 % in one burst (far above any normal
rate: the kernel drops some, and says how many).  Meanwhile the test plays the process's normal
peers and checks that it still does its job on time; afterwards, that its counters account for
every datagram (``tests/reliability/flood.py``) and that nothing absurd got into its state.

Timing bounds are for a shared, loaded 2-core machine: medians of a few milliseconds, maxima of
a few hundred (a process may be descheduled while the test process sends at full speed).  The
relay runs at SCHED_FIFO as in a mission and is held to what a correct relay holds (every state
delivered, p99 under 5 ms; the evidence is in its test).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink2

from gcs.ports import free_udp_ports
from sitl.target import TargetTrajectory
from sitl.target_emulator import follow_target_message
from tests.fuzz import (DECODABLE, DEFAULT_WEIGHTS, autopilot_templates, build_corpus, follow_target_templates,
                        marker, odometry_templates, vehicle_templates)
from tests.reliability.flood import (Endpoint, FloodTarget, check_accounting, flood, read_stats, settle,
                                     summary_line, wait_for_stats)
from tests.vehicle_agent.test_agent_process import MISSION_YAML as AGENT_TEST_MISSION_YAML
from vehicle_agent.links import FrameDecoder, LinkStats
from vehicle_agent.mission import load_mission
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry

pytestmark = pytest.mark.fuzz  # in the default run (select with -m fuzz, skip with -m "not fuzz")

FUZZ_DATAGRAMS = 100_000
START_TIMEOUT_S = 20.0
EPOCH_LEAD_S = 3.0  # wall seconds from a process's start to mission time 0
OFFBOARD = (6 << 16)
SPEED_M_S = 2.0
YAW_RATE_RAD_S = 0.2
MARKER = marker()


def _mission(tmp_path: Path) -> Path:
    """The agent process test's mission (three vehicles, beacon law, 50 Hz control), with a target
    sensor at 10 Hz and broadcasts at 5 Hz so that a flood of a few seconds sees many of both."""
    mission = yaml.safe_load(AGENT_TEST_MISSION_YAML)
    mission.update(name="fuzz", duration_s=600.0)
    mission["target"]["sensor_period_s"] = 0.1
    mission["comms"]["period_s"] = 0.2
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(mission))
    return path


def _link(stats_path: Path, key: str):
    """``link_totals`` for :func:`settle`: one link's counters from a stats file."""
    def totals() -> dict | None:
        stats = read_stats(stats_path)
        return None if stats is None else stats["links"].get(key)
    return totals


def _lateness_s(endpoint: Endpoint, kind: str, sysid: int, between) -> np.ndarray:
    """Arrival (kernel stamp) minus the instant each ``kind`` message describes (its
    time_boot_ms on the sender's SYSTEM_TIME clock): how late the sender's loop sent it."""
    times = endpoint.of_type("SYSTEM_TIME", sysid)
    boot_unix_s = float(np.median([m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3 for _, m in times]))
    return np.array([t - (boot_unix_s + m.time_boot_ms / 1e3) for t, m in endpoint.of_type(kind, sysid, between)])


# -- the corpus ------------------------------------------------------------------------------


def test_the_corpus_is_fast_deterministic_and_decodes_as_its_categories_say():
    templates = vehicle_templates(1) + odometry_templates([1, 2], 1.7e9)
    started = time.perf_counter()
    corpus = build_corpus(templates, FUZZ_DATAGRAMS, seed=9)
    build_s = time.perf_counter() - started
    assert build_s < 3.0, f"{FUZZ_DATAGRAMS} datagrams took {build_s:.2f} s"
    small = [bytes(d) for d in build_corpus(templates, 1000, seed=9).datagrams]
    assert [bytes(d) for d in build_corpus(templates, 1000, seed=9).datagrams] == small  # same seed, same bytes
    assert [bytes(d) for d in build_corpus(templates, 1000, seed=10).datagrams] != small
    counts = corpus.counts()
    for category, weight in DEFAULT_WEIGHTS.items():  # binomial: 5 sd is under 0.8 % of 100 000
        assert abs(counts[category] - weight * FUZZ_DATAGRAMS) < 0.008 * FUZZ_DATAGRAMS, category
    decoder, stats = FrameDecoder(), LinkStats()
    for datagram, category in zip(corpus.datagrams[:5000], corpus.categories[:5000]):
        messages = decoder.decode_datagram(bytes(datagram), stats)
        assert len(messages) == (1 if category in DECODABLE else 0), category
        if category == "mavlink1":
            assert messages[0].get_msgbuf()[0] == mavlink2.PROTOCOL_MARKER_V1
    assert stats.oversized == corpus.categories[:5000].count("oversized")
    assert {"prefix", "crc", "truncated", "unknown_id"} <= set(stats.bad_by_reason)
    print(f"corpus: {FUZZ_DATAGRAMS} datagrams from {len(templates)} templates in {build_s:.2f} s: {counts}")


# -- SITL vehicle ------------------------------------------------------------------------------


def test_sitl_vehicle_refuses_a_fuzz_flood_and_keeps_flying_on_time(processes, tmp_path):
    job, fuzz = Endpoint(), Endpoint()
    stats_path = tmp_path / "vehicle.json"
    child = processes.start("sitl", "vehicle", "--sysid", "1", "--speed-m-s", str(SPEED_M_S),
                            "--out", f"udpout:127.0.0.1:{job.port}", "--out", f"udpout:127.0.0.1:{fuzz.port}",
                            "--stats-file", str(stats_path), "-v")
    try:
        _, _, vehicle = job.wait_for(lambda m: m.get_type() == "HEARTBEAT", START_TIMEOUT_S)
        _, _, fuzz_address = fuzz.wait_for(lambda m: True, START_TIMEOUT_S)  # where the fuzz link listens
        fuzz.keep = "none"  # (what the vehicle answers the fuzz is left unread)
        fuzz_key = f"udpout:127.0.0.1:{fuzz.port}"

        def setpoint() -> None:
            job.send(mavlink2.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, YAW_RATE_RAD_S), vehicle)

        def command(number: int, *params: float):
            p = list(params) + [0.0] * (7 - len(params))
            job.send(mavlink2.MAVLink_command_long_message(1, 1, number, 0, *p), vehicle)
            return job.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == number, 5.0)[1]

        assert command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink2.MAV_RESULT_ACCEPTED
        for _ in range(12):
            setpoint()
            time.sleep(0.05)
        assert command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == mavlink2.MAV_RESULT_ACCEPTED
        corpus = build_corpus(vehicle_templates(1), FUZZ_DATAGRAMS, seed=1)
        target = FloodTarget(fuzz_address, corpus)
        requests: list[float] = []
        due = {"setpoint": 0.0, "param": 0.0}

        def service() -> None:
            now = time.monotonic()
            if now >= due["setpoint"]:
                setpoint()
                due["setpoint"] = now + 0.05
            if now >= due["param"]:
                job.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"SIM_SPEED", -1), vehicle)
                requests.append(time.time())
                due["param"] = now + 0.5
            job.pump()

        report = flood(fuzz.sock, [target], service)
        totals = settle(fuzz.sock, target, MARKER, _link(stats_path, fuzz_key), lambda: len(corpus) + target.markers,
                        service=service)
        version = command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert version.result == mavlink2.MAV_RESULT_ACCEPTED  # still answers commands
        _, err = processes.stop(child)
    finally:
        job.close()
        fuzz.close()
    assert child.returncode == 0, err
    final = read_stats(stats_path)
    print(summary_line("sitl vehicle", report, target, totals))
    window = (report.start_unix_s, report.end_unix_s)

    # It kept stepping and sending on time during the flood (10 Hz ATTITUDE, from its SYSTEM_TIME clock).
    attitudes = job.of_type("ATTITUDE", 1, window)
    lateness = _lateness_s(job, "ATTITUDE", 1, window)
    gaps = np.diff([t for t, _ in attitudes])
    print(f"  ATTITUDE during the flood: {len(attitudes)} in {report.wall_s:.1f} s, gaps max {gaps.max() * 1e3:.0f} ms, "
          f"lateness median {np.median(lateness) * 1e3:.1f} ms, p99 {np.percentile(lateness, 99) * 1e3:.1f} ms, "
          f"max {lateness.max() * 1e3:.0f} ms")
    assert len(attitudes) >= 0.8 * 10.0 * report.wall_s
    assert gaps.max() < 0.5
    assert np.median(lateness) < 0.015 and lateness.max() < 0.5
    # ... and flew: the commanded turn, at its speed, in OFFBOARD all along.
    assert all(abs(m.yawspeed - YAW_RATE_RAD_S) < 1e-3 for _, m in attitudes)
    positions = [m for _, m in job.of_type("LOCAL_POSITION_NED", 1, window)]
    path_m = sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in zip(positions, positions[1:]))
    flown_s = (positions[-1].time_boot_ms - positions[0].time_boot_ms) / 1e3
    assert path_m == pytest.approx(SPEED_M_S * flown_s, rel=0.02)
    heartbeats = [m for _, m in job.of_type("HEARTBEAT", 1, window)]
    assert heartbeats and all(m.custom_mode == OFFBOARD and m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
                              for m in heartbeats)
    # It answered every parameter request, with the value it was started with.
    values = [m for _, m in job.of_type("PARAM_VALUE", 1) if m.param_id == "SIM_SPEED"]
    assert len(values) >= len(requests) - 1 and all(m.param_value == SPEED_M_S for m in values)

    # Nothing absurd got in: every fuzz frame was ignored or rejected, parameters are as started.
    check_accounting(totals, corpus, target.markers)
    assert totals["used"] == 0
    assert {"bad_params", "bad_setpoint", "param_out_of_range", "unknown_param", "read_only", "unsupported_command",
            "mode_refused"} <= set(totals["rejected_by_reason"])
    assert {"other_target", "unhandled"} <= set(totals["ignored_by_reason"])
    assert {"prefix", "crc", "truncated", "unknown_id"} <= set(totals["bad_by_reason"])
    assert final["params"] == {"SIM_SPEED": SPEED_M_S, "SIM_TAU": 0.0, "SIM_TURN_MAX": 3.0, "COM_OF_LOSS_T": 3.0,
                               "NAV_LOITER_RAD": 5.0, "SIM_RATE_HZ": 100.0, "MAV_SYS_ID": 1.0}
    assert final["armed"] and final["mode"] == "OFFBOARD" and final["autopilot"]["setpoint_timeouts"] == 0
    assert all(math.isfinite(v) for v in final["position_m"] + [final["heading_rad"]])
    job_link = final["links"][f"udpout:127.0.0.1:{job.port}"]
    assert job_link["bad_frames"] == 0 and job_link["rejected"] == 0  # the test's own traffic: all taken
    assert final["input"]["rejected"] == totals["rejected"]



# -- target emulator ---------------------------------------------------------------------------


def test_target_emulator_drops_a_fuzz_flood_and_keeps_its_sensor_period(processes, tmp_path):
    mission_path = _mission(tmp_path)
    mission = load_mission(mission_path)
    sensor, fuzz = Endpoint(), Endpoint()
    stats_path = tmp_path / "target.json"
    epoch = time.time() + EPOCH_LEAD_S  # started before mission time 0: no sample is skipped at start
    child = processes.start("sitl", "target", "--mission", str(mission_path), "--epoch", repr(epoch),
                            "--out", f"udpout:127.0.0.1:{sensor.port}", "--out", f"udpout:127.0.0.1:{fuzz.port}",
                            "--stats-file", str(stats_path), "-v")
    try:
        sensor.wait_for(lambda m: m.get_type() == "FOLLOW_TARGET", START_TIMEOUT_S)
        _, _, fuzz_address = fuzz.wait_for(lambda m: True, START_TIMEOUT_S)
        fuzz.keep = "none"
        home = (mission.home.lat_deg, mission.home.lon_deg)
        templates = (vehicle_templates(1) + autopilot_templates(1, *home, epoch) + odometry_templates([1, 2, 3], epoch)
                     + follow_target_templates(*home))
        corpus = build_corpus(templates, FUZZ_DATAGRAMS, seed=2)
        target = FloodTarget(fuzz_address, corpus)
        report = flood(fuzz.sock, [target], sensor.pump)
        totals = settle(fuzz.sock, target, MARKER, _link(stats_path, f"udpout:127.0.0.1:{fuzz.port}"),
                        lambda: len(corpus) + target.markers, service=sensor.pump)
        _, err = processes.stop(child)
    finally:
        sensor.close()
        fuzz.close()
    assert child.returncode == 0, err
    print(summary_line("target emulator", report, target, totals))
    window = (report.start_unix_s, report.end_unix_s)
    samples = sensor.of_type("FOLLOW_TARGET", 200, window)
    stamps_s = np.array([m.timestamp for _, m in samples]) / 1000.0
    lateness = np.array([t - (epoch + m.timestamp / 1000.0) for t, m in samples])
    print(f"  FOLLOW_TARGET during the flood: {len(samples)} in {report.wall_s:.1f} s, lateness median "
          f"{np.median(lateness) * 1e3:.1f} ms, max {lateness.max() * 1e3:.0f} ms")
    # Every 0.1 s sample, none skipped, each sent on time and true to the trajectory.
    assert np.allclose(np.diff(stamps_s), mission.target.sensor_period_s, atol=1e-9)
    assert len(samples) >= 0.9 * report.wall_s / mission.target.sensor_period_s
    assert np.median(lateness) < 0.015 and lateness.max() < 0.5
    trajectory = TargetTrajectory(mission.target)
    for _, m in samples:
        expected = follow_target_message(trajectory, mission, m.timestamp / 1000.0)
        assert (m.lat, m.lon) == (expected.lat, expected.lon)
    check_accounting(totals, corpus, target.markers)
    assert totals["ignored"] == totals["messages_in"] and totals["used"] == totals["rejected"] == 0
    assert read_stats(stats_path)["samples_skipped"] == 0


# -- relay -------------------------------------------------------------------------------------

RELAY_DELAY_S = 0.1
JOB_PERIOD_S = 0.02
#: The relay's flood is paced at half the others' rate (datagrams per wall second), with half the
#: datagrams (the same 8 s): it forwards every valid frame of the team to each peer.  Its ceiling
#: on one core of this machine is 25 000-35 000 of these datagrams a second (bench/relay_flood.py,
#: docs/reliability.md), five to seven times this rate.
RELAY_FLOOD_RATE_PER_S = 5_000.0
RELAY_FUZZ_DATAGRAMS = 50_000
#: What a correct relay holds through the flood: agent 1's states all delivered while the flood is
#: paced, the delay error's p99 under 5 ms (as the test measures it, and as the relay does).  See
#: the test for the evidence.
RELAY_P99_BOUND_MS = 5.0


def test_relay_forwards_through_a_fuzz_flood_on_time_and_keeps_its_peers(processes, tmp_path):
    mission_path = _mission(tmp_path)
    home = (47.397742, 8.545594)
    stats_path = tmp_path / "relay.json"
    (port,) = free_udp_ports(1)
    relay_address = ("127.0.0.1", port)
    # SCHED_FIFO 10 where permitted, as in a mission (gcs/mission_plan.py; test_relay.py does the same).
    child = processes.start("sitl.relay_cli", "--listen", f"udpin:127.0.0.1:{port}", "--mission", str(mission_path),
                            "--delay-s", str(RELAY_DELAY_S), "--stats-file", str(stats_path), "--rt-priority", "10",
                            "-v")
    a1, a2 = Endpoint(1, AGENT_COMPONENT_ID, keep="none"), Endpoint(2, AGENT_COMPONENT_ID, keep="raw")
    fuzz = Endpoint(keep="none")
    heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                                   0, 0, mavlink2.MAV_STATE_ACTIVE, 3)
    try:
        wait_for_stats(stats_path, child, START_TIMEOUT_S)
        a2.send(heartbeat, relay_address)
        time.sleep(0.05)
        hello = a1.send(heartbeat, relay_address)
        deadline = time.monotonic() + 5.0
        while not any(data == hello for _, data, _ in a2.inbox):  # both are peers now
            assert time.monotonic() < deadline, "the relay does not deliver"
            time.sleep(0.01)
            a2.pump()
        epoch = time.time()
        templates = (vehicle_templates(1) + autopilot_templates(1, *home, epoch) + odometry_templates([1, 2, 3], epoch)
                     + follow_target_templates(*home))
        corpus = build_corpus(templates, RELAY_FUZZ_DATAGRAMS, seed=3)
        target = FloodTarget(relay_address, corpus)
        sent: dict[bytes, float] = {}  # a1's ODOMETRY -> send time (UNIX s)
        due = {"odometry": 0.0, "heartbeat": 0.0}

        def service() -> None:
            now = time.monotonic()
            if now >= due["odometry"]:
                state = PeerState(1, complex(len(sent), 0.0), 0.0, 0.0, 1.0, float(len(sent)))
                data = a1.encoder.pack(encode_odometry(state, epoch, 50.0))
                sent[data] = time.time()
                a1.sendto(data, relay_address)
                due["odometry"] = now + JOB_PERIOD_S
            if now >= due["heartbeat"]:  # agent 2 speaks now and then, as agents do
                a2.send(heartbeat, relay_address)
                due["heartbeat"] = now + 0.5
            a1.pump()
            a2.pump()

        report = flood(fuzz.sock, [target], service, rate_per_s=RELAY_FLOOD_RATE_PER_S)

        def drain() -> None:
            a1.pump()
            a2.pump()

        totals = settle(fuzz.sock, target, MARKER, lambda: (read_stats(stats_path) or {}).get("input"),
                        lambda: len(corpus) + target.markers + a1.sent + a2.sent, service=drain)
        time.sleep(RELAY_DELAY_S + 0.2)
        drain()
        _, err = processes.stop(child)
    finally:
        for endpoint in (a1, a2, fuzz):
            endpoint.close()
    assert child.returncode == 0, err
    stats = read_stats(stats_path)
    print(summary_line("relay", report, target, totals))
    arrivals = {data: stamp for stamp, data, _ in a2.inbox if data in sent}
    paced = {data: t for data, t in sent.items() if report.start_unix_s <= t < report.burst_start_unix_s}
    errors_ms = np.array([(arrivals[data] - t - RELAY_DELAY_S) * 1e3 for data, t in paced.items() if data in arrivals])
    late_burst = [d for d, t in sent.items() if t >= report.burst_start_unix_s and d not in arrivals]
    print(f"  agent 1 -> agent 2 during the paced flood: {len(errors_ms)}/{len(paced)} delivered, delay error median "
          f"{np.median(errors_ms):.2f} ms, p90 {np.percentile(errors_ms, 90):.2f} ms, p99 {np.percentile(errors_ms, 99):.2f} ms, "
          f"max {errors_ms.max():.1f} ms; "
          f"{len(late_burst)} sent in the burst lost in the kernel; relay's own error {stats['delay_error_ms']}")
    # Agent 1's states reached agent 2 while the flood was paced: every one, on time, never early.
    # Measured on this 2-core machine (issue 25), 5 000 fuzz datagrams a second, the relay at
    # SCHED_FIFO 10: idle, 375/375 delivered, p99 0.12 ms and the relay's own 0.15-0.24 ms (6 runs);
    # with two busy loops competing for both cores, p99 0.08-0.11 ms, own 0.10-0.16 ms (3 runs).
    # Without SCHED_FIFO, under the same busy loops, p99 2.5-3.2 ms, own 3.3-4.2 ms: the scheduler's
    # slice, still under the bound.  The relay before its framer (1ba41db), under the same busy
    # loops, without SCHED_FIFO as its test ran it, had its own p99 at 30-142 ms, and a new user's
    # run of it p90 351 ms with 295 of 368 states delivered: a relay that falls behind the flood is
    # tens of ms late or loses states in the kernel, and fails here.
    p99_ms = float(np.percentile(errors_ms, 99))
    assert len(errors_ms) == len(paced) and len(paced) >= 0.5 * report.wall_s / JOB_PERIOD_S
    assert errors_ms.min() >= -1.0
    assert p99_ms < RELAY_P99_BOUND_MS, f"delay error p99 {p99_ms:.2f} ms (relay rt_priority {stats['relay']['rt_priority']})"
    assert stats["delay_error_ms"]["p99"] < RELAY_P99_BOUND_MS and stats["delay_error_ms"]["early"] == 0
    # A flood under the agents' sysids did not take their places.
    sysids = {p["address"]: p["sysids"] for p in stats["peers"]}
    assert sysids[f"127.0.0.1:{a1.port}"] == [1] and sysids[f"127.0.0.1:{a2.port}"] == [2]
    assert stats["totals"]["sysid_conflicts"] > 0
    check_accounting(totals, corpus, target.markers, legit=a1.sent + a2.sent)
    # Every valid frame of the team forwarded; the others' (the corpus's foreign systems, the target,
    # the ground station) counted by sysid and carried to no one (docs/radio.md).
    assert totals["used"] + totals["ignored"] == totals["messages_in"] and totals["rejected"] == 0
    assert totals["ignored"] > 0 and set(totals["ignored_by_reason"]) == {"not_in_team"}
    assert stats["totals"]["foreign_frames"] == totals["ignored"] and set(stats["foreign_by_sysid"]) >= {"77", "255"}
    assert stats["totals"]["datagrams"] == totals["datagrams_in"] and stats["totals"]["send_errors"] == 0


# -- agent -------------------------------------------------------------------------------------

PEER2 = 10.0 + 40.0j  # where the (played) peer 2 says it is


def test_agent_refuses_a_fuzz_flood_on_all_its_ports_and_keeps_flying(processes, tmp_path):
    mission_path = _mission(tmp_path)
    mission = load_mission(mission_path)
    home = (mission.home.lat_deg, mission.home.lon_deg)
    trajectory = TargetTrajectory(mission.target)
    ap_port, sensor_port = free_udp_ports(2)
    relay, fuzz = Endpoint(), Endpoint(keep="none")
    peer2, sensor = Endpoint(2, AGENT_COMPONENT_ID, keep="none"), Endpoint(200, 1, keep="none")
    vehicle_stats, agent_stats = tmp_path / "vehicle.json", tmp_path / "agent.json"
    epoch = time.time() + EPOCH_LEAD_S
    clock = ["--epoch", repr(epoch)]
    agent = processes.start("vehicle_agent", "--sysid", "1", "--mission", str(mission_path),
                            "--autopilot", f"udpin:127.0.0.1:{ap_port}", "--swarm", f"udpout:127.0.0.1:{relay.port}",
                            "--target", f"udpin:127.0.0.1:{sensor_port}", "--stats-file", str(agent_stats), *clock, "-v")
    peer_stamps: list[float] = []
    target_stamps: list[float] = []
    try:
        # The vehicle only once the agent listens (its stats file is written once its links are
        # open), so that every datagram the vehicle counts as sent reaches the agent's socket.
        wait_for_stats(agent_stats, agent, START_TIMEOUT_S)
        vehicle = processes.start("sitl", "vehicle", "--mission", str(mission_path), "--vehicle", "1",
                                  "--out", f"udpout:127.0.0.1:{ap_port}", "--stats-file", str(vehicle_stats), *clock)
        _, _, agent_swarm = relay.wait_for(lambda m: m.get_type() == "ODOMETRY", START_TIMEOUT_S + EPOCH_LEAD_S)
        deadline = time.monotonic() + 5.0
        while (read_stats(vehicle_stats) or {}).get("mode") != "OFFBOARD":
            assert time.monotonic() < deadline, read_stats(vehicle_stats)
            time.sleep(0.05)
        targets = [FloodTarget(("127.0.0.1", ap_port), build_corpus(autopilot_templates(1, *home, epoch), 34_000, 4)),
                   FloodTarget(agent_swarm, build_corpus(odometry_templates([1, 2, 3], epoch), 33_000, 5)),
                   FloodTarget(("127.0.0.1", sensor_port), build_corpus(follow_target_templates(*home), 33_000, 6))]
        due = {"peer": 0.0, "target": 0.0}

        def service() -> None:  # peer 2 and the target sensor speak, the relay listens
            now_s = time.time() - epoch
            if now_s >= due["peer"]:
                stamp = round(now_s, 3)
                peer2.send(encode_odometry(PeerState(2, PEER2, math.pi / 2, 0.0, 1.0, stamp), epoch, 50.0), agent_swarm)
                peer_stamps.append(stamp)
                due["peer"] = now_s + mission.comms.period_s
            if now_s >= due["target"]:
                stamp = math.floor(now_s * 10.0) / 10.0
                sensor.send(follow_target_message(trajectory, mission, stamp), ("127.0.0.1", sensor_port))
                target_stamps.append(stamp)
                due["target"] = now_s + 0.5
            relay.pump()

        before = read_stats(vehicle_stats)
        report = flood(fuzz.sock, targets, service)
        after = read_stats(vehicle_stats)
        _, vehicle_err = processes.stop(vehicle)
        vehicle_final = read_stats(vehicle_stats)
        vehicle_out = vehicle_final["links"][f"udpout:127.0.0.1:{ap_port}"]  # frames packed in datagrams
        legit = [vehicle_out["datagrams_out"], peer2.sent, sensor.sent]
        legit_frames = [vehicle_out["messages_out"], peer2.sent, sensor.sent]
        keys = [f"udpin:127.0.0.1:{ap_port}", f"udpout:127.0.0.1:{relay.port}", f"udpin:127.0.0.1:{sensor_port}"]
        totals = [settle(fuzz.sock, t, MARKER, _link(agent_stats, key),
                         lambda t=t, n=n: len(t.corpus) + t.markers + n, service=relay.pump)
                  for t, key, n in zip(targets, keys, legit)]
        _, err = processes.stop(agent)
    finally:
        for endpoint in (relay, fuzz, peer2, sensor):
            endpoint.close()
    assert agent.returncode == 0 and vehicle.returncode == 0, err + vehicle_err
    final = read_stats(agent_stats)
    for name, t, total in zip(("agent autopilot port", "agent swarm port", "agent target port"), targets, totals):
        print(summary_line(name, report, t, total))

    # The agent kept commanding its autopilot at its 50 Hz control rate, never long enough silent for a loiter.
    rate_hz = (after["autopilot"]["setpoints"] - before["autopilot"]["setpoints"]) / (
        after["mission_time_s"] - before["mission_time_s"])
    window = (report.start_unix_s, report.end_unix_s)
    odometry = [m for _, m in relay.of_type("ODOMETRY", 1, window)]
    stamps = np.array([m.time_usec / 1e6 - epoch for m in odometry])
    steps_m = np.abs(np.diff([complex(m.y, m.x) for m in odometry]))
    print(f"  setpoints to the autopilot during the flood: {rate_hz:.1f} Hz; ODOMETRY broadcasts {len(odometry)}, "
          f"steps {steps_m.min():.3f}-{steps_m.max():.3f} m")
    assert rate_hz > 40.0  # 50 Hz less what a loaded 2-core machine takes (43.9 Hz seen at load 3.5)
    assert vehicle_final["autopilot"]["setpoint_timeouts"] == 0 and vehicle_final["mode"] == "OFFBOARD"
    # ... and broadcast its own state every period, moving at its speed: its own fix kept coming.
    assert np.allclose(np.diff(stamps), mission.comms.period_s, atol=1e-3)
    assert len(odometry) >= 0.9 * report.wall_s / mission.comms.period_s
    assert steps_m == pytest.approx(mission.vehicles.speed_m_s * mission.comms.period_s, rel=0.05)

    # Nothing absurd got in: the neighbour table holds peer 2 as the test played it and vehicle 3
    # as the mission seeded it; the target estimate is a sample the sensor sent; the command is sane.
    neighbours = final["neighbours"]
    assert set(neighbours) == {"2", "3"}
    assert complex(*neighbours["2"]["position_m"]) == pytest.approx(PEER2, abs=1e-4)
    assert any(abs(neighbours["2"]["stamp_s"] - s) < 1e-6 for s in peer_stamps[-3:])  # one of the last ones
    assert neighbours["3"]["position_m"] == [0.0, 3.0] and neighbours["3"]["stamp_s"] == 0.0
    assert any(abs(final["target"]["stamp_s"] - s) < 1e-6 for s in target_stamps[-3:])
    truth = trajectory.state(final["target"]["stamp_s"]).position_m
    assert complex(*final["target"]["position_m"]) == pytest.approx(complex(truth), abs=0.02)
    assert math.isfinite(final["command_rad_s"]) and abs(final["command_rad_s"]) < 10.0
    assert final["bad_commands"] == 0
    for entry in neighbours.values():
        assert all(math.isfinite(v) for v in entry["position_m"] + [entry["heading_rad"], entry["speed_m_s"]])

    # Every datagram on every port is accounted for; only the test's own states were used.
    for t, total, n, frames in zip(targets, totals, legit, legit_frames):
        check_accounting(total, t.corpus, t.markers, legit=n, legit_frames=frames)
    ap, swarm, target = totals
    assert {"out_of_range", "from_the_future", "too_old", "non_finite", "turn_rate"} <= set(ap["rejected_by_reason"])
    assert {"other_system", "no_time", "not_pending"} <= set(ap["ignored_by_reason"])
    assert ap["other_senders"] > 0  # the fuzz never took the autopilot link over
    assert {"non_finite", "out_of_range", "too_fast", "turn_rate", "from_the_future", "too_old", "wrong_frame",
            "unknown_sysid"} <= set(swarm["rejected_by_reason"])
    assert {"other_component", "unused_type"} <= set(swarm["ignored_by_reason"])
    assert {"out_of_range", "from_the_future", "no_position", "non_finite", "too_fast"} <= \
        set(target["rejected_by_reason"])
    assert peer2.sent - swarm["kernel_drops"] <= swarm["used"] <= peer2.sent
    assert sensor.sent - target["kernel_drops"] <= target["used"] <= sensor.sent
