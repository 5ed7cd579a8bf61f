"""``swarmtrack sitl fleet``: many SITL vehicles in one process, each the same aircraft on the wire
as a ``sitl vehicle`` of its own (its links, sysid, sessions and stats file)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from tests.processes import REPO, TEAM_MISSION
from tests.sitl.conftest import Client, mavlink
from vehicle_agent import frames
from vehicle_agent.mission import load_mission


@pytest.fixture
def team_file(tmp_path):
    path = tmp_path / "team.yaml"
    path.write_text(TEAM_MISSION.format(duration=60.0, comms="{period_s: 1.0, delay_s: 0.5}"), encoding="utf-8")
    return path


def test_each_vehicle_of_a_fleet_is_its_own_aircraft_on_its_own_link(processes, team_file, tmp_path):
    """Vehicles 1-3 of a mission in one process: each link hears one sysid, at that vehicle's
    start; a command to vehicle 2 on its link is answered by vehicle 2 only, and arms it alone;
    on SIGTERM every vehicle writes its own stats file."""
    clients = [Client() for _ in range(3)]
    try:
        stats_dir = tmp_path / "stats"
        stats_dir.mkdir()
        child = processes.start("sitl", "fleet", "--mission", str(team_file), "--vehicles", "1-3",
                                "--agent-ports", ",".join(str(c.port) for c in clients),
                                "--out", "udpout:127.0.0.1:9", "--stats-dir", str(stats_dir))
        mission = load_mission(team_file)
        starts, _ = mission.initial_states()
        for k, client in enumerate(clients, start=1):
            position = client.recv("GLOBAL_POSITION_INT", timeout_s=15.0)
            heard = {m.get_srcSystem() for m in client.collect(["HEARTBEAT", "ATTITUDE"], 0.5)} | {position.get_srcSystem()}
            assert heard == {k}
            local = frames.global_to_local(position.lat / 1e7, position.lon / 1e7, mission.home.lat_deg,
                                           mission.home.lon_deg)
            assert abs(local - starts[k - 1]) < 0.5, k  # at its own start (it flies at 1 m/s: a few reads in)
            assert position.relative_alt == pytest.approx((40.0 + 5.0 * k) * 1000, abs=1)
        ack = clients[1].command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, sysid=2)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_srcSystem() == 2
        clients[1].recv("HEARTBEAT", condition=lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        for other in (clients[0], clients[2]):
            beats = other.collect("HEARTBEAT", 1.5)
            assert beats and not any(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in beats)
            assert other.collect("COMMAND_ACK", 0.1) == []
        processes.stop(child)
        assert child.returncode == 0
        for k in (1, 2, 3):
            stats = json.loads((stats_dir / f"vehicle{k}.json").read_text())
            assert stats["sysid"] == k and stats["armed"] == (k == 2)
            assert math.isfinite(stats["position_m"][0])
    finally:
        for client in clients:
            client.close()


@pytest.mark.parametrize("flags, message", [
    (["--vehicles", "2-5"], "--vehicles: must be within 1-3"),
    (["--vehicles", "1-3", "--agent-ports", "15000,15001"], "--agent-ports: one port per vehicle: 3 vehicles, 2 ports"),
    (["--vehicles", "three"], "expected K-L or K"),
])
def test_fleet_flags_are_checked_in_one_line(team_file, flags, message):
    done = subprocess.run([sys.executable, "-m", "sitl", "fleet", "--mission", str(team_file), *flags], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert message in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_a_mission_flown_by_a_fleet_agrees_with_the_simulator(tmp_path, team_file, mission_runs):
    """``mission run --sitl fleet``: the same stack but one SITL process; J within 2 % of the
    simulator's on a mission insensitive to perturbations, as for separate processes."""
    from sitl.simulator import simulate

    out = tmp_path / "run"
    runner = mission_runs(team_file, out, "--speedup", "4", "--sitl", "fleet", "--json")
    names = set(runner.children()["children"])
    assert "fleet" in names and not any(name.startswith("vehicle") for name in names)
    stdout, stderr = runner.reap()
    assert runner.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["J_complete"] and not summary["died"]
    sim = simulate([load_mission(team_file)], record=False)[0].J
    assert summary["J"] == pytest.approx(sim, rel=0.02)
    for k in (1, 2, 3):  # each vehicle's own stats, where a separate process keeps them
        assert json.loads((out / "processes" / f"vehicle{k}.json").read_text())["sysid"] == k


def test_a_fleet_is_only_for_our_kinematic_sitl(tmp_path, team_file):
    done = subprocess.run([sys.executable, "-m", "gcs", "mission", "run", str(team_file), "--out", str(tmp_path / "r"),
                           "--sitl", "fleet", "--restart-after-s", "5"], cwd=REPO, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and "--restart-after-s" in done.stderr and "not with --sitl fleet" in done.stderr
