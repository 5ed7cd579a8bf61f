"""Tests of vehicle_agent.kinematics: constant-turn-rate arcs of the unicycle (1).

At unit speed and constant turn rate w, eq. (1) integrates in closed form:
    theta(t) = theta0 + w t,   r(t) = r0 + (exp(i theta(t)) - exp(i theta0)) / (i w),
and r(t) = r0 + t exp(i theta0) for w = 0.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from vehicle_agent.kinematics import arc_chord, propagate_arc, propagate_arc_one, sin_ratio


def _naive_closed_form_chord(theta0: float, w: float, T: float) -> complex:
    """Unit-speed displacement along the arc, eq. (1) integrated, exactly as written:
    (exp(i (theta0 + w T)) - exp(i theta0)) / (i w).  Its rounding error is ~eps / |w|."""
    return (cmath.exp(1j * (theta0 + w * T)) - cmath.exp(1j * theta0)) / (1j * w)


def _closed_form_chord(theta0: float, w: float, T: float) -> complex:
    """The same closed form rearranged without cancellation, x = w T:
    exp(i theta0) (exp(i x) - 1) / (i w) = exp(i theta0) (sin x + 2 i sin^2(x/2)) / w;
    for tiny |x| its Taylor series T exp(i theta0) sum_n (i x)^n / (n+1)! instead."""
    x = w * T
    if w == 0.0:
        return T * cmath.exp(1j * theta0)
    if abs(x) < 1e-3:
        series = sum((1j * x) ** n / math.factorial(n + 1) for n in range(8))
        return T * cmath.exp(1j * theta0) * series
    return cmath.exp(1j * theta0) * (math.sin(x) + 2j * math.sin(x / 2) ** 2) / w


TURN_RATES = [0.0, 1e-12, 1e-9, -1e-9, 1e-6, 2e-4, 1e-3, 0.05, -0.2, 0.5, 1.0, -3.0]


@pytest.mark.parametrize("w", TURN_RATES)
@pytest.mark.parametrize("T", [0.01, 1.0, 10.0, 100.0])
def test_arc_chord_matches_closed_form_circle(w, T):
    # r(T) - r0 = (exp(i theta(T)) - exp(i theta0)) / (i w), integral of eq. (1).
    for theta0 in (0.0, 0.7, -2.9, 3.1):
        got = complex(arc_chord(theta0, theta0 + w * T, T))
        # Cancellation-free reference: tight, relative to the path length T.
        assert abs(got - _closed_form_chord(theta0, w, T)) <= 2e-15 * max(T, 1.0)
        if w != 0.0:
            # The formula as the paper-style closed form writes it, with its own rounding.
            naive = _naive_closed_form_chord(theta0, w, T)
            assert abs(got - naive) <= 1e-14 * max(T, 1.0) + 1e-15 / abs(w)


def test_arc_chord_zero_turn_is_straight_line():
    for theta0 in np.linspace(-np.pi, np.pi, 9):
        got = complex(arc_chord(theta0, theta0, 7.5))
        assert abs(got - 7.5 * cmath.exp(1j * theta0)) < 1e-14


def test_arc_chord_full_circle_returns_to_start():
    # One full turn (2 pi) brings the vehicle back to where it started.
    for w in (0.1, -0.5, 2.0):
        T = 2 * math.pi / abs(w)
        assert abs(complex(arc_chord(0.3, 0.3 + w * T, T))) < 1e-12 * T


def test_arc_chord_broadcasts():
    theta0 = np.linspace(-1, 1, 6).reshape(2, 3)
    w = np.array([0.0, 0.1, -0.4])
    T = 3.0
    got = arc_chord(theta0, theta0 + w * T, T)
    assert got.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert abs(got[i, j] - _closed_form_chord(theta0[i, j], w[j], T)) < 1e-14 * T


def test_sin_ratio_values():
    # sin(x)/x, 1 at 0, even; continuous across the series switch at |x| = 1e-4.
    assert float(sin_ratio(0.0)) == 1.0
    for x in [1e-300, 1e-12, 1e-8, 9.999e-5, 1e-4, 1.0001e-4, 1e-3, 0.5, 1.0, 3.0, 10.0, 100.0]:
        expected = 1.0 - x * x / 6 + x**4 / 120 if x < 1e-3 else math.sin(x) / x
        assert float(sin_ratio(x)) == pytest.approx(expected, rel=1e-15, abs=1e-17)
        assert float(sin_ratio(-x)) == float(sin_ratio(x))
    x = np.array([[0.0, 1.0], [2.0, 1e-6]])
    assert sin_ratio(x).shape == (2, 2)


@pytest.mark.parametrize("speed", [0.5, 1.0, 12.0])
def test_propagate_arc_matches_closed_form(speed):
    rng = np.random.default_rng(0)
    for _ in range(20):
        r0 = complex(*rng.normal(scale=50, size=2))
        theta0 = float(rng.uniform(-np.pi, np.pi))
        w = float(rng.choice([0.0, rng.uniform(-1, 1)]))
        T = float(rng.uniform(0, 30))
        position, heading = propagate_arc(r0, theta0, w, speed, T)
        assert float(heading) == pytest.approx(theta0 + w * T, abs=1e-14)
        chord = _closed_form_chord(theta0, w, T)
        assert abs(complex(position) - (r0 + speed * chord)) < 1e-12 * max(1.0, speed * T + abs(r0))


def test_propagate_arc_backwards_undoes_forwards():
    # The arc formula holds for negative durations too (propagating back in time).
    r0, theta0, w, V, T = 3 - 4j, 0.8, -0.3, 2.0, 12.0
    p1, h1 = propagate_arc(r0, theta0, w, V, T)
    p0, h0 = propagate_arc(p1, h1, w, V, -T)
    assert abs(complex(p0) - r0) < 1e-12
    assert float(h0) == pytest.approx(theta0, abs=1e-14)


def test_propagate_arc_is_a_flow():
    # Propagating T1 then T2 equals propagating T1 + T2 (constant-turn-rate motion).
    r0, theta0, w, V = 1 + 1j, -0.4, 0.17, 1.3
    pa, ha = propagate_arc(r0, theta0, w, V, 3.0)
    pb, hb = propagate_arc(pa, ha, w, V, 4.5)
    pc, hc = propagate_arc(r0, theta0, w, V, 7.5)
    assert abs(complex(pb) - complex(pc)) < 1e-13
    assert float(hb) == pytest.approx(float(hc), abs=1e-14)


def test_propagate_arc_one_equals_the_vectorised_arc():
    # The agent's scalar path: the same chord of (1), T exp(i theta_mid) sinc(dtheta / 2), in
    # plain floats; straight flight, the series branch (|dtheta / 2| < 1e-4) and sharp turns.
    rng = np.random.default_rng(7)
    cases = [(0.0, 3.0), (1e-6, 2.0), (-3e-5, 5.0), (2.0, 4.0), (-1.2, 0.01), (0.3, -0.5)]
    cases += [(float(w), float(t)) for w, t in zip(rng.normal(scale=0.5, size=50), rng.uniform(-2.0, 5.0, size=50))]
    for turn_rate, duration in cases:
        position, heading, speed = complex(*rng.normal(scale=100.0, size=2)), float(rng.uniform(-4, 4)), 12.0
        expected_position, expected_heading = propagate_arc(position, heading, turn_rate, speed, duration)
        got_position, got_heading = propagate_arc_one(position, heading, turn_rate, speed, duration)
        assert type(got_position) is complex and type(got_heading) is float
        assert abs(got_position - complex(expected_position)) <= 1e-12 * max(1.0, abs(position))
        assert got_heading == float(expected_heading)
