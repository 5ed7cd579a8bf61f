"""Frame conversions, in one place: mission frame <-> MAVLink NED, local <-> global.

Mission frame (the paper's): x east, y north, metres; heading ``theta`` counter-clockwise
from east; turn rate ``u > 0`` turns left.

MAVLink local frame: NED, x north, y east, z down; yaw clockwise from north; yaw rate
positive turning right.  Hence ``north = y``, ``east = x``, ``yaw = pi/2 - theta`` and
``yaw_rate = -u``.

Global positions use a flat-earth (local tangent plane) approximation about the mission's
home, with the WGS-84 radii of curvature at the home latitude.  At mission scale (a few km)
its error is far below GNSS noise: about 1 mm at 1 km from home, growing with the square of
the distance.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


def wrap_pi(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap an angle to [-pi, pi)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def heading_to_yaw(heading_rad: ArrayLike) -> NDArray[np.float64]:
    """Mission heading (CCW from east) -> MAVLink yaw (CW from north), wrapped to [-pi, pi)."""
    return wrap_pi(np.pi / 2.0 - np.asarray(heading_rad, dtype=float))


def yaw_to_heading(yaw_rad: ArrayLike) -> NDArray[np.float64]:
    """MAVLink yaw (CW from north) -> mission heading (CCW from east), wrapped to [-pi, pi)."""
    return wrap_pi(np.pi / 2.0 - np.asarray(yaw_rad, dtype=float))


def turn_rate_to_yaw_rate(turn_rate_rad_s: ArrayLike) -> NDArray[np.float64]:
    """Mission turn rate (left positive) -> MAVLink yaw rate (right positive)."""
    return -np.asarray(turn_rate_rad_s, dtype=float)


def yaw_rate_to_turn_rate(yaw_rate_rad_s: ArrayLike) -> NDArray[np.float64]:
    """MAVLink yaw rate (right positive) -> mission turn rate (left positive)."""
    return -np.asarray(yaw_rate_rad_s, dtype=float)


# One value in plain Python floats (same formulas, the same results bit for bit; the tests check):
# what an agent converts every control tick, where a scalar call of the numpy forms above costs
# several microseconds hot and tens after the loop's sleep.


def wrap_pi_one(angle_rad: float) -> float:
    """:func:`wrap_pi` of one float."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def heading_to_yaw_one(heading_rad: float) -> float:
    """:func:`heading_to_yaw` of one float."""
    return wrap_pi_one(math.pi / 2.0 - heading_rad)


def yaw_to_heading_one(yaw_rad: float) -> float:
    """:func:`yaw_to_heading` of one float."""
    return wrap_pi_one(math.pi / 2.0 - yaw_rad)


def turn_rate_to_yaw_rate_one(turn_rate_rad_s: float) -> float:
    """:func:`turn_rate_to_yaw_rate` of one float."""
    return -float(turn_rate_rad_s)


def yaw_rate_to_turn_rate_one(yaw_rate_rad_s: float) -> float:
    """:func:`yaw_rate_to_turn_rate` of one float."""
    return -float(yaw_rate_rad_s)


def ned_to_mission_one(north_m: float, east_m: float) -> complex:
    """:func:`ned_to_mission` of one ``(north, east)`` pair (metres): ``east + i north``."""
    return complex(east_m, north_m)


@functools.lru_cache(maxsize=16)
def _home_scales_m(home_lat_deg: float) -> tuple[float, float, float]:
    """The constants of :func:`global_to_local` at a home latitude, as numpy computes them:
    (meridional radius, prime-vertical radius, cos(home latitude))."""
    meridional, prime_vertical = _radii_m(home_lat_deg)
    return meridional, prime_vertical, float(np.cos(np.radians(home_lat_deg)))


def global_to_local_one(lat_deg: float, lon_deg: float, home_lat_deg: float, home_lon_deg: float) -> complex:
    """:func:`global_to_local` of one fix (the home's constants computed once, by numpy; the
    rest in the same order of operations)."""
    meridional, prime_vertical, cos_home = _home_scales_m(home_lat_deg)
    north = math.radians(lat_deg - home_lat_deg) * meridional
    east = math.radians(lon_deg - home_lon_deg) * prime_vertical * cos_home
    return complex(east, north)


def mission_to_ned(position_m: ArrayLike) -> NDArray[np.float64]:
    """Complex mission position ``x + i y`` (...,) -> (..., 2) array ``[north, east]`` metres."""
    position = np.asarray(position_m)
    return np.stack([position.imag, position.real], axis=-1)


def ned_to_mission(north_east_m: ArrayLike) -> NDArray[np.complex128]:
    """(..., 2) ``[north, east]`` metres -> complex mission position ``east + i north``."""
    ne = np.asarray(north_east_m, dtype=float)
    return ne[..., 1] + 1j * ne[..., 0]


def _radii_m(lat_deg: float) -> tuple[float, float]:
    """Meridional and prime-vertical radii of curvature (m) at ``lat_deg``."""
    s = np.sin(np.radians(lat_deg))
    denom = 1.0 - WGS84_E2 * s * s
    prime_vertical = WGS84_A_M / np.sqrt(denom)
    meridional = WGS84_A_M * (1.0 - WGS84_E2) / denom**1.5
    return float(meridional), float(prime_vertical)


def local_to_global(
    position_m: ArrayLike, home_lat_deg: float, home_lon_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Complex mission position (metres from home) -> ``(lat_deg, lon_deg)`` (flat earth)."""
    position = np.asarray(position_m)
    meridional, prime_vertical = _radii_m(home_lat_deg)
    lat = home_lat_deg + np.degrees(position.imag / meridional)
    lon = home_lon_deg + np.degrees(
        position.real / (prime_vertical * np.cos(np.radians(home_lat_deg)))
    )
    return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)


def global_to_local(
    lat_deg: ArrayLike, lon_deg: ArrayLike, home_lat_deg: float, home_lon_deg: float
) -> NDArray[np.complex128]:
    """``(lat_deg, lon_deg)`` -> complex mission position (metres from home, flat earth)."""
    meridional, prime_vertical = _radii_m(home_lat_deg)
    north = np.radians(np.asarray(lat_deg, dtype=float) - home_lat_deg) * meridional
    east = (
        np.radians(np.asarray(lon_deg, dtype=float) - home_lon_deg)
        * prime_vertical
        * np.cos(np.radians(home_lat_deg))
    )
    return east + 1j * north
