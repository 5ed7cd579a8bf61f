"""``vehicle_agent.target_loss``: the ladder's steps by the time since the last target sample,
alone and not, sticky after the hold unless the mission says otherwise, and the simulator's
vectorised rule equal to the agent's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.mission import TargetLost
from vehicle_agent.target_loss import Step, ladder_step, ladder_steps

LADDER = TargetLost(orbit_after_s=5.0, hold_after_s=15.0, rtl_after_s=25.0)


@pytest.mark.parametrize("lost_s, step", [(-3.0, Step.TRACK), (4.99, Step.TRACK), (5.0, Step.ORBIT),
                                          (14.9, Step.ORBIT), (15.0, Step.HOLD), (25.0, Step.RTL), (1e6, Step.RTL)])
def test_each_step_begins_at_its_time(lost_s, step):
    assert ladder_step(lost_s, LADDER) == step


def test_samples_back_resume_from_the_orbit_but_not_from_the_hold_unless_the_mission_says_so():
    assert ladder_step(0.5, LADDER, previous=Step.ORBIT) == Step.TRACK
    assert ladder_step(0.5, LADDER, previous=Step.HOLD) == Step.HOLD
    assert ladder_step(16.0, LADDER, previous=Step.RTL) == Step.RTL  # (never back down to hold either)
    resume = TargetLost(orbit_after_s=5.0, hold_after_s=15.0, resume_after_hold=True)
    assert ladder_step(0.5, resume, previous=Step.HOLD) == Step.TRACK


def test_alone_it_goes_from_the_orbit_straight_to_the_hold_and_no_ladder_tracks_for_good():
    assert ladder_step(6.0, LADDER, alone=True) == Step.HOLD
    assert ladder_step(4.0, LADDER, alone=True) == Step.TRACK  # (alone but tracking: the law for one)
    assert ladder_step(1e6, None) == Step.TRACK
    only_orbit = TargetLost(orbit_after_s=5.0, hold_after_s=None)
    assert ladder_step(1e6, only_orbit) == Step.ORBIT and ladder_step(1e6, only_orbit, alone=True) == Step.ORBIT


def test_the_vectorised_rule_is_the_agents():
    rng = np.random.default_rng(3)
    lost = rng.uniform(-5.0, 40.0, 2000)
    previous = rng.integers(0, 4, 2000)
    for ladder in (LADDER, TargetLost(resume_after_hold=True), TargetLost(orbit_after_s=3.0, hold_after_s=None)):
        inf = math.inf
        got = ladder_steps(lost, ladder.orbit_after_s or inf, ladder.hold_after_s or inf, ladder.rtl_after_s or inf,
                           ladder.resume_after_hold, previous)
        expected = [ladder_step(float(t), ladder, Step(int(p))) for t, p in zip(lost, previous)]
        assert got.tolist() == [int(e) for e in expected]
