"""The target emulator as a real process: FOLLOW_TARGET at the sensor period, on the mission
clock, matching the closed-form trajectory; GLOBAL_POSITION_INT under its own sysid."""

from __future__ import annotations

import time

import numpy as np
import pytest

from sitl.target import TargetTrajectory
from tests.sitl.conftest import Client
from vehicle_agent import frames
from vehicle_agent.mission import load_mission

MISSION = "missions/paper/beacon-both.yaml"


def test_follow_target_samples_match_the_trajectory(processes):
    mission = load_mission(MISSION)
    trajectory = TargetTrajectory(mission.target)
    client = Client()
    try:
        epoch = time.time() - 100.0  # mission time ~100 s at speedup 1 ... then 4x faster
        processes.start("sitl", "target", "--mission", MISSION, "--out", f"udpout:127.0.0.1:{client.port}",
                        "--epoch", repr(epoch + 75.0), "--speedup", "4")
        hb = client.recv("HEARTBEAT", timeout_s=15.0)
        assert hb.get_srcSystem() == 200
        samples = client.collect("FOLLOW_TARGET", 3.0)
        assert len(samples) >= 8
        stamps_s = np.array([m.timestamp for m in samples]) / 1000.0
        assert np.allclose(np.diff(stamps_s), mission.target.sensor_period_s, atol=1e-9)  # every sample, in order
        assert np.allclose(stamps_s, np.round(stamps_s))  # at t = 0, 1, 2, ... s
        assert all(m.est_capabilities == 0b011 for m in samples)
        home = (mission.home.lat_deg, mission.home.lon_deg)
        for m in samples:
            truth = trajectory.state(m.timestamp / 1000.0)
            position = complex(frames.global_to_local(m.lat / 1e7, m.lon / 1e7, *home))
            assert position == pytest.approx(complex(truth.position_m), abs=0.02)  # 1e-7 deg quantisation
            velocity = complex(frames.ned_to_mission([m.vel[0], m.vel[1]]))
            assert velocity == pytest.approx(complex(truth.velocity_m_s), abs=1e-6)
        positions = client.collect("GLOBAL_POSITION_INT", 1.0)
        assert positions and all(p.get_srcSystem() == 200 for p in positions)
    finally:
        client.close()


def test_nothing_is_sensed_before_mission_time_zero(processes):
    client = Client()
    try:
        processes.start("sitl", "target", "--mission", MISSION, "--out", f"udpout:127.0.0.1:{client.port}",
                        "--epoch", repr(time.time() + 2.0))
        client.recv("HEARTBEAT", timeout_s=15.0)
        early = client.collect("FOLLOW_TARGET", 0.8)
        assert early == []
        first = client.recv("FOLLOW_TARGET", timeout_s=5.0)
        assert first.timestamp == 0  # the t = 0 sample comes first
    finally:
        client.close()
