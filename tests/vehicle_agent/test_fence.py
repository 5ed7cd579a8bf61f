"""``vehicle_agent.fence``, the soft fence: where it takes over from the law, which way it turns,
that the agent's scalar form equals the simulator's vectorised one, and that a vehicle heading
straight out at the margin stays inside the circle through the steering lag (31)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.dynamics import LagCoefficients, step
from vehicle_agent.fence import fence_turn_rate, fence_turn_rate_one

R, M, V = 50.0, 10.0, 1.0


@pytest.mark.parametrize("position, heading, active", [
    (39.0 + 0j, 0.0, False),             # inside R - m, heading straight out: the law's
    (41.0 + 0j, math.pi, False),         # beyond R - m, heading home: the law's
    (41.0 + 0j, math.pi / 2 + 0.01, False),  # beyond, along the circle, slightly inward
    (41.0 + 0j, math.pi / 2 - 0.01, True),   # beyond, along the circle, slightly outward
    (0 + 45.0j, math.pi / 2, True),      # beyond, straight out (north)
])
def test_it_takes_over_beyond_the_margin_only_when_moving_away(position, heading, active):
    command, fencing = fence_turn_rate_one(0.123, position, heading, R, M, V)
    assert fencing == active
    assert command == (pytest.approx(math.copysign(2 * V / M, command)) if active else 0.123)


def test_it_turns_toward_home_the_shorter_way():
    # at (45, 0) heading north-east (pi/4): home lies at bearing pi, the shorter turn to it is left (+)
    assert fence_turn_rate_one(0.0, 45 + 0j, math.pi / 4, R, M, V) == (pytest.approx(0.2), True)
    # heading south-east (-pi/4): the shorter turn to pi is right (-)
    assert fence_turn_rate_one(0.0, 45 + 0j, -math.pi / 4, R, M, V) == (pytest.approx(-0.2), True)


def test_once_turning_back_it_turns_until_it_heads_home():
    """Hysteresis: beyond R - m, moving along the circle, it keeps the turn it had begun; it lets
    the law steer again only within 60 degrees of the bearing to home."""
    along = math.pi / 2 + 0.01  # at (45, 0): north, along the circle (a hair inward)
    assert fence_turn_rate_one(0.1, 45 + 0j, along, R, M, V, was_active=False) == (0.1, False)
    assert fence_turn_rate_one(0.1, 45 + 0j, along, R, M, V, was_active=True)[1]
    assert fence_turn_rate_one(0.1, 45 + 0j, math.pi - math.radians(61), R, M, V, was_active=True)[1]
    assert fence_turn_rate_one(0.1, 45 + 0j, math.pi - math.radians(59), R, M, V, was_active=True) == (0.1, False)


def test_the_vectorised_rule_is_the_scalar_one_and_no_fence_leaves_the_command_bit_for_bit():
    rng = np.random.default_rng(7)
    position = rng.normal(0, 40, 4000) + 1j * rng.normal(0, 40, 4000)
    heading, command = rng.uniform(-4, 4, 4000), rng.normal(0, 0.3, 4000)
    was = rng.uniform(size=4000) < 0.5
    rates, active = fence_turn_rate(command, position, heading, R, M, V, was)
    scalar = [fence_turn_rate_one(float(c), complex(p), float(h), R, M, V, bool(w))
              for c, p, h, w in zip(command, position, heading, was)]
    assert rates.tolist() == [r for r, _ in scalar] and active.tolist() == [a for _, a in scalar]
    assert 500 < active.sum() < 3500  # (both kinds well represented)
    unchanged, none = fence_turn_rate(command, position, heading, np.inf, M, V)
    assert not none.any() and unchanged.tobytes() == command.tobytes()


@pytest.mark.parametrize("tau_s", [0.0, 1.0, 2.0])
def test_a_vehicle_heading_straight_out_stays_inside(tau_s):
    """From R - m heading straight out, the law commanding a turn *outward* all along: with the
    fence it goes no farther from home than the far side of its turning circle (radius m / 2,
    centred m / 2 beside its start) plus V tau for the lag (31) (measured: 45.32, 46.31 and
    47.24 m for tau 0, 1 and 2 s)."""
    dt = 0.01
    lag = LagCoefficients(np.asarray(tau_s), dt)
    position, heading, turn_rate = np.asarray(R - M + 0j), np.asarray(0.0), np.asarray(0.0)
    farthest = 0.0
    active = False
    for _ in range(int(60 / dt)):
        outward = -0.05  # a law that would spiral out
        command, active = fence_turn_rate(outward, position, heading, R, M, V, active)
        position, heading, turn_rate = step(position, heading, turn_rate, command, V, lag)
        farthest = max(farthest, abs(complex(position)))
    assert farthest <= math.hypot(R - M, M / 2) + M / 2 + V * tau_s + 0.05, farthest
    assert farthest < R
