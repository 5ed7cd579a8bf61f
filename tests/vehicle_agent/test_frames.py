"""Tests of vehicle_agent.frames: mission frame (x east, y north, heading CCW from east,
u > 0 left) <-> MAVLink NED (x north, y east, yaw CW from north, yaw rate > 0 right), and
local <-> global (flat earth about home, WGS-84 radii).  See shared/DESIGN.md, Conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent import frames

HOME_LAT, HOME_LON = 47.397742, 8.545594  # the paper missions' home


def _wrapped_difference(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------------------------------------
# Heading <-> yaw


@pytest.mark.parametrize(
    "heading, yaw",
    [
        (0.0, math.pi / 2),  # east
        (math.pi / 2, 0.0),  # north
        (math.pi, -math.pi / 2),  # west: yaw 3 pi/2 = -pi/2
        (-math.pi / 2, -math.pi),  # south: yaw pi, wrapped to [-pi, pi) -> -pi
        (math.pi / 4, math.pi / 4),  # north-east
        (-math.pi / 4, 3 * math.pi / 4),  # south-east
    ],
)
def test_heading_yaw_specific_values(heading, yaw):
    assert float(frames.heading_to_yaw(heading)) == pytest.approx(yaw, abs=1e-15)
    assert float(_wrapped_difference(frames.yaw_to_heading(yaw), heading)) == pytest.approx(0.0, abs=1e-15)


def test_heading_yaw_round_trip_both_ways():
    rng = np.random.default_rng(0)
    heading = rng.uniform(-10.0, 10.0, size=1000)  # also outside [-pi, pi)
    yaw = rng.uniform(-10.0, 10.0, size=1000)
    np.testing.assert_allclose(
        _wrapped_difference(frames.yaw_to_heading(frames.heading_to_yaw(heading)), heading), 0.0, atol=1e-13
    )
    np.testing.assert_allclose(
        _wrapped_difference(frames.heading_to_yaw(frames.yaw_to_heading(yaw)), yaw), 0.0, atol=1e-13
    )
    # Wrapped to [-pi, pi).
    out = frames.heading_to_yaw(heading)
    assert np.all((out >= -np.pi) & (out < np.pi))


def test_yaw_points_the_velocity_the_heading_does():
    # A unit velocity exp(i theta) in the mission frame is (cos yaw, sin yaw) in [north, east].
    rng = np.random.default_rng(1)
    heading = rng.uniform(-np.pi, np.pi, size=200)
    ned = frames.mission_to_ned(np.exp(1j * heading))
    yaw = frames.heading_to_yaw(heading)
    np.testing.assert_allclose(ned[:, 0], np.cos(yaw), atol=1e-15)
    np.testing.assert_allclose(ned[:, 1], np.sin(yaw), atol=1e-15)


def test_wrap_pi_range():
    x = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0])
    w = frames.wrap_pi(x)
    assert np.all((w >= -np.pi) & (w < np.pi))
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-14)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-14)


# ---------------------------------------------------------------------------------------------
# Turn rate <-> yaw rate


def test_left_turn_is_negative_yaw_rate():
    assert float(frames.turn_rate_to_yaw_rate(0.3)) == -0.3  # left turn: yaw decreases
    assert float(frames.turn_rate_to_yaw_rate(-0.2)) == 0.2  # right turn: yaw increases
    assert float(frames.yaw_rate_to_turn_rate(0.4)) == -0.4
    rng = np.random.default_rng(2)
    u = rng.normal(size=100)
    np.testing.assert_array_equal(frames.yaw_rate_to_turn_rate(frames.turn_rate_to_yaw_rate(u)), u)


def test_yaw_rate_is_derivative_of_converted_yaw():
    # d(yaw)/dt of heading theta(t) = theta0 + u t equals turn_rate_to_yaw_rate(u).
    dt = 1e-6
    for theta0, u in [(0.1, 0.5), (1.0, -0.3), (-2.0, 0.05)]:
        yaw0 = frames.heading_to_yaw(theta0)
        yaw1 = frames.heading_to_yaw(theta0 + u * dt)
        rate = float(_wrapped_difference(yaw1, yaw0)) / dt
        assert rate == pytest.approx(float(frames.turn_rate_to_yaw_rate(u)), rel=1e-6)


# ---------------------------------------------------------------------------------------------
# Mission position <-> NED


def test_mission_to_ned_axes():
    # North = y, east = x.
    np.testing.assert_array_equal(frames.mission_to_ned(3.0 + 4.0j), [4.0, 3.0])
    np.testing.assert_array_equal(frames.mission_to_ned(1.0 + 0.0j), [0.0, 1.0])  # east
    np.testing.assert_array_equal(frames.mission_to_ned(0.0 + 1.0j), [1.0, 0.0])  # north
    assert complex(frames.ned_to_mission([4.0, 3.0])) == 3.0 + 4.0j


def test_mission_ned_round_trip_shapes():
    rng = np.random.default_rng(3)
    p = rng.normal(size=(5, 7)) * 100 + 1j * rng.normal(size=(5, 7)) * 100
    ned = frames.mission_to_ned(p)
    assert ned.shape == (5, 7, 2)
    np.testing.assert_array_equal(frames.ned_to_mission(ned), p)
    ne = rng.normal(size=(9, 2))
    np.testing.assert_array_equal(frames.mission_to_ned(frames.ned_to_mission(ne)), ne)


# ---------------------------------------------------------------------------------------------
# Local <-> global


def test_home_maps_to_origin():
    lat, lon = frames.local_to_global(0.0 + 0.0j, HOME_LAT, HOME_LON)
    assert float(lat) == HOME_LAT and float(lon) == HOME_LON
    assert complex(frames.global_to_local(HOME_LAT, HOME_LON, HOME_LAT, HOME_LON)) == 0j


@pytest.mark.parametrize("home_lat", [HOME_LAT, 0.0, -33.9, 70.0])
def test_local_global_round_trip_5km(home_lat):
    # Round trip well below 1 mm at 5 km from home, all bearings.
    bearing = np.linspace(0, 2 * np.pi, 37)
    p = 5000.0 * np.exp(1j * bearing)
    lat, lon = frames.local_to_global(p, home_lat, HOME_LON)
    back = frames.global_to_local(lat, lon, home_lat, HOME_LON)
    assert np.max(np.abs(back - p)) < 1e-3
    lat2, lon2 = frames.local_to_global(back, home_lat, HOME_LON)
    np.testing.assert_allclose(lat2, lat, rtol=0, atol=1e-10)
    np.testing.assert_allclose(lon2, lon, rtol=0, atol=1e-10)


def test_north_is_latitude_east_is_longitude():
    lat, lon = frames.local_to_global(0.0 + 1000.0j, HOME_LAT, HOME_LON)  # 1 km north
    assert float(lat) > HOME_LAT and float(lon) == HOME_LON
    lat, lon = frames.local_to_global(1000.0 + 0.0j, HOME_LAT, HOME_LON)  # 1 km east
    assert float(lon) > HOME_LON and float(lat) == HOME_LAT
    lat, lon = frames.local_to_global(-1000.0 - 1000.0j, HOME_LAT, HOME_LON)  # south-west
    assert float(lat) < HOME_LAT and float(lon) < HOME_LON


def _meridian_degree_m(lat_deg):
    """WGS-84 length of one degree of latitude (standard series, ~cm accuracy)."""
    phi = math.radians(lat_deg)
    return 111132.954 - 559.822 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)


def _parallel_degree_m(lat_deg):
    """WGS-84 length of one degree of longitude (standard series, ~cm accuracy)."""
    phi = math.radians(lat_deg)
    return 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi) + 0.118 * math.cos(5 * phi)


@pytest.mark.parametrize("lat", [0.0, 30.0, 47.4, HOME_LAT, -60.0])
def test_degree_lengths_match_wgs84(lat):
    # Flat earth about home: a small offset scales with the local radii of curvature, so
    # (offset for 1e-3 deg) * 1000 is the local length of a degree.  Tolerance 1 m.
    north = frames.global_to_local(lat + 1e-3, HOME_LON, lat, HOME_LON)
    east = frames.global_to_local(lat, HOME_LON + 1e-3, lat, HOME_LON)
    assert north.real == pytest.approx(0.0, abs=1e-9)
    assert east.imag == pytest.approx(0.0, abs=1e-9)
    assert north.imag * 1000 == pytest.approx(_meridian_degree_m(lat), abs=1.0)
    assert east.real * 1000 == pytest.approx(_parallel_degree_m(lat), abs=1.0)


def test_one_degree_of_latitude_at_equator_is_about_111_km():
    north = frames.global_to_local(1.0, 0.0, 0.0, 0.0).imag
    assert north == pytest.approx(110574.3, abs=1.0)  # WGS-84 meridian degree at 0 deg
    assert 110e3 < north < 112e3
    east = frames.global_to_local(0.0, 1.0, 0.0, 0.0).real
    # Equatorial degree of longitude = a * pi / 180.
    assert east == pytest.approx(6378137.0 * math.pi / 180, rel=1e-12)


def test_one_value_conversions_equal_the_array_forms_bit_for_bit():
    # The agent's per-tick conversions in plain floats must be the numpy forms' results exactly.
    rng = np.random.default_rng(5)
    values = [0.0, -0.0, math.pi, -math.pi, math.pi / 2, 3 * math.pi, -7.5, 1e-17, 2 * math.pi]
    values += rng.uniform(-20.0, 20.0, size=200).tolist()
    for x in values:
        assert frames.wrap_pi_one(x) == float(frames.wrap_pi(x))
        assert frames.heading_to_yaw_one(x) == float(frames.heading_to_yaw(x))
        assert frames.yaw_to_heading_one(x) == float(frames.yaw_to_heading(x))
        assert frames.turn_rate_to_yaw_rate_one(x) == float(frames.turn_rate_to_yaw_rate(x))
        assert frames.yaw_rate_to_turn_rate_one(x) == float(frames.yaw_rate_to_turn_rate(x))
        assert frames.ned_to_mission_one(x, 2.0 * x) == complex(frames.ned_to_mission([x, 2.0 * x]))


def test_one_fix_to_local_equals_the_array_form_bit_for_bit():
    # The logger converts every GLOBAL_POSITION_INT (10 Hz a vehicle) with the one-fix form.
    rng = np.random.default_rng(7)
    for home_lat, home_lon in [(47.397742, 8.545594), (-35.363261, 149.165230), (0.0, 0.0), (64.1, -21.9)]:
        lats = home_lat + rng.uniform(-0.02, 0.02, size=300)
        lons = home_lon + rng.uniform(-0.02, 0.02, size=300)
        for lat_e7, lon_e7 in zip(np.round(lats * 1e7).astype(int), np.round(lons * 1e7).astype(int)):
            lat, lon = int(lat_e7) / 1e7, int(lon_e7) / 1e7
            one = frames.global_to_local_one(lat, lon, home_lat, home_lon)
            array = complex(frames.global_to_local(lat, lon, home_lat, home_lon))
            assert (one.real, one.imag) == (array.real, array.imag)
