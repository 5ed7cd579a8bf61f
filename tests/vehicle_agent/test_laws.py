"""Tests of vehicle_agent.laws against the seed paper's equations (shared/paper.md).

Conventions: positions complex x + i y, headings CCW from east, u > 0 turns left.
The paper's inner product is <a, b> = Re(a conj(b)).
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from sitl.dynamics import LagCoefficients, step
from vehicle_agent import laws


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _random_headings(rng, *shape):
    return rng.uniform(-np.pi, np.pi, size=shape)


def _random_complex(rng, scale, *shape):
    return scale * (rng.normal(size=shape) + 1j * rng.normal(size=shape))


# ---------------------------------------------------------------------------------------------
# Inner product and centroid velocity


def test_inner_is_real_part_of_a_times_conj_b():
    # <a, b> = Re(a conj(b)) = ax bx + ay by (the dot product of the plane vectors).
    rng = _rng(1)
    for _ in range(50):
        a, b = complex(*rng.normal(size=2)), complex(*rng.normal(size=2))
        assert laws.inner(a, b) == pytest.approx(a.real * b.real + a.imag * b.imag, abs=1e-15)


def test_centroid_velocity_eq3():
    # Eq. (3): rdot_bar = (1/N) sum_k exp(i theta_k).
    rng = _rng(2)
    headings = _random_headings(rng, 7, 5)
    got = laws.centroid_velocity(headings)
    assert got.shape == (7,)
    for row, value in zip(headings, got):
        expected = sum(cmath.exp(1j * t) for t in row) / len(row)
        assert abs(value - expected) < 1e-14


# ---------------------------------------------------------------------------------------------
# Velocity matching (4), (5), (6), (7)


def test_velocity_matching_eq5_equals_eq4_random_inputs():
    # Eq. (5) is eq. (4) rewritten with sinusoids; the two must agree for any inputs.
    rng = _rng(3)
    for n in (1, 2, 3, 5, 10):
        headings = _random_headings(rng, 200, n)
        own_index = rng.integers(0, n, size=200)
        own = headings[np.arange(200), own_index]
        v_t = rng.uniform(0.0, 0.99, size=200)
        theta_t = _random_headings(rng, 200)
        K = rng.uniform(0.1, 2.0, size=200)
        u4 = laws.velocity_matching(own, headings, v_t * np.exp(1j * theta_t), K)
        u5 = laws.velocity_matching_sinusoidal(own, headings, v_t, theta_t, K)
        np.testing.assert_allclose(u4, u5, rtol=0, atol=1e-12)


def test_velocity_matching_eq4_against_plain_python():
    # Eq. (4): u_k = -K <rdot_bar - rdot_t, i exp(i theta_k)>, written out by hand.
    rng = _rng(4)
    for _ in range(30):
        n = int(rng.integers(2, 6))
        headings = list(rng.uniform(-math.pi, math.pi, size=n))
        k = int(rng.integers(0, n))
        target_velocity = complex(*rng.uniform(-0.5, 0.5, size=2))
        K = float(rng.uniform(0.1, 2.0))
        rbar_dot = sum(cmath.exp(1j * t) for t in headings) / n
        e = rbar_dot - target_velocity
        d = 1j * cmath.exp(1j * headings[k])
        expected = -K * (e.real * d.real + e.imag * d.imag)
        got = laws.velocity_matching(headings[k], headings, target_velocity, K)
        assert float(got) == pytest.approx(expected, abs=1e-13)


def test_velocity_matching_is_minus_K_gradient_of_lyapunov_eq6_eq7():
    # Eq. (6): u_k = -K dV/dtheta_k with V = (N/2)|rdot_bar - rdot_t|^2 of eq. (7).
    # Central finite differences, step h = 1e-5: truncation ~h^2 V''' ~ 1e-10.
    rng = _rng(5)
    h = 1e-5
    for _ in range(40):
        n = int(rng.integers(2, 8))
        headings = _random_headings(rng, n)
        target_velocity = complex(*rng.uniform(-0.6, 0.6, size=2))
        K = float(rng.uniform(0.1, 2.0))
        for k in range(n):
            plus, minus = headings.copy(), headings.copy()
            plus[k] += h
            minus[k] -= h
            gradient = (
                laws.velocity_lyapunov(plus, target_velocity)
                - laws.velocity_lyapunov(minus, target_velocity)
            ) / (2 * h)
            u = laws.velocity_matching(headings[k], headings, target_velocity, K)
            np.testing.assert_allclose(u, -K * gradient, rtol=1e-6, atol=1e-9)


def test_velocity_lyapunov_eq7_value():
    # Eq. (7): V = (1/2) N |e_v|^2 with e_v of eq. (8).
    headings = np.array([0.0, np.pi / 2, np.pi])
    target_velocity = 0.2 + 0.1j
    e = (1 + 1j - 1) / 3 - target_velocity  # mean of exp(i theta) = (1 + i - 1)/3
    expected = 0.5 * 3 * abs(e) ** 2
    assert float(laws.velocity_lyapunov(headings, target_velocity)) == pytest.approx(
        expected, rel=1e-14
    )


def test_velocity_matching_zero_when_centroid_velocity_matches_target():
    # At e_v = 0 (eq. 8) every vehicle's u_match (4) vanishes: the invariant set E (9).
    headings = np.array([0.3, 1.2, -0.7, 2.0])
    rbar_dot = np.mean(np.exp(1j * headings))
    u = laws.velocity_matching(headings, headings[None, :].repeat(4, axis=0), rbar_dot, 0.5)
    np.testing.assert_allclose(u, 0.0, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# Tracking weight (11), direction with limit (12), position tracking (14)/(16)


@pytest.mark.parametrize("distance", [0.0, 1e-12, 1e-6, 0.1, 1.0, 3.0, 10.0, 100.0])
@pytest.mark.parametrize("alpha", [0.05, 0.3, 2.0])
def test_tracking_weight_eq11(distance, alpha):
    # Eq. (11): w = 1 - exp(-alpha d).  For tiny alpha d compare with the series
    # alpha d - (alpha d)^2/2 (relative accuracy matters there: no cancellation allowed).
    x = alpha * distance
    expected = x - x * x / 2 + x**3 / 6 if x < 1e-3 else 1.0 - math.exp(-x)
    w = float(laws.tracking_weight(distance, alpha))
    assert w == pytest.approx(expected, rel=1e-12, abs=0.0)
    assert 0.0 <= w <= 1.0


def test_tracking_weight_limits_and_monotone():
    # Eq. (11): w(0) = 0, w -> 1 as the distance grows, strictly increasing in between.
    d = np.linspace(0.0, 50.0, 501)
    w = laws.tracking_weight(d, 0.3)
    assert w[0] == 0.0
    assert np.all(np.diff(w) > 0)
    assert w[-1] == pytest.approx(1.0, abs=1e-6)


def test_direction_to_target_unit_and_limit_eq12():
    # (r_t - r_bar)/|r_bar - r_t| is a unit vector pointing at the target; limit (12): 0.
    rng = _rng(6)
    centroid = _random_complex(rng, 10.0, 100)
    target = _random_complex(rng, 10.0, 100)
    d = laws.direction_to_target(centroid, target)
    np.testing.assert_allclose(np.abs(d), 1.0, rtol=1e-14)
    np.testing.assert_allclose(np.angle(d), np.angle(target - centroid), atol=1e-12)
    same = laws.direction_to_target(centroid, centroid)
    assert np.all(same == 0.0)
    assert np.all(np.isfinite(same))


def test_position_tracking_is_zero_when_centroid_is_at_target_eq12():
    # With r_bar == r_t, w = 0 (11) and the direction is 0 (12): u_track is exactly 0 and
    # finite, whatever the target velocity and headings.
    rng = _rng(7)
    believed = _random_complex(rng, 5.0, 50, 3)
    centroid = believed.mean(axis=-1)
    own = _random_headings(rng, 50)
    target_velocity = _random_complex(rng, 0.3, 50)
    with np.errstate(all="raise"):
        u = laws.position_tracking(own, believed, centroid, target_velocity, 0.5, 0.3)
        u16 = laws.position_tracking_sinusoidal(
            own, believed, centroid, np.abs(target_velocity), np.angle(target_velocity), 0.5, 0.3
        )
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(u16))
    assert np.all(u == 0.0)
    assert np.all(u16 == 0.0)


def test_position_tracking_eq16_equals_tracking_term_of_eq14():
    # Eq. (16) is the sinusoidal form of the second term of (14).
    rng = _rng(8)
    for n in (1, 3, 6):
        own = _random_headings(rng, 300)
        believed = _random_complex(rng, 8.0, 300, n)
        target = _random_complex(rng, 8.0, 300)
        v_t = rng.uniform(0.0, 0.9, size=300)
        theta_t = _random_headings(rng, 300)
        K = rng.uniform(0.1, 2.0, size=300)
        alpha = rng.uniform(0.05, 1.0, size=300)
        u14 = laws.position_tracking(own, believed, target, v_t * np.exp(1j * theta_t), K, alpha)
        u16 = laws.position_tracking_sinusoidal(own, believed, target, v_t, theta_t, K, alpha)
        np.testing.assert_allclose(u14, u16, rtol=0, atol=1e-12)


def test_position_tracking_eq14_against_plain_python():
    # Second term of eq. (14): -K <w rdot_t - w (r_t - r_bar)/|r_bar - r_t|, i exp(i theta_k)>.
    rng = _rng(9)
    for _ in range(30):
        n = 3
        believed = [complex(*rng.normal(scale=5, size=2)) for _ in range(n)]
        target = complex(*rng.normal(scale=5, size=2))
        rdot_t = complex(*rng.uniform(-0.4, 0.4, size=2))
        own = float(rng.uniform(-math.pi, math.pi))
        K, alpha = 0.5, 0.3
        centroid = sum(believed) / n
        dist = abs(centroid - target)
        w = 1 - math.exp(-alpha * dist)
        a = w * rdot_t - w * (target - centroid) / dist
        b = 1j * cmath.exp(1j * own)
        expected = -K * (a.real * b.real + a.imag * b.imag)
        got = laws.position_tracking(own, believed, target, rdot_t, K, alpha)
        assert float(got) == pytest.approx(expected, abs=1e-13)


def test_position_tracking_steers_towards_target():
    # With a stationary target the tracking term turns a vehicle towards the target:
    # target on the left (CCW side) -> u > 0, on the right -> u < 0.
    believed = np.array([0.0 + 0.0j, 0.0 + 0.0j, 0.0 + 0.0j])
    assert laws.position_tracking(0.0, believed, 0.0 + 10.0j, 0.0, 0.5, 0.3) > 0  # north, heading east
    assert laws.position_tracking(0.0, believed, 0.0 - 10.0j, 0.0, 0.5, 0.3) < 0


# ---------------------------------------------------------------------------------------------
# Klein's spacing (28) and the kernel condition (24)-(26)


def test_klein_spacing_eq28_components():
    # Eq. (28), 1-based: u1 = sin(t3 - t2), u2 = sin(t1 - t3), u3 = sin(t2 - t1).
    rng = _rng(10)
    for _ in range(20):
        t1, t2, t3 = rng.uniform(-math.pi, math.pi, size=3)
        table = np.array([t1, t2, t3])
        expected = [math.sin(t3 - t2), math.sin(t1 - t3), math.sin(t2 - t1)]
        for k in range(3):
            assert float(laws.klein_spacing(table, k)) == pytest.approx(expected[k], abs=1e-15)


def test_klein_spacing_eq28_is_in_kernel_of_J_eq24_eq25():
    # Eqs. (24)-(26): J u_space = (i/N) sum_k exp(i theta_k) u_k^space = 0 for any headings.
    rng = _rng(11)
    headings = _random_headings(rng, 5000, 3)
    tables = np.broadcast_to(headings[:, None, :], (5000, 3, 3))  # every believer, same table
    u = laws.klein_spacing(tables, np.arange(3))  # (5000, 3): u_k for k = 0, 1, 2
    assert u.shape == (5000, 3)
    J_u = np.sum(1j * np.exp(1j * headings) * u, axis=-1) / 3
    np.testing.assert_allclose(np.abs(J_u), 0.0, atol=1e-12)
    # ... and it is not trivially zero.
    assert np.max(np.abs(u)) > 0.5


@pytest.mark.parametrize("n", [1, 2, 4, 5])
def test_klein_spacing_rejects_other_team_sizes(n):
    with pytest.raises(ValueError):
        laws.klein_spacing(np.zeros(n), 0)


@pytest.mark.parametrize("k", [-1, 3, 7])
def test_klein_spacing_rejects_bad_own_index(k):
    with pytest.raises(ValueError):
        laws.klein_spacing(np.zeros(3), k)


# ---------------------------------------------------------------------------------------------
# Beacon spacing (34)


def test_beacon_spacing_eq34_values():
    # Eq. (34): u = -omega0 - omega0 Ks <r_k - r_t, rdot_k>, rdot_k = exp(i theta_k).
    rng = _rng(12)
    for _ in range(30):
        r = complex(*rng.normal(scale=10, size=2))
        rt = complex(*rng.normal(scale=10, size=2))
        theta = float(rng.uniform(-math.pi, math.pi))
        omega0, Ks = float(rng.uniform(0.05, 0.5)), float(rng.uniform(0.0, 0.5))
        offset, v = r - rt, cmath.exp(1j * theta)
        expected = -omega0 - omega0 * Ks * (offset.real * v.real + offset.imag * v.imag)
        got = float(laws.beacon_spacing(r, theta, rt, omega0, Ks))
        assert got == pytest.approx(expected, rel=1e-13, abs=1e-15)


def test_beacon_spacing_on_clockwise_circle_is_minus_omega0():
    # On the clockwise orbit of radius 1/omega0, rdot is tangent (<r - r_t, rdot> = 0) and
    # the command is the orbit's turn rate -omega0 (34).
    omega0, rt = 0.2, 3.0 - 2.0j
    for phase in np.linspace(0, 2 * np.pi, 13):
        r = rt + (1 / omega0) * np.exp(1j * phase)
        heading = phase - np.pi / 2  # clockwise tangent
        u = laws.beacon_spacing(r, heading, rt, omega0, 0.1)
        assert float(u) == pytest.approx(-omega0, abs=1e-14)


# Starts chosen to cover: at the target, inside the circle, on it flying the wrong way
# (anticlockwise), just outside, and well outside (up to ~32 m away) with headings towards,
# away from and across the target.  All converge within 300 s (see test below); starts
# beyond ~50 m from the target need longer (e.g. 70 m away: still ~1 m off at 300 s,
# converged by ~600 s), because the radial pull omega0*Ks = 0.02 rad/s per metre is weak.
BEACON_STARTS = [
    (0.0 + 0.0j, 0.0),
    (1.0 + 1.0j, 2.0),
    (0.01j, 0.5),
    (2.0 - 3.0j, -2.5),
    (5.0 + 0.0j, np.pi / 2),  # on the circle, anticlockwise
    (5.0 + 0.0j, -np.pi / 2),  # on the circle, clockwise
    (4.9 + 0.0j, -1.0),
    (20.0 + 0.0j, 0.0),  # outside, flying away
    (0.0 + 15.0j, np.pi),
    (-12.0 - 12.0j, -2.0),
    (-30.0 + 10.0j, 1.0),
    (25.0 + 5.0j, np.pi),  # outside, flying roughly at the target
]


def test_beacon_term_alone_converges_to_clockwise_circle_eq34():
    # Eq. (34) alone on the ideal unicycle (1) (tau = 0, dt = 0.01, exact on each held
    # command): the vehicle ends on the clockwise circle of radius rho0 = 1/omega0 = 5 about
    # a stationary target (omega0 = 0.2, Ks = 0.1, the paper's section V values).
    omega0, Ks = 0.2, 0.1
    target = 2.0 - 1.0j
    position = np.array([target + p for p, _ in BEACON_STARTS])
    heading = np.array([h for _, h in BEACON_STARTS])
    turn_rate = np.zeros(len(BEACON_STARTS))
    lag = LagCoefficients(0.0, 0.01)
    for _ in range(30000):  # 300 s
        u = laws.beacon_spacing(position, heading, target, omega0, Ks)
        position, heading, turn_rate = step(position, heading, turn_rate, u, 1.0, lag)
    radius = np.abs(position - target)
    np.testing.assert_allclose(radius, 1 / omega0, atol=1e-2)
    # Angular momentum about the target: negative means clockwise; on the orbit it is -rho0.
    momentum = np.imag(np.conj(position - target) * np.exp(1j * heading))
    assert np.all(momentum < 0)
    np.testing.assert_allclose(momentum, -1 / omega0, atol=1e-2)
    # The command settles at the orbit's turn rate.
    np.testing.assert_allclose(laws.beacon_spacing(position, heading, target, omega0, Ks), -omega0, atol=1e-3)


# ---------------------------------------------------------------------------------------------
# The full command (2) as the agent and the simulator evaluate it


def _team_inputs(rng, m, n, *, speed=None):
    """Random batched inputs: M missions x N believers, (M, N, N) tables whose own entry
    (diagonal) is the believer's true state, as turn_rate_command requires."""
    own_position = _random_complex(rng, 10.0, m, n)
    own_heading = _random_headings(rng, m, n)
    believed_position = own_position[:, None, :] + _random_complex(rng, 1.0, m, n, n)
    believed_heading = own_heading[:, None, :] + rng.normal(scale=0.3, size=(m, n, n))
    idx = np.arange(n)
    believed_position[:, idx, idx] = own_position
    believed_heading[:, idx, idx] = own_heading
    target_position = _random_complex(rng, 10.0, m, 1) + np.zeros((m, n))
    target_position += _random_complex(rng, 0.5, m, n)  # each believer's own estimate
    target_velocity = _random_complex(rng, 0.2, m, n)
    if speed is None:
        speed = rng.uniform(0.5, 3.0, size=(m, 1))
    gains = dict(
        K=rng.uniform(0.1, 1.0, size=(m, 1)),
        alpha=rng.uniform(0.1, 1.0, size=(m, 1)),
        omega0=rng.uniform(0.1, 0.5, size=(m, 1)),
        Ks=rng.uniform(0.0, 0.3, size=(m, 1)),
    )
    return dict(
        own_index=np.broadcast_to(idx, (m, n)),
        own_position_m=own_position,
        own_heading_rad=own_heading,
        believed_position_m=believed_position,
        believed_heading_rad=believed_heading,
        target_position_m=target_position,
        target_velocity_m_s=target_velocity,
        speed_m_s=speed,
        **gains,
    )


def _expected_command(use_klein, a):
    """Eq. (2) term by term with the separate law functions, one believer at a time, on
    positions and target velocity divided by the speed (the speed normalisation)."""
    m, n = a["own_heading_rad"].shape
    out = np.empty((m, n))
    for i in range(m):
        V = float(a["speed_m_s"][i, 0])
        K, alpha = float(a["K"][i, 0]), float(a["alpha"][i, 0])
        omega0, Ks = float(a["omega0"][i, 0]), float(a["Ks"][i, 0])
        for k in range(n):
            own_heading = a["own_heading_rad"][i, k]
            table_h = a["believed_heading_rad"][i, k]
            table_p = a["believed_position_m"][i, k] / V
            target_p = a["target_position_m"][i, k] / V
            target_v = a["target_velocity_m_s"][i, k] / V
            u = laws.velocity_matching(own_heading, table_h, target_v, K)
            u += laws.position_tracking(own_heading, table_p, target_p, target_v, K, alpha)
            if use_klein[i, k]:
                u += laws.klein_spacing(table_h, k)
            else:
                u += laws.beacon_spacing(
                    a["own_position_m"][i, k] / V, own_heading, target_p, omega0, Ks
                )
            out[i, k] = u
    return out


@pytest.mark.parametrize("law", ["klein", "beacon", "mixed"])
def test_turn_rate_command_is_sum_of_terms_eq2(law):
    # Eq. (2): u = u_match (4) + u_track (14, second term) + u_space (28 or 34).
    rng = _rng({"klein": 13, "beacon": 14, "mixed": 15}[law])
    m, n = 40, 3
    a = _team_inputs(rng, m, n)
    if law == "mixed":
        use_klein = rng.uniform(size=(m, n)) < 0.5
        assert use_klein.any() and not use_klein.all()
        law_arg = use_klein
    else:
        use_klein = np.full((m, n), law == "klein")
        law_arg = law
    got = laws.turn_rate_command(law_arg, **a)
    assert got.shape == (m, n)
    np.testing.assert_allclose(got, _expected_command(use_klein, a), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("law", ["klein", "beacon", "mixed"])
def test_turn_rate_command_with_kept_directions_is_bit_identical(law):
    # The simulator passes the unit velocities exp(i theta_j) of eq. (3) that its tables keep
    # (computed once per broadcast); the command must be exactly the one computed from headings.
    rng = _rng({"klein": 40, "beacon": 41, "mixed": 42}[law])
    m, n = 30, 3
    a = _team_inputs(rng, m, n)
    law_arg = rng.uniform(size=(m, n)) < 0.5 if law == "mixed" else law
    plain = laws.turn_rate_command(law_arg, **a)
    kept = laws.turn_rate_command(law_arg, **a, believed_direction=np.exp(1j * a["believed_heading_rad"]))
    np.testing.assert_array_equal(kept, plain)


def test_turn_rate_command_with_kept_directions_large_team():
    # N = 100 (the scale benchmark's team): kept directions, bit-identical, and eq. (2) term by term.
    a = _team_inputs(_rng(43), 2, 100)
    kept = laws.turn_rate_command("beacon", **a, believed_direction=np.exp(1j * a["believed_heading_rad"]))
    np.testing.assert_array_equal(kept, laws.turn_rate_command("beacon", **a))
    np.testing.assert_allclose(kept, _expected_command(np.zeros((2, 100), bool), a), rtol=1e-12, atol=1e-12)


def test_klein_spacing_batched_own_index_eq28():
    # Eq. (28) with a batch of believers, each with its own index into its own table.
    rng = _rng(44)
    headings = _random_headings(rng, 50, 3)
    own = rng.integers(0, 3, size=50)
    expected = [math.sin(h[(k + 2) % 3] - h[(k + 1) % 3]) for h, k in zip(headings, own)]
    np.testing.assert_array_equal(laws.klein_spacing(headings, own), expected)


@pytest.mark.parametrize("n", [1, 2, 5, 8])
def test_turn_rate_command_beacon_any_team_size(n):
    rng = _rng(16 + n)
    a = _team_inputs(rng, 10, n)
    got = laws.turn_rate_command("beacon", **a)
    np.testing.assert_allclose(got, _expected_command(np.zeros((10, n), bool), a), rtol=1e-12, atol=1e-12)


def test_turn_rate_command_klein_needs_three_vehicles():
    a = _team_inputs(_rng(30), 4, 4)
    with pytest.raises(ValueError):
        laws.turn_rate_command("klein", **a)


def test_turn_rate_command_rejects_unknown_law():
    a = _team_inputs(_rng(31), 2, 3)
    with pytest.raises(ValueError):
        laws.turn_rate_command("paley", **a)


@pytest.mark.parametrize("law", ["klein", "beacon"])
def test_turn_rate_command_speed_normalisation(law):
    # DESIGN.md speed normalisation: a vehicle at speed V runs the unit-speed laws on
    # positions / V and target velocity / V.  Scaling every position, the target velocity
    # and the speed by the same V therefore leaves the command unchanged.
    rng = _rng(32)
    a = _team_inputs(rng, 20, 3, speed=np.ones((20, 1)))
    base = laws.turn_rate_command(law, **a)
    for V in (0.5, 2.0, 17.0):
        scaled = dict(a)
        for key in ("own_position_m", "believed_position_m", "target_position_m", "target_velocity_m_s"):
            scaled[key] = a[key] * V
        scaled["speed_m_s"] = a["speed_m_s"] * V
        np.testing.assert_allclose(laws.turn_rate_command(law, **scaled), base, rtol=1e-11, atol=1e-12)


def test_turn_rate_command_finite_when_centroid_at_target():
    # Limit (12) inside the hot path: believed centroid exactly on the target estimate.
    rng = _rng(33)
    a = _team_inputs(rng, 5, 3, speed=np.ones((5, 1)))
    centroid = a["believed_position_m"].mean(axis=-1)
    a["target_position_m"] = centroid
    with np.errstate(all="raise"):
        got = laws.turn_rate_command("beacon", **a)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, _expected_command(np.zeros((5, 3), bool), a), rtol=1e-12, atol=1e-12)


def test_turn_rate_command_single_believer_scalar_shapes():
    # Inside one agent the batch shape is (): own state scalars, table (N,).
    rng = _rng(34)
    a = _team_inputs(rng, 1, 3, speed=np.full((1, 1), 1.5))
    k = 1
    single = dict(
        own_index=k,
        own_position_m=a["own_position_m"][0, k],
        own_heading_rad=a["own_heading_rad"][0, k],
        believed_position_m=a["believed_position_m"][0, k],
        believed_heading_rad=a["believed_heading_rad"][0, k],
        target_position_m=a["target_position_m"][0, k],
        target_velocity_m_s=a["target_velocity_m_s"][0, k],
        speed_m_s=1.5,
        **{g: float(a[g][0, 0]) for g in ("K", "alpha", "omega0", "Ks")},
    )
    for law in ("klein", "beacon"):
        got = laws.turn_rate_command(law, **single)
        assert np.ndim(got) == 0
        expected = _expected_command(np.full((1, 3), law == "klein"), a)[0, k]
        assert float(got) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("law, n", [("beacon", 1), ("beacon", 3), ("beacon", 40), ("klein", 3)])
def test_turn_rate_command_one_equals_the_vectorised_law_eq2(law, n):
    # The agent's scalar path: eq. (2) (the centroid error (13) against the reference velocity
    # (10) with the weight (11), plus the spacing term (28) or (34)) from the table's sums must be
    # the vectorised law's command for one believer, to rounding.
    rng = _rng(60 + n + (law == "klein"))
    for _ in range(50):
        a = _team_inputs(rng, 1, n)
        own_index = int(rng.integers(0, n))
        positions = a["believed_position_m"][0, 0]
        headings = a["believed_heading_rad"][0, 0]
        own_position, own_heading = positions[own_index], headings[own_index]
        scalars = {key: float(np.asarray(a[key]).flat[0]) for key in ("speed_m_s", "K", "alpha", "omega0", "Ks")}
        target_p, target_v = complex(a["target_position_m"][0, 0]), complex(a["target_velocity_m_s"][0, 0])
        expected = float(laws.turn_rate_command(law, own_index, own_position, own_heading, positions, headings,
                                                target_p, target_v, **scalars))
        got = laws.turn_rate_command_one(law, own_index, complex(own_position), float(own_heading),
                                         complex(sum(positions.tolist())),
                                         sum(complex(math.cos(h), math.sin(h)) for h in headings.tolist()), n,
                                         headings.tolist(), target_p, target_v, **scalars)
        assert type(got) is float
        assert got == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_turn_rate_command_one_at_the_target_and_bad_arguments():
    # (12): the centroid on the target gives no direction term, and the command stays finite.
    got = laws.turn_rate_command_one("beacon", 0, 2 + 0j, 0.3, 2 + 0j, complex(math.cos(0.3), math.sin(0.3)), 1, [0.3],
                                     2 + 0j, 0.5 + 0j, 1.0, 1.0, 1.0, 0.2, 1.0)
    assert got == pytest.approx(float(laws.turn_rate_command("beacon", 0, 2 + 0j, 0.3, [2 + 0j], [0.3], 2 + 0j, 0.5,
                                                             1.0, 1.0, 1.0, 0.2, 1.0)), abs=1e-12)
    with pytest.raises(ValueError):
        laws.turn_rate_command_one("klein", 0, 0j, 0.0, 0j, 4 + 0j, 4, [0.0] * 4, 1j, 0j, 1.0, 1.0, 1.0, 0.2, 1.0)
    with pytest.raises(ValueError):
        laws.turn_rate_command_one("spiral", 0, 0j, 0.0, 0j, 1 + 0j, 1, [0.0], 1j, 0j, 1.0, 1.0, 1.0, 0.2, 1.0)
