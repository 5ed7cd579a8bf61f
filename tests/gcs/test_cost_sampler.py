"""The cost sampler without rerun (``gcs.cost_sampler``): J of eq. (29) from truth reports, on the
grid t = 0, 1/rate, ... duration_s, checked against ``sitl.cost.mission_cost`` of the exact
positions (motion linear between reports, so the sampler's interpolation is exact)."""

from __future__ import annotations


import numpy as np
import pytest

from gcs.cost_sampler import MAX_SUPPORT_GAP_S, CostSampler, Report
from sitl.cost import mission_cost
from vehicle_agent.mission import load_mission

TARGET = 200
MISSION = """
name: sampler
duration_s: 10.0
vehicles:
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [3.0, 0.0], heading_rad: 1.5708}
control: {law: beacon}
cost: {rho_t0_m: 2.0}
"""
#: Vehicle k's and the target's motion: start (m, mission frame) and velocity (m/s).
MOTION = {1: (0j, 1 + 0j), 2: (3 + 0j, 0.5j), TARGET: (1 + 1j, -0.3 + 0.2j)}


def _who(sysid: int) -> str:
    return "target" if sysid == TARGET else f"vehicle_{sysid}"


def _report(sysid: int, time_s: float) -> Report:
    start, velocity = MOTION[sysid]
    return Report(start + velocity * time_s, velocity, time_s)


def _sampler(tmp_path, samples: list) -> CostSampler:
    path = tmp_path / "m.yaml"
    path.write_text(MISSION)
    return CostSampler(load_mission(path), TARGET, 10.0, _who, samples.append)


def _expected_terms(times_s: np.ndarray):
    """Eq. (29) of the exact positions at ``times_s``."""
    vehicles = np.stack([MOTION[k][0] + MOTION[k][1] * times_s for k in (1, 2)], axis=-1)
    target = MOTION[TARGET][0] + MOTION[TARGET][1] * times_s
    return mission_cost(np.abs(vehicles.mean(axis=-1) - target), np.abs(vehicles - target[:, None]), 2.0)


def test_reports_at_10_hz_give_the_exact_cost_of_eq_29_on_the_whole_grid(tmp_path):
    samples: list = []
    sampler = _sampler(tmp_path, samples)
    for step in range(0, 101):  # reports every 0.1 s, out of phase with nothing: t = 0 .. 10 s
        for sysid in (1, 2, TARGET):
            report = _report(sysid, step / 10.0)
            sampler.insert(sysid, report)
            sampler.advance(sysid, report)
    sampler.finish(last_time_s=10.0)
    summary = sampler.summary()
    grid = np.arange(101) / 10.0
    expected = _expected_terms(grid)
    assert summary.samples == summary.expected_samples == 101 and summary.complete
    assert [s.time_s for s in samples] == pytest.approx(grid.tolist(), abs=1e-12)
    assert summary.J == pytest.approx(float(expected.J), rel=1e-12)
    assert summary.J_centroid == pytest.approx(float(expected.J_centroid), rel=1e-12)
    assert summary.J_vehicles == pytest.approx(float(expected.J_vehicles), rel=1e-12)
    assert summary.start_states["vehicle_2"]["position_m"] == [3.0, 0.0]


def test_reports_out_of_step_are_interpolated_and_a_gap_makes_j_incomplete(tmp_path):
    """Reports at 7 Hz, off the 10 Hz grid, interpolate exactly (linear motion); then a target
    silent for 2 s (over ``MAX_SUPPORT_GAP_S``) makes the samples in the gap unsupported."""
    samples: list = []
    sampler = _sampler(tmp_path, samples)
    times_s = [k / 7.0 for k in range(0, 71)]
    for t in times_s:
        for sysid in (1, 2, TARGET):
            if sysid == TARGET and 4.0 < t < 6.0:
                continue
            report = _report(sysid, t)
            sampler.insert(sysid, report)
            sampler.advance(sysid, report)
    sampler.finish(last_time_s=times_s[-1])
    summary = sampler.summary()
    assert summary.samples == summary.expected_samples == 101
    grid = np.array([s.time_s for s in samples])
    assert float(summary.J) == pytest.approx(float(_expected_terms(grid).J), rel=1e-9)
    gap_samples = int(np.sum((grid > 4.0) & (grid < 6.0)))
    assert summary.unsupported_samples == {"vehicle_1": 0, "vehicle_2": 0, "target": gap_samples}
    assert summary.largest_gap_s["target"] > MAX_SUPPORT_GAP_S and not summary.complete
    assert any("target: truth missing" in line for line in summary.gaps())


def test_no_sample_before_every_system_has_reported(tmp_path):
    samples: list = []
    sampler = _sampler(tmp_path, samples)
    for t in (0.0, 0.1, 0.2, 0.3):
        for sysid in (1, 2):  # the target never reports
            report = _report(sysid, t)
            sampler.insert(sysid, report)
            sampler.advance(sysid, report)
    sampler.finish(last_time_s=0.3)
    assert samples == [] and sampler.summary().J is None and not sampler.summary().complete
    with pytest.raises(ValueError, match="cost_rate_hz"):
        CostSampler(load_mission(tmp_path / "m.yaml"), TARGET, 0.0, _who)
