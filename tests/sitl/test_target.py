"""Tests of sitl.target: the ground target at constant speed with piecewise-constant turn
rate (the paper's section III scenario: start (5, 5), east at 0.3, left turn at 0.05 rad/s
from 100 s to 150 s), in closed form."""

from __future__ import annotations

import cmath

import numpy as np
import pytest

from sitl.target import TargetTrajectory
from vehicle_agent.mission import Target, TurnSegment

PAPER_TARGET = Target(
    start_m=(5.0, 5.0),
    speed_m_s=0.3,
    heading_rad=0.0,
    turns=(TurnSegment(start_s=100.0, end_s=150.0, rate_rad_s=0.05),),
)

OVERLAPPING = Target(
    start_m=(-2.0, 7.0),
    speed_m_s=1.7,
    heading_rad=2.0,
    turns=(
        TurnSegment(start_s=0.0, end_s=12.5, rate_rad_s=-0.3),
        TurnSegment(start_s=10.0, end_s=40.0, rate_rad_s=0.11),
        TurnSegment(start_s=35.0, end_s=36.0, rate_rad_s=1.0),
        TurnSegment(start_s=60.0, end_s=80.0, rate_rad_s=-0.05),
    ),
)


def _rate(target: Target, t: float) -> float:
    """The scenario's turn rate at t, from the segment list: sum of active segments."""
    return sum(s.rate_rad_s for s in target.turns if s.start_s <= t < s.end_s)


def _rk4_trajectory(target: Target, T: float, h: float):
    """Fine RK4 integration of dr/dt = v exp(i theta), dtheta/dt = rate(t), with every
    breakpoint on the grid (rates are evaluated mid-step, inside the segment)."""
    r = complex(*target.start_m)
    theta = target.heading_rad
    v = target.speed_m_s
    n = int(round(T / h))
    out_t, out_r, out_theta = [0.0], [r], [theta]
    for k in range(n):
        t = k * h
        w = _rate(target, t + 0.5 * h)  # constant over the step (breakpoints on the grid)
        k1 = v * cmath.exp(1j * theta)
        k2 = v * cmath.exp(1j * (theta + 0.5 * h * w))
        k4 = v * cmath.exp(1j * (theta + h * w))
        r += h / 6 * (k1 + 4 * k2 + k4)
        theta += h * w
        out_t.append((k + 1) * h)
        out_r.append(r)
        out_theta.append(theta)
    return np.array(out_t), np.array(out_r), np.array(out_theta)


def test_straight_line_without_turns():
    target = Target(start_m=(1.0, -2.0), speed_m_s=0.8, heading_rad=0.6, turns=())
    t = np.linspace(0, 500, 51)
    s = TargetTrajectory(target).state(t)
    expected = (1.0 - 2.0j) + 0.8 * t * np.exp(0.6j)
    np.testing.assert_allclose(np.abs(s.position_m - expected), 0.0, atol=1e-12)
    np.testing.assert_allclose(s.heading_rad, 0.6, rtol=0, atol=0)
    np.testing.assert_allclose(s.velocity_m_s, 0.8 * np.exp(0.6j), rtol=1e-15)
    assert np.all(s.turn_rate_rad_s == 0.0)


def test_stationary_target():
    s = TargetTrajectory(Target(start_m=(3.0, 4.0), speed_m_s=0.0)).state(np.array([0.0, 10.0, 1e4]))
    assert np.all(s.position_m == 3.0 + 4.0j)
    assert np.all(s.velocity_m_s == 0.0)


def test_paper_turn_heading():
    # Turning left at 0.05 rad/s for 50 s: heading 2.5 rad from 150 s on, 0 before 100 s.
    traj = TargetTrajectory(PAPER_TARGET)
    s = traj.state(np.array([0.0, 50.0, 100.0, 125.0, 150.0, 200.0, 300.0]))
    np.testing.assert_allclose(s.heading_rad, [0.0, 0.0, 0.0, 1.25, 2.5, 2.5, 2.5], atol=1e-14)
    np.testing.assert_allclose(s.velocity_m_s, 0.3 * np.exp(1j * s.heading_rad), atol=1e-15)


def test_paper_turn_positions_closed_form():
    # Straight east to (35, 5) at 100 s, then an arc of radius v/w = 6 m, then straight.
    traj = TargetTrajectory(PAPER_TARGET)
    s = traj.state(np.array([100.0, 150.0, 300.0]))
    at_100 = 35.0 + 5.0j
    radius = 0.3 / 0.05
    centre = at_100 + 1j * radius  # left turn: centre on the left of an eastbound target
    at_150 = centre - 1j * radius * cmath.exp(2.5j)
    at_300 = at_150 + 0.3 * 150.0 * cmath.exp(2.5j)
    assert abs(s.position_m[0] - at_100) < 1e-12
    assert abs(s.position_m[1] - at_150) < 1e-12
    assert abs(s.position_m[2] - at_300) < 1e-11


@pytest.mark.parametrize("target", [PAPER_TARGET, OVERLAPPING], ids=["paper", "overlapping"])
def test_positions_match_fine_numerical_integration(target):
    # Measured agreement: 1.7e-11 m (paper), 1.1e-10 m (overlapping); atol 1e-6 as specified.
    t, r, theta = _rk4_trajectory(target, 300.0, 0.01)
    s = TargetTrajectory(target).state(t)
    np.testing.assert_allclose(np.abs(s.position_m - r), 0.0, atol=1e-6)
    np.testing.assert_allclose(s.heading_rad, theta, atol=1e-9)


@pytest.mark.parametrize("target", [PAPER_TARGET, OVERLAPPING], ids=["paper", "overlapping"])
def test_continuity_at_breakpoints(target):
    traj = TargetTrajectory(target)
    breaks = sorted({b for s in target.turns for b in (s.start_s, s.end_s)})
    eps = 1e-7
    before = traj.state(np.array(breaks) - eps)
    at = traj.state(np.array(breaks))
    after = traj.state(np.array(breaks) + eps)
    speed = target.speed_m_s
    # |dr| <= v dt either side; heading moves by at most |sum of rates| eps.
    assert np.all(np.abs(at.position_m - before.position_m) <= speed * eps * (1 + 1e-6) + 1e-12)
    assert np.all(np.abs(after.position_m - at.position_m) <= speed * eps * (1 + 1e-6) + 1e-12)
    max_rate = sum(abs(s.rate_rad_s) for s in target.turns)
    assert np.all(np.abs(at.heading_rad - before.heading_rad) <= max_rate * eps + 1e-12)
    assert np.all(np.abs(after.heading_rad - at.heading_rad) <= max_rate * eps + 1e-12)


def test_turn_rate_active_within_segments():
    traj = TargetTrajectory(OVERLAPPING)
    t = np.array([0.0, 5.0, 10.0, 12.4, 12.5, 20.0, 35.5, 39.9, 40.0, 50.0, 60.0, 79.0, 80.0, 500.0])
    s = traj.state(t)
    expected = [_rate(OVERLAPPING, x) for x in t]
    np.testing.assert_allclose(s.turn_rate_rad_s, expected, atol=1e-15)
    # Spot values from the segment list (overlap sums): 10..12.5 s: -0.3 + 0.11.
    assert s.turn_rate_rad_s[2] == pytest.approx(-0.19, abs=1e-15)
    assert s.turn_rate_rad_s[6] == pytest.approx(1.11, abs=1e-15)
    assert s.turn_rate_rad_s[-1] == 0.0
    paper = TargetTrajectory(PAPER_TARGET).state(np.array([99.99, 100.0, 120.0, 149.99, 150.0]))
    np.testing.assert_array_equal(paper.turn_rate_rad_s, [0.0, 0.05, 0.05, 0.05, 0.0])


def test_heading_is_integral_of_turn_rate():
    # Heading at t = heading0 + integral of the active rates (overlaps add).
    traj = TargetTrajectory(OVERLAPPING)
    t = np.array([11.0, 37.0, 100.0])
    s = traj.state(t)
    expected = [
        2.0 - 0.3 * 11.0 + 0.11 * 1.0,
        2.0 - 0.3 * 12.5 + 0.11 * 27.0 + 1.0 * 1.0,
        2.0 - 0.3 * 12.5 + 0.11 * 30.0 + 1.0 - 0.05 * 20.0,
    ]
    np.testing.assert_allclose(s.heading_rad, expected, atol=1e-13)


def test_state_accepts_any_shape_and_scalars():
    traj = TargetTrajectory(PAPER_TARGET)
    grid = np.linspace(0, 300, 12).reshape(3, 4)
    s = traj.state(grid)
    assert s.position_m.shape == s.heading_rad.shape == s.turn_rate_rad_s.shape == (3, 4)
    flat = traj.state(grid.ravel())
    np.testing.assert_array_equal(s.position_m.ravel(), flat.position_m)
    one = traj.state(125.0)
    assert np.ndim(one.position_m) == 0
    assert complex(one.position_m) == complex(traj.state(np.array([125.0])).position_m[0])
    assert float(one.heading_rad) == pytest.approx(1.25, abs=1e-14)
    assert complex(traj.state(0.0).position_m) == 5.0 + 5.0j
