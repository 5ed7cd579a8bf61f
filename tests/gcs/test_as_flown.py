"""The simulator on a real-autopilot mission as flown (``gcs.mission_summary.as_flown``; the
spread that judges it is ``tests/gcs/test_fidelity.py``'s): in-process, on the
shipped copter team (the cost (29) of *Target Tracking Control with Limited Communication and
Steering Dynamics*, J of eq. (30), from ``sitl.simulator``)."""

from __future__ import annotations


import pytest

from gcs.mission_summary import FITTED_TAU_S, as_flown
from sitl.simulator import simulate
from tests.processes import REPO
from vehicle_agent.mission import load_mission, with_overrides

COPTER_TEAM = REPO / "missions" / "autopilots" / "copter-team.yaml"


def _team(duration_s: float = 40.0):
    return with_overrides(load_mission(COPTER_TEAM), {"duration_s": duration_s})


def test_as_flown_simulates_the_flown_starts_with_the_fitted_lag():
    """From the file's starts as if flown so: J_sim is the simulator's on them with the fitted
    lag, and ``mission_overrides`` make that mission from the file (the reference the run's
    fidelity is judged by)."""
    mission = _team()
    positions, headings = mission.initial_states()
    starts = {f"vehicle_{k + 1}": {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h), "time_s": 0.0}
              for k, (p, h) in enumerate(zip(positions, headings))}
    lagged = with_overrides(mission, {"vehicles.steering_tau_s": FITTED_TAU_S["px4-copter"]})
    (expected,) = simulate([lagged], record=False)
    flown = as_flown(mission, {"start_states": starts, "first_sample_s": 0.0, "J": 2.0 * expected.J}, "px4-copter")
    assert flown["J_sim"] == pytest.approx(expected.summary()["J"], rel=1e-12)
    assert flown["J_ratio"] == pytest.approx(2.0, rel=1e-12)
    (again,) = simulate([with_overrides(mission, flown["mission_overrides"])], record=False)
    assert again.J == pytest.approx(expected.J, rel=1e-12)
    assert as_flown(mission, {"start_states": {"vehicle_1": starts["vehicle_1"]}}, "px4-copter") is None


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
