"""``swarmtrack mission run`` end to end: every process real, on loopback; the runner itself a
child of the test, so Ctrl-C and dead children are tested as a user meets them."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pymavlink import mavutil

from gcs.recording_reader import read_recording
from gcs.tlog import read_tlog
from sitl.simulator import simulate
from tests.processes import REPO, alive, write_team_mission
from vehicle_agent.mission import load_mission

@pytest.fixture
def mission_file(tmp_path):
    def write(duration_s: float) -> Path:
        return write_team_mission(tmp_path / "mission.yaml", duration_s)

    return write


def test_a_mission_runs_logs_everything_and_agrees_with_the_simulator(mission_file, mission_runs, tmp_path):
    """Beacon law, 0.5 s delay and tau = 1 s (a configuration insensitive to perturbations):
    the multi-process J agrees with the in-process simulator's.  Over 40 s the simulator's own J
    moves by under 0.3 % for centimetre perturbations of the starts, so 2 % is the stack's error
    (ties, actuation, quantisation: docs/fidelity.md), not the loop's sensitivity."""
    path = mission_file(40.0)
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "2", "--json")
    stdout, stderr = runner.reap()
    assert runner.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["completed"] and not summary["died"]
    for name in ("mission.rrd", "mission.tlog", "summary.json", "mission.yaml"):
        assert (out / name).stat().st_size > 0, name
    assert load_mission(out / "mission.yaml") == load_mission(path)
    assert not any(alive(p["pid"]) for p in summary["processes"].values())  # no orphan

    (expected,) = simulate([load_mission(path)], record=False)
    print(f"J stack {summary['J']:.4f}, simulator {expected.J:.4f}: ratio {summary['J'] / expected.J:.4f}")
    assert summary["J"] == pytest.approx(expected.J, rel=0.02)
    # Every run is judged by a distribution too (gcs.fidelity): the simulator from the file's
    # starts moved as much as the stack moved its vehicles in its first 3 s, measured from the
    # logger's track (2.1 mm and 2.2 mrad on the 150 s default mission: ties at ticks, the wire's
    # grids), so neither nothing nor more than a few centimetres.
    fid = summary["fidelity"]
    moved = fid["perturbation"]
    assert fid["samples"] == 64 and fid["J_sim_p5"] <= fid["J_sim_median"] <= fid["J_sim_p95"], fid
    assert moved["start_offset_m"] == 0.0 and moved["early_samples"] == 3 * 30, moved
    assert 1e-5 < moved["position_sigma_m"] < 0.05 and 1e-5 < moved["heading_sigma_rad"] < 0.02, moved
    assert fid["J_stack"] == summary["J"] and fid["J_within"] == (fid["J_sim_p5"] <= summary["J"] <= fid["J_sim_p95"])

    relay = summary["relay"]["totals"]
    broadcasts = 3 * 41  # t = 0..40 s
    assert relay["received"] >= broadcasts - 3
    assert relay["delivered"] >= 2 * (broadcasts - 3) - 6  # the last ones are still in flight at the end
    # Every child but the logger reports what it received and dropped; a clean run drops nothing.
    for name, entry in summary["processes"].items():
        if name == "logger":
            continue
        received = entry["input"]
        assert received is not None and (received["datagrams_in"] > 0) == (name != "target"), name  # nobody talks to the target
        assert received["bad_frames"] == received["rejected"] == received["kernel_drops"] == 0, (name, received)
        if name != "relay":
            assert received["messages_in"] == received["used"] + received["ignored"], name

    frames = list(read_tlog(out / "mission.tlog"))
    kinds = {(f.message.get_srcSystem(), f.message.get_type()) for f in frames}
    for k in (1, 2, 3):
        assert (k, "ODOMETRY") in kinds and (k, "GLOBAL_POSITION_INT") in kinds
    assert (200, "FOLLOW_TARGET") in kinds
    recording = read_recording(out / "mission.rrd")
    assert any(path.startswith("/map/vehicles/1") for path in recording)
    final_J = recording["/cost/J"]
    assert final_J.times_s[-1] > 35.0  # the running cost reaches the end of the mission
    # Separation (gcs.separation), from the vehicles' own GLOBAL_POSITION_INT: our SITL's vehicles fly
    # 5 m apart in altitude (45, 50, 55 m), so no pair comes closer than 5 m, whatever the plane does.
    separation = summary["separation"]
    assert set(separation["pairs"]) == {"1-2", "1-3", "2-3"} and separation["samples"] == summary["cost"]["samples"]
    assert 5.0 - 1e-3 <= separation["closest"]["distance_m"] < 15.0 and separation["passes_below_min"] == 0, separation
    assert recording["/separation/closest"].times_s[-1] > 35.0

    # Read the way the ecosystem reads it, pymavlink's own parser and loss counter (what MAVProxy
    # shows): every sender numbers its frames without a gap.  Before, every frame had sequence
    # number 0 and the counter said 99 % of the mission was lost.  (Through pymavlink's streaming
    # tlog reader: its mmap reader, which mavlink_connection hands out for a .tlog, first reads one
    # message of each type out of order to index the file, and counts those as gaps too.)
    log = mavutil.mavlogfile(str(out / "mission.tlog"))
    senders: dict[tuple[int, int], int] = {}
    while (message := log.recv_match()) is not None:
        if message.get_msgId() >= 0:  # (pymavlink counts loss on known messages only)
            key = (message.get_srcSystem(), message.get_srcComponent())
            senders[key] = senders.get(key, 0) + 1
    assert {(k, c) for k in (1, 2, 3) for c in (1, 191, 192)} | {(200, 1)} <= set(senders), senders
    assert log.mav_count == sum(senders.values()) and min(senders.values()) > 40, senders  # (a second's worth each)
    assert log.mav_loss == 0, (log.mav_loss, log.mav_count)


def test_ctrl_c_stops_every_process_and_keeps_a_readable_log(mission_file, mission_runs, tmp_path):
    path = mission_file(300.0)
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "2")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not ((out / "mission.tlog").exists()
                                               and (out / "mission.tlog").stat().st_size > 20_000):
        time.sleep(0.5)
    stopped_mission_s = runner.mission_time_s()
    epoch_unix_s = runner.children()["epoch_unix_s"]
    runner.process.send_signal(signal.SIGINT)
    stdout, stderr = runner.reap()
    assert runner.returncode == 130, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["completed"]
    assert not any(alive(p["pid"]) for p in summary["processes"].values())
    assert len(list(read_tlog(out / "mission.tlog"))) > 100
    read_recording(out / "mission.rrd")  # readable after the interrupted mission
    # The team stop (vehicle_agent.safe_stop): every vehicle left in hold, armed, as its own
    # HEARTBEATs in the logger's tlog say (an observer that is not the agents).
    last = _last_heartbeats(out / "mission.tlog")
    assert {k: (m.custom_mode, armed) for k, (t, m, armed) in last.items()} == {k: (HOLD, True) for k in (1, 2, 3)}, last
    assert all(t - epoch_unix_s > stopped_mission_s for t, _, _ in last.values())  # (tlog stamps: mission time)
    team = summary["team_stop"]
    assert team["confirmed"] == 3 and team["actions"] == ["hold"] and team["slowest_wall_s"] <= 5.0, team
    assert "team stop (hold: AUTO_LOITER): 3 of 3 confirmed by their HEARTBEAT" in stdout


#: PX4's AUTO.LOITER and AUTO.RTL as HEARTBEAT shows them (main << 16 | sub << 24): what our SITL speaks.
HOLD, RTL = (4 << 16) | (3 << 24), (4 << 16) | (5 << 24)


def _last_heartbeats(tlog: Path) -> dict[int, tuple[float, object, bool]]:
    """Each vehicle's (sysid 1..199, compid 1) last HEARTBEAT in ``tlog``: (its tlog stamp, UNIX s
    of the mission clock; the message; armed)."""
    last = {}
    for frame in read_tlog(tlog):
        m = frame.message
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and m.get_srcSystem() < 200:
            last[m.get_srcSystem()] = (frame.timestamp_s, m, bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
    return last


def test_mission_stop_from_another_terminal_stops_the_team_first(mission_file, mission_runs, tmp_path):
    """``swarmtrack mission stop RUN_DIR`` on a run started elsewhere (``--on-stop rtl``): the runner
    stops as on Ctrl-C, every vehicle confirms AUTO_RTL, and the command prints the team stop."""
    path = mission_file(300.0)
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "2", "--on-stop", "rtl")
    runner.wait_for_log("agent3", "flying")
    runner.wait_until(2.0)
    stop = subprocess.run([sys.executable, "-m", "gcs", "mission", "stop", str(out)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert stop.returncode == 0, stop.stderr
    assert "team stop (rtl: AUTO_RTL): 3 of 3 confirmed by their HEARTBEAT" in stop.stdout, stop.stdout
    runner.reap()
    assert runner.returncode == 130
    last = _last_heartbeats(out / "mission.tlog")
    assert {k: m.custom_mode for k, (t, m, armed) in last.items()} == {1: RTL, 2: RTL, 3: RTL}
    refused = subprocess.run([sys.executable, "-m", "gcs", "mission", "stop", str(tmp_path)], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert "no processes.json here" in refused.stderr


def test_a_dead_child_is_reported_and_everything_stops(mission_file, mission_runs, tmp_path):
    path = mission_file(300.0)
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "2")
    runner.wait_for_log("agent2", "flying")
    os.kill(runner.pid_of("agent2"), signal.SIGKILL)
    _, stderr = runner.reap()
    assert runner.returncode == 1
    assert "agent2 died" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [d["process"] for d in summary["died"]] == ["agent2"] and summary["down_at_end"] == ["agent2"]
    assert not any(alive(p["pid"]) for p in summary["processes"].values())
    team = summary["team_stop"]  # (the dead agent's vehicle: no agent left to stop it)
    assert (team["confirmed"], team["no_report"]) == (2, 1), team


def test_an_on_stop_mode_the_autopilot_lacks_is_one_line_and_nothing_starts(mission_file, mission_runs, tmp_path):
    """A fixed wing cannot land in place: ``--on-stop land`` with ArduPlane is refused before anything
    starts (no SITL build needed to be told)."""
    runner = mission_runs(mission_file(10.0), tmp_path / "run", "--autopilot", "ardupilot-plane", "--on-stop", "land")
    _, stderr = runner.reap(30)
    assert runner.returncode == 2 and len(stderr.strip().splitlines()) == 1, stderr
    assert "--on-stop: ardupilot-plane has no land mode; choose one of hold, rtl, none" in stderr
    assert not (tmp_path / "run").exists()


def test_a_bad_mission_file_is_one_line_and_nothing_starts(mission_runs, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: {law: klein}\nvehicles: {initial: {random: {count: 5}}}\n")
    runner = mission_runs(bad, tmp_path / "run")
    _, stderr = runner.reap(30)
    assert runner.returncode == 2
    assert len(stderr.strip().splitlines()) == 1 and "klein" in stderr
    assert not (tmp_path / "run").exists()


def test_a_signed_mission_flies_verifies_every_peer_frame_and_never_writes_the_key(mission_file, tmp_path, processes):
    """``--signing-key``: the agents sign the swarm link, take every peer frame (none refused),
    the tlog holds the frames as signed on the wire, and no file of the run holds the key."""
    from vehicle_agent.links import FrameDecoder, LinkStats
    from vehicle_agent.signing import load_signing_key, write_new_key

    key = write_new_key(tmp_path / "team.key")
    out = tmp_path / "run"
    runner = processes.start("gcs", "mission", "run", str(mission_file(10.0)), "--out", str(out), "-q",
                             "--speedup", "4", "--signing-key", str(tmp_path / "team.key"))
    stdout, stderr = runner.communicate(timeout=120)
    assert runner.returncode == 0, stderr
    assert f"signing: key id {key.key_id}" in stdout and "agents refused unsigned 0, bad_signature 0, replay 0" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["signing"] == {"key_file": key.path, "key_id": key.key_id}
    assert load_mission(out / "mission.yaml").comms.signing_key_file == key.path
    for k in (1, 2, 3):
        received = summary["processes"][f"agent{k}"]["input"]
        assert received["rejected"] == 0 and received["used"] > 0, received
    frames = [f.frame for f in read_tlog(out / "mission.tlog")
              if f.message.get_type() == "ODOMETRY" and f.message.get_srcComponent() == 191]
    assert len(frames) >= 3 * 10
    stats = LinkStats()
    decoder = FrameDecoder(signing=load_signing_key(key.path))
    assert sum(len(decoder.decode_datagram(frame, stats)) for frame in frames) == len(frames), stats.rejected_by_reason
    files = [path for path in out.rglob("*") if path.is_file()]
    assert len(files) >= 10
    for path in files:
        data = path.read_bytes()
        assert key.secret not in data and key.secret.hex().encode() not in data.lower(), path


def test_a_recording_that_failed_on_messages_is_not_the_missions_j():
    # The logger keeps logging to the tlog when the recording fails on a message, and counts it
    # (cost.json's recording_errors); the summary must then not call J the mission's, and say why.
    from gcs.mission_summary import data_warnings, j_complete

    clean = {"complete": True, "samples": 300, "gaps": [], "kernel_drops": 0, "recording_errors": 0}
    assert j_complete(clean) and data_warnings(clean) == []
    failed = {**clean, "recording_errors": 3}
    assert not j_complete(failed)
    (warning,) = data_warnings(failed)
    assert "failed on 3 messages" in warning and "replay" in warning
    assert not j_complete({**clean, "complete": False}) and not j_complete({})


def test_the_ports_of_a_team_of_100_and_beyond_are_planned_below_the_ephemeral_range():
    # A mission of N vehicles plans 2 N + 2 listening ports; every udpout link binds an ephemeral
    # one as the children start, so a planned port inside the ephemeral range can be taken before
    # its listener binds it.  Past 127 ports the planner used to let the kernel pick them there,
    # and a team of 100 stopped at start-up: "agent6 died (exit 2) ... Address already in use".
    import random

    from gcs.ports import PLANNED_PORT_MIN, ephemeral_port_min, free_udp_ports

    top = ephemeral_port_min()
    if top is None:
        pytest.skip("no ephemeral port range to plan below (not Linux)")
    for vehicles in (3, 100, 199):
        ports = free_udp_ports(2 + 2 * vehicles, random.Random(vehicles))
        assert len(set(ports)) == len(ports) == 2 + 2 * vehicles
        assert all(PLANNED_PORT_MIN <= port < top for port in ports), (vehicles, min(ports), max(ports))
    # With ports in use among the draws, it still finds free ones (300 held, 300 asked: under a 1 024-file limit).
    held = []
    try:
        for port in range(PLANNED_PORT_MIN, min(top, PLANNED_PORT_MIN + 300)):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind(("127.0.0.1", port))
                held.append(sock)
            except OSError:
                sock.close()
        ports = free_udp_ports(300, random.Random(1))
        assert len(set(ports)) == 300 and all(PLANNED_PORT_MIN + 300 <= port < top for port in ports)
    finally:
        for sock in held:
            sock.close()


def test_a_fenced_team_stays_inside_and_the_stack_agrees_with_the_simulator(mission_runs, tmp_path):
    """``missions/safety/fence-flee.yaml`` cut to 80 s: the target drives off at 0.5 m/s; every
    agent's soft fence (``vehicle_agent.fence``) turns it back 10 m inside the 40 m circle, as the
    simulator does.  Read from the vehicles' own telemetry (the recording's ``separation``), not the
    agents': no vehicle beyond 40 m.  J against the simulator's: its own spread for starts moved by
    1 cm is 0.4 % here (32 draws), so 2 % is the stack's error."""
    import yaml

    data = yaml.safe_load((REPO / "missions" / "safety" / "fence-flee.yaml").read_text())
    data["duration_s"] = 80.0
    path = tmp_path / "fence.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "4", "--json")
    stdout, stderr = runner.reap()
    assert runner.returncode == 0, stderr
    summary = json.loads(stdout)
    farthest = summary["separation"]["farthest_from_home_m"]
    turns = {name: agent["fence_turns"] for name, agent in summary["agents"].items()}
    (expected,) = simulate([load_mission(path)], record=False, engine="numpy")
    print(f"farthest from home {farthest} m, fence turns {turns} (sim {expected.extra['fence']['turns']}); "
          f"J stack {summary['J']:.4f}, sim {expected.J:.4f}")
    assert all(30.0 < d < 40.0 for d in farthest.values()), farthest
    assert all(n >= 1 for n in turns.values()), turns
    assert summary["J"] == pytest.approx(expected.J, rel=0.02)
    texts = [f.message.text for f in read_tlog(out / "mission.tlog") if f.message.get_type() == "STATUSTEXT"]
    assert any(text.startswith("fence: turning back at") for text in texts)  # (the recording's events)


def test_a_target_outage_climbs_the_ladder_as_the_simulator_does(mission_runs, tmp_path):
    """``missions/safety/target-outage.yaml``: the sensor is quiet from 20 to 50 s.  Every agent
    orbits 5 s after the last sample (19 s), hands its vehicle to AUTO_LOITER at 15 s and sends it
    home (AUTO_RTL) at 25 s, at the simulator's instants; the vehicles' own HEARTBEATs in the
    logger's tlog show the modes, the STATUSTEXTs say each step, and J is the simulator's."""
    path = REPO / "missions" / "safety" / "target-outage.yaml"
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "4", "--json")
    stdout, stderr = runner.reap()
    assert runner.returncode == 0, stderr
    summary = json.loads(stdout)
    (expected,) = simulate([load_mission(path)], record=False, engine="numpy")
    simulated = [(e["step"], e["mission_s"]) for e in expected.extra["target_lost"]]
    assert simulated == [("orbit", 24.0), ("hold", 34.0), ("rtl", 44.0)]
    for name, agent in summary["agents"].items():
        flown = [(e["step"], e["mission_s"]) for e in agent["target_lost"]["events"]]
        assert [s for s, _ in flown] == [s for s, _ in simulated], (name, flown)
        assert all(abs(t - t_sim) <= 0.05 for (_, t), (_, t_sim) in zip(flown, simulated)), (name, flown)
        assert agent["target_lost"]["mode"]["confirmed"] and agent["phase"] == "returning: target lost"
    print(f"J stack {summary['J']:.4f}, sim {expected.J:.4f}")
    assert summary["J"] == pytest.approx(expected.J, rel=0.02)
    target = json.loads((out / "processes" / "target.json").read_text())
    assert target["samples_withheld_by_outages"] == 30  # the samples of 20 .. 49 s
    epoch = runner.children()["epoch_unix_s"]
    records = [(r.timestamp_us / 1e6 - epoch, r.message) for r in read_tlog(out / "mission.tlog")]
    for k in (1, 2, 3):
        modes = [(t, m.custom_mode) for t, m in records if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == k
                 and m.get_srcComponent() == 1 and 0.0 <= t <= 80.0]
        assert {mode for t, mode in modes if 36.0 <= t <= 43.0} == {HOLD}, (k, modes)
        assert {mode for t, mode in modes if 46.0 <= t <= 80.0} == {RTL}, (k, modes)
        texts = [m.text for t, m in records if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == k]
        assert any(text.startswith("target lost 5 s: orbiting") for text in texts), texts
        assert any(text.startswith("target lost 25 s: AUTO_RTL") for text in texts), texts
