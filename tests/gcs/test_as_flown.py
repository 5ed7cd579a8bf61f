"""The simulator on a real-autopilot mission as flown (``gcs.mission_summary.as_flown``) and the
spread of its J over starts scattered about the flown ones (``start_spread``): in-process, on the
shipped copter team (the cost (29) of *Target Tracking Control with Limited Communication and
Steering Dynamics*, J of eq. (30), from ``sitl.simulator``)."""

from __future__ import annotations

import math

import pytest

from gcs.mission_summary import FITTED_TAU_S, as_flown, start_spread
from sitl.simulator import simulate
from tests.processes import REPO
from vehicle_agent.mission import load_mission, with_overrides

COPTER_TEAM = REPO / "missions" / "autopilots" / "copter-team.yaml"


def _team(duration_s: float = 40.0):
    return with_overrides(load_mission(COPTER_TEAM), {"duration_s": duration_s})


def test_no_scatter_gives_the_missions_own_j():
    mission = _team()
    (own,) = simulate([mission], record=False)
    spread = start_spread(mission, samples=4, position_sigma_m=0.0, heading_sigma_rad=0.0)
    assert spread["J_p5"] == spread["J_median"] == spread["J_p95"] == pytest.approx(own.summary()["J"], rel=1e-12)


def test_the_spread_is_seeded_ordered_and_widens_with_the_scatter():
    mission = _team()
    narrow = start_spread(mission, samples=16, position_sigma_m=0.05, heading_sigma_rad=0.005)
    wide = start_spread(mission, samples=16)
    assert start_spread(mission, samples=16) == wide  # (seeded: the same every time)
    for spread in (narrow, wide):
        assert spread["samples"] == 16 and spread["J_p5"] <= spread["J_median"] <= spread["J_p95"]
    assert wide["J_p95"] - wide["J_p5"] > narrow["J_p95"] - narrow["J_p5"]
    assert (wide["position_sigma_m"], wide["heading_sigma_rad"]) == (0.5, 0.05)


def test_as_flown_judges_the_stacks_j_by_the_spread():
    """From the file's starts as if flown so: J_sim is the simulator's on them with the fitted lag;
    a stack J at the spread's median is within it, one ten times its 95th percentile is not."""
    mission = _team()
    positions, headings = mission.initial_states()
    starts = {f"vehicle_{k + 1}": {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h), "time_s": 0.0}
              for k, (p, h) in enumerate(zip(positions, headings))}
    lagged = with_overrides(mission, {"vehicles.steering_tau_s": FITTED_TAU_S["px4-copter"]})
    (expected,) = simulate([lagged], record=False)
    median = start_spread(lagged)["J_median"]
    inside = as_flown(mission, {"start_states": starts, "first_sample_s": 0.0, "J": median}, "px4-copter")
    assert inside["J_sim"] == pytest.approx(expected.summary()["J"], rel=1e-12)
    assert inside["J_within_start_spread"] is True and math.isfinite(inside["J_sim_start_spread"]["J_p95"])
    outside = as_flown(mission, {"start_states": starts, "first_sample_s": 0.0,
                                 "J": 10.0 * inside["J_sim_start_spread"]["J_p95"]}, "px4-copter")
    assert outside["J_within_start_spread"] is False


def test_as_flown_says_which_dynamics_it_used_and_why_not_the_runs_own():
    """Without a tlog, or with one that cannot be fitted, the airframe's table lag (and why); the
    table's J is reported beside it either way."""
    mission = _team()
    positions, headings = mission.initial_states()
    starts = {f"vehicle_{k + 1}": {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h), "time_s": 0.0}
              for k, (p, h) in enumerate(zip(positions, headings))}
    cost = {"start_states": starts, "first_sample_s": 0.0, "J": 5.0}
    plain = as_flown(mission, cost, "ardupilot-copter")
    assert plain["dynamics_from"] == "fitted step response (FITTED_TAU_S)" and plain["calibration"] is None
    assert plain["J_sim"] == plain["J_sim_table_tau"] and plain["table_steering_tau_s"] == FITTED_TAU_S["ardupilot-copter"]
    missing = as_flown(mission, cost, "ardupilot-copter", tlog=REPO / "no-such-run" / "mission.tlog")
    assert missing["dynamics_from"] == plain["dynamics_from"] and missing["J_sim"] == plain["J_sim"]
    assert "no such file" in missing["calibration_problems"]["run"]
