"""Constant-turn-rate arcs of the unicycle (1): the one piece of vehicle motion an agent needs.

The agent's ``predict`` estimator propagates a neighbour's last reported state along the arc
its reported turn rate describes; the SITL dynamics (``sitl.dynamics``) use the same chord
formula inside their integrator.  Positions are complex ``x + i y`` in metres, headings
counter-clockwise from east in radians.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def sin_ratio(x: ArrayLike) -> NDArray[np.float64]:
    """``sin(x)/x``, 1 at 0, without division by zero (series below |x| = 1e-4, where its
    truncation error is under 1e-18)."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < 1e-4
    return np.where(small, 1.0 - x * x / 6.0, np.sin(x) / np.where(small, 1.0, x))


def arc_chord(
    heading_start_rad: ArrayLike, heading_end_rad: ArrayLike, duration_s: ArrayLike
) -> NDArray[np.complex128]:
    """Displacement at unit speed along a circular arc whose heading turns uniformly from
    ``heading_start_rad`` to ``heading_end_rad`` in ``duration_s``:
    ``integral_0^T exp(i theta(s)) ds = T exp(i theta_mid) sinc(dtheta / 2)``.

    Exact for any constant turn rate, including zero.  All
    arguments broadcast; returns complex metres per (m/s) of speed.
    """
    start = np.asarray(heading_start_rad, dtype=float)
    end = np.asarray(heading_end_rad, dtype=float)
    half_turn = 0.5 * (end - start)
    return (
        np.asarray(duration_s, dtype=float)
        * np.exp(1j * (start + half_turn))
        * sin_ratio(half_turn)
    )


def propagate_arc(
    position_m: ArrayLike,
    heading_rad: ArrayLike,
    turn_rate_rad_s: ArrayLike,
    speed_m_s: ArrayLike,
    duration_s: ArrayLike,
) -> tuple[NDArray[np.complex128], NDArray[np.float64]]:
    """Where a unicycle at constant speed and turn rate is after ``duration_s``.

    All arguments broadcast (positions complex, metres).  Returns ``(position_m, heading_rad)``.
    """
    heading = np.asarray(heading_rad, dtype=float)
    heading_end = heading + np.asarray(turn_rate_rad_s, dtype=float) * duration_s
    position = np.asarray(position_m) + np.asarray(speed_m_s) * arc_chord(
        heading, heading_end, duration_s
    )
    return position, heading_end


def propagate_arc_one(position_m: complex, heading_rad: float, turn_rate_rad_s: float, speed_m_s: float,
                      duration_s: float) -> tuple[complex, float]:
    """:func:`propagate_arc` for one vehicle, in plain Python floats (no numpy: a scalar call of
    the vectorised form costs an agent's control tick ~25 us hot and several times that after a
    sleep).  Same formula, the chord ``T exp(i theta_mid) sinc(dtheta / 2)``; equal to
    :func:`propagate_arc` to rounding (the tests check 1e-12).  Returns ``(position_m complex
    metres, heading_rad)``."""
    heading_end = heading_rad + turn_rate_rad_s * duration_s
    half_turn = 0.5 * (heading_end - heading_rad)
    middle = heading_rad + half_turn
    ratio = 1.0 - half_turn * half_turn / 6.0 if abs(half_turn) < 1e-4 else math.sin(half_turn) / half_turn
    scale = speed_m_s * duration_s * ratio
    return position_m + complex(scale * math.cos(middle), scale * math.sin(middle)), heading_end
