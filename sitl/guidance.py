"""What our kinematic SITL's automatic modes command (``sitl.kinematic_autopilot``), written once
for the emulator and the in-process simulator, which flies the same modes for the target-loss
ladder (``vehicle_agent.target_loss``):

    AUTO_LOITER  a clockwise circle of radius ``NAV_LOITER_RAD`` from where it is: the constant
                 turn rate ``-V / R`` (:func:`loiter_turn_rate`)
    AUTO_RTL     fly to home and circle it clockwise at ``NAV_LOITER_RAD`` (:func:`orbit_turn_rate`)

Both are turn-rate commands (rad/s, mission frame, left positive) before the SITL's turn-rate limit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vehicle_agent import frames

#: NAV_LOITER_RAD's default (m): the radius of both circles.
LOITER_RADIUS_M = 5.0
#: The course-hold gain (1/s): turn rate per radian of course error.
COURSE_GAIN_1_S = 1.0


def loiter_turn_rate(speed_m_s: ArrayLike, radius_m: ArrayLike = LOITER_RADIUS_M) -> NDArray[np.float64]:
    """AUTO_LOITER's command: clockwise at ``V / R``."""
    return -np.asarray(speed_m_s, dtype=float) / np.asarray(radius_m, dtype=float)


def orbit_turn_rate(position_m: ArrayLike, heading_rad: ArrayLike, centre_m: ArrayLike, speed_m_s: ArrayLike,
                    radius_m: ArrayLike = LOITER_RADIUS_M) -> NDArray[np.float64]:
    """AUTO_RTL's command: onto the vector field ``chi = phi - pi/2 - atan((r - R) / R)`` of the
    bearing phi and distance r from ``centre_m`` (from far away the course points at the centre,
    on the circle along it, clockwise), steered with ``COURSE_GAIN_1_S`` over the circle's own
    turn rate ``-V / R``.  Positions complex (m), all broadcast."""
    radius = np.asarray(radius_m, dtype=float)
    offset = np.asarray(position_m) - np.asarray(centre_m)
    course_rad = np.angle(offset) - np.pi / 2 - np.arctan((np.abs(offset) - radius) / radius)
    error_rad = frames.wrap_pi(course_rad - np.asarray(heading_rad, dtype=float))
    return loiter_turn_rate(speed_m_s, radius) + COURSE_GAIN_1_S * error_rad
