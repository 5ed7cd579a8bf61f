"""The turn-response fit (``sitl.response_fit``: the bench's steps and a mission's commands) recovers a known first-order lag.

The data are not made with the fit's own closed form: a first-order lag with dead time, eq. (31) of
*Target Tracking Control with Limited Communication and Steering Dynamics* with a gain,
``tau * d(omega)/dt = K u(t - d) - omega``, is integrated with explicit Euler at 1 ms, the heading
integrated from it, sampled at 50 Hz with white noise, as the bench records ATTITUDE.yaw.
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl.response_fit import fit_first_order

SWITCH_S = np.array([8.0, 16.0, 24.0, 32.0, 40.0, 48.0])
LEVELS_RAD_S = np.array([0.2, -0.2, 0.0, -0.2, 0.2, 0.0])


def _heading_record(gain: float, tau_s: float, dead_time_s: float, noise_rad: float, seed: int):
    dt = 1e-3
    t = np.arange(0.0, 56.0, dt)
    index = np.searchsorted(SWITCH_S, t - dead_time_s, side="right")
    command = np.concatenate([[0.0], LEVELS_RAD_S])[index]
    omega = np.zeros_like(t)
    for i in range(1, len(t)):
        omega[i] = omega[i - 1] + dt * (gain * command[i - 1] - omega[i - 1]) / tau_s
    heading = 0.4 + np.cumsum(omega) * dt
    sample = slice(None, None, 20)  # 50 Hz
    rng = np.random.default_rng(seed)
    return t[sample], heading[sample] + rng.normal(0.0, noise_rad, len(t[sample]))


@pytest.mark.parametrize("gain, tau_s, dead_time_s", [(1.0, 0.15, 0.04), (0.93, 0.6, 0.12), (1.25, 1.5, 0.0)])
def test_fit_recovers_gain_tau_and_dead_time(gain, tau_s, dead_time_s):
    t, heading = _heading_record(gain, tau_s, dead_time_s, noise_rad=0.001, seed=3)
    fit = fit_first_order(t, heading, SWITCH_S, LEVELS_RAD_S, half_window_samples=5)
    assert fit.gain == pytest.approx(gain, rel=0.02)
    assert fit.tau_s == pytest.approx(tau_s, rel=0.05, abs=0.01)
    assert fit.dead_time_s == pytest.approx(dead_time_s, abs=0.02)
    assert abs(fit.bias_rad_s) < 0.002
    assert len(fit.tau_per_step_s) == 6
    assert all(x == pytest.approx(tau_s, rel=0.25, abs=0.03) for x in fit.tau_per_step_s)


def test_tau_sigma_covers_the_truth_and_rms_is_the_noise():
    """Over 5 noisy records (0.004 rad heading noise), tau is within 3 sigma of the truth, and the
    RMS residual is the noise of a central difference over +-5 samples at 50 Hz: 0.004 * sqrt(2) / 0.2 s."""
    for seed in range(5):
        t, heading = _heading_record(1.0, 0.4, 0.08, noise_rad=0.004, seed=seed)
        fit = fit_first_order(t, heading, SWITCH_S, LEVELS_RAD_S, half_window_samples=5)
        assert abs(fit.tau_s - 0.4) < 3 * fit.tau_sigma_s + 1e-3
        assert 0.0 < fit.tau_sigma_s < 0.1
        assert fit.rms_rad_s == pytest.approx(0.004 * np.sqrt(2) / 0.2, rel=0.15)


def test_too_short_a_record_is_refused():
    t, heading = _heading_record(1.0, 0.4, 0.0, noise_rad=0.0, seed=0)
    with pytest.raises(ValueError, match="too few samples"):
        fit_first_order(t[:10], heading[:10], SWITCH_S, LEVELS_RAD_S)


def _mission_record(gain: float, tau_s: float, dead_time_s: float, bias: float, noise_rad: float, seed: int):
    """A smooth law-like command at 20 Hz ticks over 60 s, the lag integrated by explicit Euler at
    1 ms (not the fit's closed form), the heading sampled at 10 Hz with noise."""
    rng = np.random.default_rng(seed)
    ticks = np.arange(0.0, 60.0, 0.05)
    command = 0.3 * np.sin(2 * np.pi * ticks / 17.0) + 0.15 * np.sin(2 * np.pi * ticks / 5.3 + 1.0)
    dt = 1e-3
    t = np.arange(0.0, 60.0, dt)
    index = np.searchsorted(ticks, t - dead_time_s, side="right") - 1
    u = np.where(index >= 0, command[np.clip(index, 0, None)], 0.0)
    omega = np.zeros_like(t)
    for i in range(len(t) - 1):
        omega[i + 1] = omega[i] + dt * (gain * u[i] + bias - omega[i]) / tau_s
    heading = np.concatenate([[0.0], np.cumsum(omega[:-1] * dt)])
    samples = np.arange(0, len(t), 100)
    return ticks, command, t[samples], heading[samples] + noise_rad * rng.standard_normal(len(samples))


@pytest.mark.parametrize("gain, tau_s, dead_time_s, bias", [(1.0, 0.8, 0.0, 0.0), (0.85, 1.45, 0.2, 0.01),
                                                             (1.1, 0.3, 0.1, -0.005)])
def test_a_missions_commands_give_back_the_lag_gain_dead_time_and_bias(gain, tau_s, dead_time_s, bias):
    from sitl.response_fit import fit_ticked_commands

    ticks, command, t, heading = _mission_record(gain, tau_s, dead_time_s, bias, 0.002, 0)
    fit = fit_ticked_commands(ticks, command, t, heading)
    assert fit.tau_s == pytest.approx(tau_s, rel=0.06, abs=0.03)
    assert fit.gain == pytest.approx(gain, rel=0.02)
    assert fit.dead_time_s == pytest.approx(dead_time_s, abs=0.03)
    assert fit.bias_rad_s == pytest.approx(bias, abs=2e-3)
    assert fit.rms_rad_s < 0.2 * fit.rate_rms_rad_s


def test_too_few_valid_samples_is_a_one_line_error():
    from sitl.response_fit import fit_ticked_commands

    ticks, command, t, heading = _mission_record(1.0, 0.5, 0.0, 0.0, 0.0, 0)
    with pytest.raises(ValueError, match="too few samples"):
        fit_ticked_commands(ticks, command, t, heading, valid=t < 1.5)
