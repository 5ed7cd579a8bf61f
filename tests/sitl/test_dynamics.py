"""Tests of sitl.dynamics: the unicycle (1) with the first-order steering lag (31),

    dr/dt = V exp(i theta),  dtheta/dt = omega,  domega/dt = (u - omega)/tau,

and its integrator ``step`` (command held over each step, the control loop's zero-order hold).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.dynamics import LagCoefficients, derivatives, step


def _circle(r0, theta0, u, V, t):
    """Closed-form solution of (1) at constant turn rate u: the circular arc
    r(t) = r0 + V (exp(i (theta0 + u t)) - exp(i theta0)) / (i u)  (straight line for u = 0),
    written without cancellation, x = u t:  r0 + V exp(i theta0) (sin x + 2 i sin^2(x/2)) / u."""
    if u == 0.0:
        return r0 + V * t * np.exp(1j * theta0), theta0
    x = u * t
    return r0 + V * np.exp(1j * theta0) * (math.sin(x) + 2j * math.sin(x / 2) ** 2) / u, theta0 + x


def _fly(position, heading, turn_rate, command, speed, lag, steps):
    for _ in range(steps):
        position, heading, turn_rate = step(position, heading, turn_rate, command, speed, lag)
    return position, heading, turn_rate


# ---------------------------------------------------------------------------------------------
# Exactness on arcs


@pytest.mark.parametrize("dt", [0.01, 0.1, 1.0])
def test_ideal_unicycle_exact_on_arcs_after_100s(dt):
    # tau = 0: the unicycle (1); a held command gives an exact circular arc whatever dt.
    # Measured worst position error at 100 s: 3.7e-11 m (dt 0.01), 3.5e-12 (0.1), 3.9e-13 (1.0),
    # i.e. rounding accumulated over the steps.
    commands = np.array([0.0, 0.05, -0.2, 0.5, 1.0, -1.7, 1e-7])
    speeds = np.array([1.0, 1.0, 2.0, 1.0, 0.5, 3.0, 1.0])
    r0 = np.full(commands.shape, 3.0 - 2.0j)
    theta0 = np.full(commands.shape, 0.4)
    lag = LagCoefficients(np.zeros(commands.shape), dt)
    steps = int(round(100.0 / dt))
    p, h, w = _fly(r0, theta0, np.zeros(commands.shape), commands, speeds, lag, steps)
    for i, u in enumerate(commands):
        expected_p, expected_h = _circle(r0[i], theta0[i], u, speeds[i], 100.0)
        assert abs(p[i] - expected_p) < 1e-9, (u, abs(p[i] - expected_p))
        # Heading: summing 10^4 increments drifts by rounding only (~1e-11 rad measured).
        assert h[i] == pytest.approx(expected_h, abs=1e-9)
        assert w[i] == u  # tau = 0: the turn rate is the command


@pytest.mark.parametrize("dt", [0.01, 0.1, 1.0])
@pytest.mark.parametrize("tau", [0.3, 1.0, 5.0])
def test_lagged_steady_state_exact_on_arcs(dt, tau):
    # tau > 0 with omega already equal to the command: (31) stays on the same arc as (1).
    # Measured (tau = 1): 1.6e-11 m (dt 0.01), 2.3e-12 (0.1), 2.5e-13 (1.0).
    commands = np.array([0.0, 0.05, -0.2, 0.5, 1.0])
    r0 = np.full(commands.shape, -1.0 + 4.0j)
    theta0 = np.full(commands.shape, -2.0)
    lag = LagCoefficients(np.full(commands.shape, tau), dt)
    p, h, w = _fly(r0, theta0, commands.copy(), commands, 1.0, lag, int(round(100.0 / dt)))
    for i, u in enumerate(commands):
        expected_p, expected_h = _circle(r0[i], theta0[i], u, 1.0, 100.0)
        assert abs(p[i] - expected_p) < 1e-9
        assert h[i] == pytest.approx(expected_h, abs=1e-9)
        assert w[i] == pytest.approx(u, abs=1e-15)


# ---------------------------------------------------------------------------------------------
# Heading and turn rate: exact closed forms of the linear lag


@pytest.mark.parametrize("dt", [0.01, 0.25, 1.0])
def test_heading_and_turn_rate_follow_closed_form_of_lag(dt):
    # With u held: omega(t) = u + (omega0 - u) exp(-t/tau),
    #              theta(t) = theta0 + u t + (omega0 - u) tau (1 - exp(-t/tau)).
    tau = np.array([0.5, 1.0, 3.0])
    u, omega0, theta0 = 0.5, -0.2, 1.0
    lag = LagCoefficients(tau, dt)
    steps = int(round(10.0 / dt))
    p = np.zeros(3, dtype=complex)
    h = np.full(3, theta0)
    w = np.full(3, omega0)
    for k in range(1, steps + 1):
        p, h, w = step(p, h, w, u, 1.0, lag)
        t = k * dt
        decay = np.exp(-t / tau)
        np.testing.assert_allclose(w, u + (omega0 - u) * decay, rtol=0, atol=1e-14)
        np.testing.assert_allclose(h, theta0 + u * t + (omega0 - u) * tau * (1 - decay), rtol=0, atol=1e-12)


def test_lag_coefficients_values():
    # decay = exp(-dt/tau), heading gain = tau (1 - exp(-dt/tau)), zero lag: 0 and 0.
    lag = LagCoefficients(np.array([0.0, 1.0, 2.0]), 0.1)
    np.testing.assert_allclose(lag.decay, [0.0, math.exp(-0.1), math.exp(-0.05)], rtol=1e-15)
    np.testing.assert_allclose(
        lag.heading_gain_s, [0.0, 1 - math.exp(-0.1), 2 * (1 - math.exp(-0.05))], rtol=1e-14
    )
    assert lag.curvature_s2[0] == 0.0
    assert lag.dt_s == 0.1


def test_tau_zero_turn_rate_is_command_immediately():
    lag = LagCoefficients(0.0, 0.1)
    p, h, w = step(np.array(0j), np.array(0.0), np.array(0.9), 0.3, 1.0, lag)
    assert float(w) == 0.3
    assert float(h) == pytest.approx(0.03, abs=1e-16)


def test_derivatives_is_eq31():
    state = np.array([[1.0, 2.0, 0.3, 0.1], [0.0, 0.0, -2.0, 0.5]])
    d = derivatives(state, np.array([0.4, -0.5]), 2.0, np.array([1.0, 0.5]))
    np.testing.assert_allclose(
        d,
        [
            [2 * math.cos(0.3), 2 * math.sin(0.3), 0.1, (0.4 - 0.1) / 1.0],
            [2 * math.cos(-2.0), 2 * math.sin(-2.0), 0.5, (-0.5 - 0.5) / 0.5],
        ],
        rtol=1e-15,
    )


def test_step_broadcasts_over_a_batch():
    lag = LagCoefficients(np.array([[0.0], [1.0]]), 0.05)  # (M, 1) per mission
    p = np.zeros((2, 4), dtype=complex)
    h = np.zeros((2, 4))
    w = np.zeros((2, 4))
    u = np.linspace(-0.5, 0.5, 4)[None, :] * np.ones((2, 1))
    p2, h2, w2 = step(p, h, w, u, np.array([[1.0], [2.0]]), lag)
    assert p2.shape == h2.shape == w2.shape == (2, 4)
    for i in range(2):
        for j in range(4):
            single = LagCoefficients([0.0, 1.0][i], 0.05)
            q, g, v = step(np.array(0j), np.array(0.0), np.array(0.0), u[i, j], [1.0, 2.0][i], single)
            assert p2[i, j] == pytest.approx(complex(q), abs=1e-16)
            assert h2[i, j] == float(g) and w2[i, j] == float(v)


# ---------------------------------------------------------------------------------------------
# Transients: compare with a fine RK4 reference on derivatives (31)


def _step_command(t):
    return 0.5  # step from omega = 0 at t = 0 to 0.5 rad/s


def _sinusoid_command(t):
    return 0.1 + 0.5 * math.sin(0.7 * t)


def _integrate_step(dt, tau, command, T, theta0, V):
    lag = LagCoefficients(tau, dt)
    p, h, w = np.array(0j), np.array(theta0), np.array(0.0)
    for k in range(int(round(T / dt))):
        p, h, w = step(p, h, w, command(k * dt), V, lag)
    return complex(p), float(h), float(w)


def _rk4_reference(dt, tau, command, T, theta0, V, substeps=100):
    """RK4 on ``derivatives`` (31) with step dt/substeps and the same piecewise-constant
    command u_k = command(k dt) held on [k dt, (k+1) dt).

    The heading and turn rate do not depend on the position, so the hold intervals are
    integrated side by side (vectorised): each starts from the exact (theta, omega) of the
    linear lag at its start; the test asserts that RK4's own end state of interval k agrees
    with interval k+1's start, so this is the sequential RK4 to ~1e-13.  The position at T
    is the sum of the intervals' displacements."""
    n = int(round(T / dt))
    u = np.array([command(k * dt) for k in range(n)])
    a = math.exp(-dt / tau)
    theta, omega = np.empty(n), np.empty(n)
    theta[0], omega[0] = theta0, 0.0
    for k in range(n - 1):
        e = omega[k] - u[k]
        omega[k + 1] = u[k] + e * a
        theta[k + 1] = theta[k] + u[k] * dt + e * tau * (1 - a)
    x = np.stack([np.zeros(n), np.zeros(n), theta, omega], axis=-1)
    h = dt / substeps
    for _ in range(substeps):
        k1 = derivatives(x, u, V, tau)
        k2 = derivatives(x + 0.5 * h * k1, u, V, tau)
        k3 = derivatives(x + 0.5 * h * k2, u, V, tau)
        k4 = derivatives(x + h * k3, u, V, tau)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(x[:-1, 2], theta[1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[:-1, 3], omega[1:], rtol=0, atol=1e-12)
    position = complex(np.sum(x[:, 0]) + 1j * np.sum(x[:, 1]))
    return position, float(x[-1, 2]), float(x[-1, 3])


# Measured on this code (numpy 2.4, tau = 1, V = 1, theta0 = 0.3, t = 20 s), position error
# against the reference:
#   step command 0 -> 0.5 rad/s: 1.79e-9 (dt 0.04), 1.12e-10 (0.02), 6.98e-12 (0.01) m
#   sinusoid 0.1 + 0.5 sin(0.7 t): 6.28e-9, 3.93e-10, 2.46e-11 m
# i.e. order 4.0 in both cases (the docstring's "third order" is conservative).
TRANSIENTS = [
    ("step", _step_command, 2e-11),
    ("sinusoid", _sinusoid_command, 8e-11),
]


@pytest.mark.parametrize("name, command, bound_at_10ms", TRANSIENTS, ids=[t[0] for t in TRANSIENTS])
def test_lag_transient_convergence_order(name, command, bound_at_10ms):
    # (31) with tau = 1 during transients: the integrator is at least third-order in dt
    # (asserted >= 2.7 over dt = 0.04, 0.02, 0.01) on the position at t = 20 s.
    tau, T, theta0, V = 1.0, 20.0, 0.3, 1.0
    errors = []
    for dt in (0.04, 0.02, 0.01):
        p, h, w = _integrate_step(dt, tau, command, T, theta0, V)
        rp, rh, rw = _rk4_reference(dt, tau, command, T, theta0, V)
        errors.append(abs(p - rp))
        # Heading and turn rate are exact (closed form of the linear lag).
        assert h == pytest.approx(rh, abs=1e-11)
        assert w == pytest.approx(rw, abs=1e-13)
    orders = [math.log2(errors[0] / errors[1]), math.log2(errors[1] / errors[2])]
    assert min(orders) >= 2.7, (errors, orders)
    assert errors[2] < bound_at_10ms, errors


def test_lag_transient_is_not_an_arc():
    # Sanity of the reference comparison: during the transient the lagged vehicle is far
    # from where the ideal unicycle (tau = 0) would be, so the small errors above are real.
    p_lag, _, _ = _integrate_step(0.01, 1.0, _step_command, 20.0, 0.3, 1.0)
    p_ideal, _, _ = _integrate_step(0.01, 0.0, _step_command, 20.0, 0.3, 1.0)
    expected_ideal, _ = _circle(0j, 0.3, 0.5, 1.0, 20.0)
    assert abs(p_ideal - expected_ideal) < 1e-9
    assert abs(p_lag - p_ideal) > 0.5
