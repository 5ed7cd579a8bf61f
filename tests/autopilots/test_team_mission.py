"""A team mission on real autopilots (``swarmtrack mission run --autopilot px4-copter``): two PX4
SIH quadcopters, each started at its vehicle's initial state, two agents with the px4-copter
profile, the relay, the target, a tap per autopilot and the logger, every one a real process.
Read back: the summary (J, its completeness, when each agent flew, the start states as flown and
the simulator's J on the mission as flown) and the tlog (the autopilots' modes, the agents'
commands)."""

from __future__ import annotations

import json
import math
import os
import signal

import pytest

from gcs.tlog import mission_time_s, read_tlog
from tests.autopilots.flight import pair_mission
from vehicle_agent.conventions import AGENT_REPORT_COMPID

DURATION_S = 25.0
PX4_OFFBOARD = 6 << 16  # HEARTBEAT custom_mode: PX4 main mode 6 (OFFBOARD) in the second byte
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)  # AUTO (4), sub mode LOITER (3): the team stop's hold


def test_two_px4_copters_fly_a_mission_and_the_summary_says_how_it_compares(px4_dir, mission_runs, tmp_path):
    out = tmp_path / "run"
    runner = mission_runs(pair_mission(tmp_path / "pair.yaml", DURATION_S), out, "--autopilot", "px4-copter", "--json")
    stdout, stderr = runner.reap(timeout_s=240.0)
    assert runner.returncode == 0, (runner.returncode, stderr[-3000:], stdout[-3000:])
    summary = json.loads(stdout)
    assert summary["completed"] and summary["autopilot"] == "px4-copter"
    assert summary["J_complete"] and summary["warnings"] == [], summary["warnings"]
    for k in (1, 2):
        agent = summary["agents"][f"agent{k}"]
        assert agent["phase"] == "flying" and agent["flying_since_s"] < 0.0, agent  # flying before t = 0
        assert agent["pilot_takeovers"] == 0
    flown = summary["as_flown"]
    assert flown["first_sample_s"] == pytest.approx(0.0, abs=0.11)
    starts = {1: (0.0, 0.0, 0.0), 2: (6.0, 0.0, 1.5708)}
    for k, (x, y, heading) in starts.items():
        start = flown["start_states"][f"vehicle_{k}"]
        px, py = start["position_m"]
        # facing the file's heading: the pre-start hold yaws to it (PX4 SIH spawns facing north,
        # and both quads of a team started at 1.56-1.57 rad before it did)
        assert abs(math.remainder(start["heading_rad"] - heading, math.tau)) < 0.15, (k, start)
        # hovering over its take-off point on the hold setpoint (a position setpoint where the hold
        # began): 0.21 and 0.27 m from the file's start here, 0.1-0.9 m in two 3-vehicle missions
        # (a zero-velocity hold without the point drifted 1-4.4 m in the 20-40 s before t = 0, once
        # nearer the other vehicle's start)
        assert math.hypot(px - x, py - y) < 1.5, (k, px, py)
    # the stack's J beside the simulator's on the mission as flown (same starts): the same law,
    # judged by the simulator's distribution from starts moved as much as this run moved them
    # (gcs.fidelity: the start offsets from the file and the track's residual over its first 3 s)
    assert math.isfinite(summary["J"]) and flown["J_ratio"] > 0, flown
    fid = summary["fidelity"]
    assert fid["samples"] == 64 and fid["perturbation"]["start_offset_m"] > 0.0, fid
    assert fid["J_within"] is True, (fid, flown)
    epoch = json.loads((out / "processes.json").read_text())["epoch_unix_s"]
    records = [(mission_time_s(r.timestamp_us, epoch), r.message) for r in read_tlog(out / "mission.tlog")]
    for k in (1, 2):
        modes = [m.custom_mode for t, m in records
                 if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == k and m.get_srcComponent() == 1
                 and 0.0 <= t <= DURATION_S - 1.0]
        assert modes and all(mode == PX4_OFFBOARD for mode in modes), (k, set(modes))
        commands = [m.value for t, m in records if m.get_type() == "NAMED_VALUE_FLOAT" and m.get_srcSystem() == k
                    and m.name.rstrip("\0") == "cmd_rate" and t >= 0.0]
        assert len(commands) > 10 and any(abs(c) > 0.05 for c in commands), (k, commands[:5])  # the law turns
        # The team stop at the mission's end (vehicle_agent.safe_stop): the last HEARTBEAT the tap
        # brought from each PX4 shows AUTO.LOITER, armed: in hold where it was, not left in OFFBOARD.
        last = [m for t, m in records if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == k
                and m.get_srcComponent() == 1][-1]
        assert last.custom_mode == PX4_AUTO_LOITER and last.base_mode & 128, (k, last)  # (128: SAFETY_ARMED)
    team = summary["team_stop"]
    assert team["confirmed"] == 2 and team["actions"] == ["hold"] and team["slowest_wall_s"] <= 5.0, team


def test_a_px4_instance_killed_and_restarted_the_agent_says_so_and_flies_it_again(px4_dir, mission_runs, tmp_path):
    """``kill -9`` of PX4 instance 2 at mission time 8 s, restarted by the runner 9 s later (it
    reboots on the ground at its home, disarmed): agent 2 says "autopilot link lost" and stops its
    setpoints and its broadcasts (3 s after the last HEARTBEAT), agent 1 drops it (5 s of silence)
    and takes it back once it broadcasts again (an outage of 4 s gave agent 1 only 3-4 s of silence:
    correctly not dropped), and agent 2 redoes its start-up (ready, OFFBOARD,
    arm, climb) and flies the law again; J is reported as not the mission's (vehicle 2's truth has
    a gap), exit status 3."""
    duration_s = 45.0
    out = tmp_path / "run"
    runner = mission_runs(pair_mission(tmp_path / "pair.yaml", duration_s), out, "--autopilot", "px4-copter",
                          "--restart-after-s", "9", "--json")
    kill_s = runner.wait_until(8.0, timeout_s=120.0)
    os.kill(runner.pid_of("vehicle2"), signal.SIGKILL)
    stdout, stderr = runner.reap(timeout_s=180.0)
    assert runner.returncode == 3, (runner.returncode, stderr[-3000:])
    summary = json.loads(stdout)
    (death,) = summary["died"]
    assert death["process"] == "vehicle2" and death["restarted_mission_s"] is not None
    agent2 = summary["agents"]["agent2"]
    assert agent2["autopilot_link_losses"] == agent2["autopilot_link_recoveries"] == 1
    assert agent2["setpoints_withheld"] > 0 and agent2["phase"] == "flying"
    assert not summary["J_complete"] and any(w.startswith("vehicle_2: truth missing") for w in summary["warnings"])
    assert summary["cost"]["unsupported_samples"]["vehicle_1"] == 0
    epoch = json.loads((out / "processes.json").read_text())["epoch_unix_s"]
    records = [(mission_time_s(r.timestamp_us, epoch), r.message) for r in read_tlog(out / "mission.tlog")]
    said = [(t, m.text) for t, m in records if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 2
            and m.get_srcComponent() == AGENT_REPORT_COMPID]  # (what agent 2 says to the ground station)
    assert any("autopilot link lost" in text and t > kill_s for t, text in said), said
    restarted = death["restarted_mission_s"]
    back = [m for t, m in records if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
            and m.get_srcComponent() == 1 and t > restarted]
    assert back and not back[0].base_mode & 128, "the restarted PX4 boots disarmed"
    flying_again = [t for t, m in records if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
                    and m.get_srcComponent() == 1 and t > restarted and m.base_mode & 128
                    and m.custom_mode == PX4_OFFBOARD]
    assert flying_again and flying_again[0] < duration_s - 5.0, "armed in OFFBOARD again well before the end"
    events = summary["agents"]["agent1"]["peer_events"]
    assert [e["event"] for e in events if e["peer"] == 2] == ["dropped", "rejoined"], events
