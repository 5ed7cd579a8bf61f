"""The turn-response bench's fit (bench/first_order_fit.py) recovers a known first-order lag.

The data are not made with the fit's own closed form: a first-order lag with dead time, eq. (31) of
*Target Tracking Control with Limited Communication and Steering Dynamics* with a gain,
``tau * d(omega)/dt = K u(t - d) - omega``, is integrated with explicit Euler at 1 ms, the heading
integrated from it, sampled at 50 Hz with white noise, as the bench records ATTITUDE.yaw.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from first_order_fit import fit_first_order  # noqa: E402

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
