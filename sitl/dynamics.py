"""Vehicle dynamics: the unicycle (1) with the first-order steering lag (31).

State of one vehicle, in the mission frame::

    position  r     complex metres, x east + i y north
    heading   theta rad, counter-clockwise from east
    turn rate omega rad/s, left positive

    dr/dt     = V exp(i theta)
    dtheta/dt = omega
    domega/dt = (u - omega) / tau      (tau = 0: omega = u, the ideal unicycle (1))

:func:`derivatives` is the model as a pure right-hand side (for reference integrators and
documentation); :func:`step` is the integrator every simulator here uses.  With the command
``u`` held over a step (it is: the control loop is a zero-order hold), ``omega`` and ``theta``
have closed forms, and :func:`step` uses them exactly.  The position integral of
``exp(i theta(s))`` has no closed form when ``tau > 0``; :func:`step` takes the exact circular
arc through the step's start and end headings and adds the first-order correction for the
lag's curvature of ``theta(s)``.  It is exact (to rounding) on circular arcs, whatever dt; during
lag transients its position error at 20 s converges at fourth order in dt, about 7e-12 m at
dt = 0.01 s for a 0.5 rad/s command step with tau = 1 s (``tests/sitl/test_dynamics.py``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vehicle_agent.kinematics import sin_ratio


def derivatives(state: ArrayLike, command_rad_s: ArrayLike, speed_m_s: ArrayLike, tau_s: ArrayLike) -> NDArray:
    """Right-hand side of (31) for ``tau > 0``: ``state`` (..., 4) = ``[x_m, y_m, theta_rad,
    omega_rad_s]`` -> d/dt of the same shape.  (For ``tau = 0`` use the unicycle (1) directly.)"""
    x = np.asarray(state, dtype=float)
    heading, turn_rate = x[..., 2], x[..., 3]
    speed = np.asarray(speed_m_s, dtype=float)
    return np.stack(
        [
            speed * np.cos(heading),
            speed * np.sin(heading),
            turn_rate,
            (np.asarray(command_rad_s) - turn_rate) / np.asarray(tau_s),
        ],
        axis=-1,
    )


class LagCoefficients:
    """Per-vehicle constants of :func:`step` for a given ``dt``: compute once, reuse each step.

    ``tau_s`` any shape; ``tau = 0`` means the ideal unicycle.
    """

    def __init__(self, tau_s: ArrayLike, dt_s: float) -> None:
        tau = np.asarray(tau_s, dtype=float)
        lagged = tau > 0.0
        safe_tau = np.where(lagged, tau, 1.0)
        decay = np.where(lagged, np.exp(-dt_s / safe_tau), 0.0)
        self.dt_s = float(dt_s)
        #: ``exp(-dt/tau)``: how much of the turn-rate error survives one step.
        self.decay = decay
        #: ``tau (1 - exp(-dt/tau))``: heading gained from the initial turn-rate error.
        self.heading_gain_s = np.where(lagged, safe_tau * (1.0 - decay), 0.0)
        #: ``tau (dt (1 + a)/2 - tau (1 - a))``: integral over the step of the heading's
        #: departure from the straight line between its end values, per unit turn-rate error.
        self.curvature_s2 = np.where(
            lagged, safe_tau * (dt_s * (1.0 + decay) / 2.0 - safe_tau * (1.0 - decay)), 0.0
        )


def step(
    position_m: NDArray[np.complex128],
    heading_rad: NDArray[np.float64],
    turn_rate_rad_s: NDArray[np.float64],
    command_rad_s: ArrayLike,
    speed_m_s: ArrayLike,
    lag: LagCoefficients,
) -> tuple[NDArray[np.complex128], NDArray[np.float64], NDArray[np.float64]]:
    """Advance (31) by ``lag.dt_s`` with ``command_rad_s`` held.  All arrays broadcast together.

    Returns the new ``(position_m, heading_rad, turn_rate_rad_s)``.
    """
    dt = lag.dt_s
    command = np.asarray(command_rad_s, dtype=float)
    error = turn_rate_rad_s - command
    heading_end = heading_rad + command * dt + error * lag.heading_gain_s
    half_turn = 0.5 * (heading_end - heading_rad)
    chord = np.exp(1j * (heading_rad + half_turn)) * (
        dt * sin_ratio(half_turn) + 1j * error * lag.curvature_s2
    )
    position_end = position_m + np.asarray(speed_m_s) * chord
    turn_rate_end = command + error * lag.decay
    return position_end, heading_end, turn_rate_end
