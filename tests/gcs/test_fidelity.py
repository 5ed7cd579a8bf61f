"""A run judged by a distribution (``gcs.fidelity``): the perturbation it measures from a run's
early track, the simulator's J from starts moved by it, and the verdict; in-process, with the
"stack" played by the simulator itself so that what it did to its starts is known exactly.  The
cost is eq. (29) of *Target Tracking Control with Limited Communication and Steering Dynamics*,
J of eq. (30), as ``sitl.simulator`` computes it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.cost_sampler import EARLY_TRACK_S
from gcs.fidelity import fidelity, measured_perturbation, moved_starts, start_spread
from sitl.simulator import simulate
from tests.processes import REPO
from vehicle_agent.mission import load_mission, with_overrides

DEFAULT = REPO / "missions" / "default.yaml"


def _mission(duration_s: float = 40.0):
    return with_overrides(load_mission(DEFAULT), {"duration_s": duration_s})


def _cost_of(run, sample_period_s: float = 0.1) -> dict:
    """What the logger's cost.json would say of a flown run: its J, its first sample at t = 0,
    its start states and its early track at 10 Hz (position, course)."""
    times = np.arange(0.0, EARLY_TRACK_S + 1e-9, sample_period_s)
    track, starts = {}, {}
    for k in range(run.position_m.shape[1]):
        xs = np.interp(times, run.time_s, run.position_m[:, k].real)
        ys = np.interp(times, run.time_s, run.position_m[:, k].imag)
        headings = np.interp(times, run.time_s, np.unwrap(run.heading_rad[:, k]))
        track[f"vehicle_{k + 1}"] = [[float(t), float(x), float(y), float(h)] for t, x, y, h in zip(times, xs, ys, headings)]
        starts[f"vehicle_{k + 1}"] = {"time_s": 0.0, "position_m": [float(xs[0]), float(ys[0])],
                                      "heading_rad": float(headings[0])}
    return {"J": float(run.J), "first_sample_s": 0.0, "start_states": starts, "early_track": track}


def test_a_run_that_is_the_simulator_measures_no_perturbation_and_lies_at_its_own_j():
    mission = _mission()
    (run,) = simulate([mission], record=True, record_period_s=mission.dt_s)
    result = fidelity(mission, _cost_of(run), samples=8)
    moved = result["perturbation"]
    assert moved["early_samples"] == 3 * 30  # 3 vehicles x the 30 samples of (0, 3] s at 10 Hz
    assert moved["position_sigma_m"] < 1e-6 and moved["heading_sigma_rad"] < 1e-6, moved
    assert result["J_sim_p5"] == pytest.approx(run.J, rel=1e-6) and result["J_sim_p95"] == pytest.approx(run.J, rel=1e-6)
    assert result["J_sim_flown_starts"] == pytest.approx(run.J, rel=1e-12) and result["J_within"] is True


def test_starts_moved_by_a_known_offset_are_measured_as_such():
    """The file's starts moved by 3 cm east (each vehicle) and 5 mrad: the early residual is the
    offset itself (the tracks run parallel for 3 s: the laws respond to 3 cm by under 1 mm there),
    per axis 3 cm / sqrt(2), within 15 %."""
    mission = _mission()
    positions, headings = mission.initial_states()
    moved = with_overrides(mission, {"vehicles.initial": [
        {"position_m": [float(p.real) + 0.03, float(p.imag)], "heading_rad": float(h) + 0.005}
        for p, h in zip(positions, headings)]})
    (run,) = simulate([moved], record=True, record_period_s=mission.dt_s)
    measured = measured_perturbation(mission, _cost_of(run))
    assert measured["early_residual_m"] == pytest.approx(0.03 / math.sqrt(2.0), rel=0.15), measured
    assert measured["early_residual_rad"] == pytest.approx(0.005, rel=0.15), measured
    # judged against the file (the reference), its J is inside the spread of starts moved that much
    result = fidelity(mission, _cost_of(run), samples=32)
    assert result["J_sim_p5"] < result["J_sim_p95"]
    assert result["J_within"] is True, result
    far = fidelity(mission, {**_cost_of(run), "J": 2.0 * result["J_sim_p95"]}, samples=8)
    assert far["J_within"] is False


def test_start_offsets_from_the_file_are_reported_not_drawn_from():
    """A reference that starts 4 cm from the file's starts (the mission as flown): the offset is
    reported, and the run flown from those starts has no early residual, so no perturbation (the
    reference already starts where the run did)."""
    mission = _mission()
    positions, headings = mission.initial_states()
    flown = with_overrides(mission, {"vehicles.initial": [
        {"position_m": [float(p.real), float(p.imag) + 0.04], "heading_rad": float(h)} for p, h in zip(positions, headings)]})
    (run,) = simulate([flown], record=True, record_period_s=mission.dt_s)
    measured = measured_perturbation(flown, _cost_of(run), mission)
    assert measured["start_offset_m"] == pytest.approx(0.04 / math.sqrt(2.0), rel=1e-6)
    assert measured["early_residual_m"] < 1e-6 and measured["position_sigma_m"] < 1e-6


def test_no_early_track_no_verdict():
    mission = _mission()
    assert fidelity(mission, {"J": 7.0, "first_sample_s": 0.0, "start_states": {}}) is None


def test_the_spread_is_seeded_ordered_and_widens_with_the_perturbation():
    mission = _mission()
    narrow = start_spread(mission, samples=16, position_sigma_m=0.01, heading_sigma_rad=0.002)
    wide = start_spread(mission, samples=16, position_sigma_m=0.5, heading_sigma_rad=0.05)
    assert start_spread(mission, samples=16, position_sigma_m=0.5, heading_sigma_rad=0.05) == wide  # seeded
    for spread in (narrow, wide):
        assert spread["samples"] == 16 and spread["J_p5"] <= spread["J_median"] <= spread["J_p95"]
    assert wide["J_p95"] - wide["J_p5"] > narrow["J_p95"] - narrow["J_p5"]
    (own,) = simulate([mission], record=False)
    zero = start_spread(mission, samples=4, position_sigma_m=0.0, heading_sigma_rad=0.0)
    assert zero["J_p5"] == zero["J_p95"] == pytest.approx(own.J, rel=1e-12)
    starts = [m.initial_states()[0] for m in moved_starts(mission, position_sigma_m=0.01, heading_sigma_rad=0.0,
                                                           samples=200, seed=1)]
    offsets = np.concatenate([s - mission.initial_states()[0] for s in starts])
    assert np.std(offsets.real) == pytest.approx(0.01, rel=0.1) and np.std(offsets.imag) == pytest.approx(0.01, rel=0.1)
