"""The simulator flies sensor outages and the target-loss ladder as the stack does
(``missions/safety/target-outage.yaml``: quiet from 20 to 50 s; orbit 5 s, hold 15 s and RTL 25 s
after the last sample, at 19 s), and our SITL's AUTO_LOITER and AUTO_RTL for the hold and RTL."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sitl import simulator_kernel
from sitl.simulator import simulate
from vehicle_agent.mission import Outage, load_mission

OUTAGE = Path(__file__).resolve().parents[2] / "missions" / "safety" / "target-outage.yaml"


def test_the_ladder_climbs_at_its_times_and_ends_circling_home():
    mission = load_mission(OUTAGE)
    (result,) = simulate([mission], engine="numpy")
    assert result.extra["target_lost"] == [{"mission_s": 24.0, "step": "orbit"}, {"mission_s": 34.0, "step": "hold"},
                                           {"mission_s": 44.0, "step": "rtl"}]
    distance = np.abs(result.position_m)  # (time, vehicle), from home
    late = result.time_s >= 70.0  # 26 s into the RTL: on the circle about home (NAV_LOITER_RAD 5 m)
    assert np.allclose(distance[late], 5.0, atol=0.2), distance[late].min(axis=0)
    # the hold: a clockwise circle of radius 5 m from where it was (constant turn rate -V / R)
    hold = (result.time_s > 36.0) & (result.time_s < 44.0)
    assert np.allclose(result.turn_rate_rad_s[hold], -0.2, atol=0.05)


def test_a_short_outage_orbits_then_tracks_again_and_no_outage_flies_as_before():
    mission = load_mission(OUTAGE)
    short = dataclasses.replace(mission, target=dataclasses.replace(mission.target,
                                                                    sensor_outages=(Outage(20.0, 30.0),)))
    none = dataclasses.replace(mission, target=dataclasses.replace(mission.target, sensor_outages=()))
    quiet, plain = simulate([short, none], engine="numpy", record=False)
    assert quiet.extra["target_lost"] == [{"mission_s": 24.0, "step": "orbit"}, {"mission_s": 30.0, "step": "track"}]
    assert "target_lost" not in plain.extra
    (compiled,) = simulate([none], engine="auto", record=False)
    assert compiled.J == pytest.approx(plain.J, rel=1e-12)  # (no outage: the ladder never steps in)


def test_the_compiled_engine_refuses_outages():
    if simulator_kernel.engine_problem() is not None:
        pytest.skip(simulator_kernel.engine_problem())
    with pytest.raises(RuntimeError, match=r"^sensor outages \(target.sensor_outages\) run on the numpy engine only"):
        simulate([load_mission(OUTAGE)], engine="numba", record=False)


def test_a_batch_with_and_without_a_ladder_flies_each_as_alone_and_warns_of_nothing():
    """A mission without the ladder (``target_lost: null``) in a group with one: its threshold is
    inf, which must not leak into any arithmetic (the predict estimator's orbit point)."""
    import warnings

    mission = load_mission(OUTAGE)
    predict = dataclasses.replace(mission, control=dataclasses.replace(mission.control, estimator="predict"))
    no_ladder = dataclasses.replace(predict, safety=dataclasses.replace(predict.safety, target_lost=None))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        both = simulate([predict, no_ladder], engine="numpy", record=False)
    alone = [simulate([m], engine="numpy", record=False)[0] for m in (predict, no_ladder)]
    assert [r.J for r in both] == [r.J for r in alone]
    assert both[0].extra["target_lost"][0] == {"mission_s": 24.0, "step": "orbit"} and "target_lost" not in both[1].extra
