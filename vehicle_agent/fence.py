"""The soft fence: the agent never steers out of the mission's circle (``safety.fence``).

The laws of *Target Tracking Control with Limited Communication and Steering Dynamics* chase the
target wherever it goes.  With ``safety.fence: {radius_m: R, margin_m: m}``, a vehicle farther than
``R - m`` from home (the mission frame's origin) that is moving away from home (its heading within
90 degrees of the bearing from home) does not fly the law's command: it turns toward home, the
shorter way, at ``2 V / m`` (rad/s; a turn radius of ``m / 2``), and keeps turning until it heads
home (within ``HOME_CONE_RAD``, 60 degrees, of the bearing to home).  Heading straight out at
``R - m``, it then goes about ``m / 2`` further out (the far side of its turning circle,
``hypot(R - m, m / 2) + m / 2`` from home, plus about ``V tau`` for the steering lag (31) of its
turn rate) before it heads back in.  Then the law steers again: the team keeps tracking from the
boundary.  (Releasing it as soon as it no longer moved away let a real quad's lagging course creep
out: turn after turn, each released with the velocity still pointing out, a PX4 SIH quad went
9.7 m beyond R - m with m = 10 m; ``tests/autopilots/test_fence_real.py``.)

The agent (:func:`fence_turn_rate_one`, each control tick) and the in-process simulator
(:func:`fence_turn_rate`, vectorised) apply the same rule to the law's command, so that ``sim`` and
a mission's stack still fly the same thing on fenced missions.  The autopilot's own fence, set from
the same section (``vehicle_agent.profiles.autopilot_fence``), lies further out: it fires only if
this one failed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Once turning back, the fence turns until the heading is within this of the bearing to home (rad).
HOME_CONE_RAD = math.radians(60.0)
_HOME_COS = math.cos(HOME_CONE_RAD)


def fence_turn_rate_rad_s(speed_m_s: ArrayLike, margin_m: ArrayLike) -> NDArray[np.float64]:
    """The fence's turn rate, ``2 V / m`` (rad/s): a turn radius of half the margin."""
    return 2.0 * np.asarray(speed_m_s, dtype=float) / np.asarray(margin_m, dtype=float)


def fence_turn_rate(command_rad_s: ArrayLike, position_m: ArrayLike, heading_rad: ArrayLike, radius_m: ArrayLike,
                    margin_m: ArrayLike, speed_m_s: ArrayLike,
                    was_active: ArrayLike = False) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The command after the fence, and where the fence overrode it (both of the broadcast shape).

    ``command_rad_s``: the law's (rad/s, left positive); ``position_m`` complex (m, mission frame);
    ``heading_rad``; ``radius_m``, ``margin_m`` (m; ``radius_m`` inf: no fence, the command
    unchanged bit for bit); ``speed_m_s``; ``was_active``: where the fence had the vehicle at the
    previous tick (it keeps it until it heads home).  All broadcast together."""
    position = np.asarray(position_m)
    heading = np.asarray(heading_rad, dtype=float)
    away_rad = np.angle(position)  # the bearing from home
    outward = np.cos(heading - away_rad)  # 1: straight away from home, -1: straight home
    active = (np.abs(position) > np.asarray(radius_m) - np.asarray(margin_m)) & (
        (outward > 0.0) | (np.asarray(was_active, dtype=bool) & (outward > -_HOME_COS)))
    toward_home = np.remainder(away_rad + np.pi - heading + np.pi, 2.0 * np.pi) - np.pi  # wrapped to [-pi, pi)
    rate = np.copysign(fence_turn_rate_rad_s(speed_m_s, margin_m), toward_home)
    return np.where(active, rate, np.asarray(command_rad_s, dtype=float)), active


def fence_turn_rate_one(command_rad_s: float, position_m: complex, heading_rad: float, radius_m: float,
                        margin_m: float, speed_m_s: float, was_active: bool = False) -> tuple[float, bool]:
    """:func:`fence_turn_rate` for one vehicle in plain floats (the agent's control tick)."""
    away_rad = math.atan2(position_m.imag, position_m.real)
    outward = math.cos(heading_rad - away_rad)
    if not (abs(position_m) > radius_m - margin_m and (outward > 0.0 or (was_active and outward > -_HOME_COS))):
        return command_rad_s, False
    toward_home = (away_rad + math.pi - heading_rad + math.pi) % (2.0 * math.pi) - math.pi
    return math.copysign(2.0 * speed_m_s / margin_m, toward_home), True
