"""The simulator's per-vehicle calibration (``vehicles.calibration``: lag (31), turn-rate gain and
bias, dead time, speed and its ramp from rest), in both engines: an all-default block is the
uncalibrated mission bit for bit, a vehicle's own lag is what a mission with that lag gives it,
and the compiled engine gives numpy's numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import simulator_kernel
from sitl.simulator import simulate
from tests.processes import REPO
from vehicle_agent.mission import MissionError, load_mission, with_overrides

DEFAULT = REPO / "missions" / "default.yaml"
ENGINES = ["numpy"] + ([] if simulator_kernel.engine_problem() else ["numba"])


def _mission(duration_s: float = 30.0, **overrides):
    return with_overrides(load_mission(DEFAULT), {"duration_s": duration_s, **overrides})


@pytest.mark.parametrize("engine", ENGINES)
def test_an_all_default_block_is_the_uncalibrated_mission_exactly(engine):
    plain = _mission()
    defaults = [{"sysid": k, "steering_tau_s": plain.vehicles.steering_tau_s, "turn_rate_gain": 1.0,
                 "turn_rate_bias_rad_s": 0.0, "dead_time_s": 0.0, "speed_m_s": plain.vehicles.speed_m_s,
                 "speed_ramp_tau_s": 0.0} for k in (1, 2, 3)]
    blocked = with_overrides(plain, {"vehicles.calibration": defaults})
    empty_entries = with_overrides(plain, {"vehicles.calibration": [{"sysid": 2}]})
    a, b, c = simulate([plain, blocked, empty_entries], engine=engine)
    assert a.J == b.J == c.J
    assert np.array_equal(a.position_m, b.position_m) and np.array_equal(a.position_m, c.position_m)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_vehicles_own_lag_and_speed_are_those_of_a_mission_of_one_with_them(engine):
    """N = 1 (no team to interact with): a calibrated vehicle flies as the mission whose
    vehicles.steering_tau_s and speed_m_s are its values, to rounding."""
    one = _mission(vehicles={"initial": [{"position_m": [0.0, 0.0], "heading_rad": 0.0}], "speed_m_s": 1.0,
                             "steering_tau_s": 1.0}, control={"law": "beacon"})
    for tau_s, speed_m_s in ((0.3, 1.0), (2.5, 1.4), (0.0, 0.8)):
        calibrated = with_overrides(one, {"vehicles.calibration": [{"sysid": 1, "steering_tau_s": tau_s,
                                                                     "speed_m_s": speed_m_s}]})
        # the agent's law still runs at the mission's nominal speed: give the reference that too
        reference = with_overrides(one, {"vehicles.steering_tau_s": tau_s})
        a, b = simulate([calibrated, reference], engine=engine)
        if speed_m_s == 1.0:
            assert a.J == pytest.approx(b.J, rel=1e-12)
            assert np.allclose(a.position_m, b.position_m, atol=1e-9)
        else:
            assert a.J != b.J  # the flown speed moves it
    taus = with_overrides(_mission(), {"vehicles.calibration": [{"sysid": 1, "steering_tau_s": 0.2},
                                                                 {"sysid": 3, "steering_tau_s": 3.0}]})
    (result,) = simulate([taus], engine=engine)
    assert math.isfinite(result.J) and result.J != simulate([_mission()], engine=engine)[0].J


@pytest.mark.parametrize("engine", ENGINES)
def test_gain_dead_time_and_bias_act_on_the_command_as_written(engine):
    """A vehicle of N = 1 with gain 2 turns as one whose law's command is doubled: compare its
    turn rate with the lag (31) driven by 2 u(t - d) + b, u the recorded command."""
    one = _mission(20.0, vehicles={"initial": [{"position_m": [0.0, 0.0], "heading_rad": 0.0}], "steering_tau_s": 0.5},
                   control={"law": "beacon", "rate_hz": 0})
    d_s, gain, bias = 0.3, 2.0, 0.01
    calibrated = with_overrides(one, {"vehicles.calibration": [{"sysid": 1, "turn_rate_gain": gain,
                                                                 "dead_time_s": d_s, "turn_rate_bias_rad_s": bias}]})
    (result,) = simulate([calibrated], engine=engine, record_period_s=0.01)
    u = result.command_rad_s[:, 0]
    steps = round(d_s / one.dt_s)
    drive = gain * np.concatenate([np.zeros(steps), u[:-steps]]) + bias
    omega = np.zeros_like(u)
    decay = math.exp(-one.dt_s / 0.5)
    for k in range(len(u) - 1):
        omega[k + 1] = drive[k] + (omega[k] - drive[k]) * decay
    assert np.allclose(result.turn_rate_rad_s[:, 0], omega, atol=1e-12)


def test_the_speed_ramp_starts_from_rest():
    one = _mission(10.0, vehicles={"initial": [{"position_m": [0.0, 0.0], "heading_rad": 0.0}], "speed_m_s": 2.0,
                                   "steering_tau_s": 0.0}, control={"law": "beacon", "K": 1e-9, "omega0": 1e-9, "Ks": 0.0,
                                                                    "alpha": 1e-9})
    ramped = with_overrides(one, {"vehicles.calibration": [{"sysid": 1, "speed_ramp_tau_s": 1.0}]})
    (result,) = simulate([ramped], record_period_s=0.01)
    x = result.position_m[:, 0].real
    t = result.time_s
    expected = 2.0 * (t - 1.0 * (1.0 - np.exp(-t)))  # the ramp's integral, straight ahead
    assert np.allclose(x, expected, atol=2e-3)


@pytest.mark.skipif(len(ENGINES) < 2, reason="numba engine not available")
def test_numba_gives_numpys_numbers_with_calibrations():
    base = _mission(40.0)
    missions = [with_overrides(base, {"vehicles.calibration": block}) for block in (
        [{"sysid": 1, "steering_tau_s": 0.8, "turn_rate_gain": 0.9, "dead_time_s": 0.12, "speed_m_s": 1.1,
          "speed_ramp_tau_s": 0.7}],
        [{"sysid": 2, "turn_rate_bias_rad_s": -0.01}, {"sysid": 3, "dead_time_s": 0.5, "steering_tau_s": 0.0}],
        [],
    )]
    fast = simulate(missions, engine="numba")
    slow = simulate(missions, engine="numpy")
    for a, b in zip(fast, slow):
        assert a.J == b.J
        assert np.array_equal(a.position_m, b.position_m)


@pytest.mark.parametrize("block, problem", [
    ([{"sysid": 4}], "vehicles.calibration[0].sysid: is 4, the team has vehicles 1..3"),
    ([{"sysid": 1}, {"sysid": 1}], "vehicles.calibration[1].sysid: vehicle 1 is calibrated twice"),
    ([{"sysid": 1, "turn_rate_gain": 0}], "vehicles.calibration[0].turn_rate_gain: must be > 0"),
    ([{"sysid": 1, "dead_time_s": -0.1}], "vehicles.calibration[0].dead_time_s: must be >= 0"),
    ([{"sysid": 1, "tau": 1}], "vehicles.calibration[0].tau: unknown key"),
])
def test_a_bad_block_is_one_line_naming_the_key(block, problem):
    with pytest.raises(MissionError) as error:
        with_overrides(_mission(), {"vehicles.calibration": block})
    assert problem in str(error.value) and "\n" not in str(error.value)
