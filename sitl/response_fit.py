"""Fit a first-order lag with dead time to a measured turn-rate response: to the steps of
``bench/autopilot_turn_response.py`` (:func:`fit_first_order`) and to a mission's own commands
(:func:`fit_ticked_commands`, which ``gcs.calibration`` uses on a flight's tlog).

The paper's steering dynamics, eq. (31) of *Target Tracking Control with Limited Communication and
Steering Dynamics*, are a first-order lag ``tau * d(omega)/dt = u - omega`` between the commanded
turn rate ``u`` and the flown one ``omega``. Real autopilots add a gain ``K`` (they fly K u, not
u) and a dead time ``d``, so the model fitted here is

    tau * d(omega)/dt = K * u(t - d) - omega,      measured rate = omega + b

with ``u`` piecewise constant (the bench's steps, or a mission's control ticks) and ``b`` a
constant rate offset.

The measured rate is never differentiated from noisy samples point by point: it is the central
difference of the unwrapped heading over ``2 h`` (``h`` a few samples), and the model is put
through the *same* operator (the difference of its closed-form integral), so the window's
smoothing does not bias ``tau``. ``K`` and ``b`` enter linearly (least squares for each
``(tau, d)``); ``tau`` and ``d`` come from a grid refined twice. Only numpy.

On a mission the command changes at every control tick (thousands of switches): there the
model's turn rate and heading are carried tick to tick by the exact recursion of (31) for a
command held over a tick (all ``tau`` of the grid at once), and the heading at any sample time
``t - d`` is the closed form from the tick before it; ``d`` only moves where it is read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Fit:
    """A fitted response. Rates in rad/s, times in s."""

    gain: float
    tau_s: float
    dead_time_s: float
    bias_rad_s: float
    rms_rad_s: float
    #: 1-sigma of tau from the fit's curvature, widened for the residuals' autocorrelation.
    tau_sigma_s: float
    samples: int
    #: tau fitted on each transition alone (the model's history kept), in step order.
    tau_per_step_s: tuple[float, ...] = field(default=())


def heading_integral(t_s: NDArray[np.float64], switch_s: NDArray[np.float64], levels: NDArray[np.float64],
                     tau_s: float, dead_time_s: float) -> NDArray[np.float64]:
    """Integral of the unit-gain first-order response to piecewise-constant ``levels``.

    ``levels[k]`` is commanded from ``switch_s[k]`` on (0 before ``switch_s[0]``), the response
    starts at rest; returns ``int_{-inf}^{t} omega`` (rad) at each ``t_s`` (n,), where
    ``omega`` answers ``u(t - dead_time_s)`` with time constant ``tau_s``.
    """
    steps = np.diff(np.concatenate([[0.0], levels]))
    s = t_s[:, None] - (switch_s[None, :] + dead_time_s)
    sp = np.maximum(s, 0.0)
    return (steps[None, :] * (sp - tau_s * (1.0 - np.exp(-sp / tau_s)))).sum(axis=1)


def model_rate(t_s: NDArray[np.float64], switch_s: NDArray[np.float64], levels: NDArray[np.float64],
               tau_s: float, dead_time_s: float, half_window_samples: int) -> NDArray[np.float64]:
    """The unit-gain model seen through the same central difference as the measurement, (n,)
    rad/s, NaN at the ends where the window does not fit."""
    integral = heading_integral(t_s, switch_s, levels, tau_s, dead_time_s)
    return central_difference(t_s, integral, half_window_samples)


def central_difference(t_s: NDArray[np.float64], value: NDArray[np.float64],
                       half_window_samples: int) -> NDArray[np.float64]:
    """``(value[i+h] - value[i-h]) / (t[i+h] - t[i-h])`` (n,), NaN for the first and last ``h`` and
    where the two ends share a time stamp."""
    h = half_window_samples
    out = np.full(len(t_s), np.nan)
    if len(t_s) > 2 * h:
        span = t_s[2 * h:] - t_s[:-2 * h]
        out[h:-h] = np.where(span > 0, value[2 * h:] - value[:-2 * h], np.nan) / np.where(span > 0, span, 1.0)
    return out


def _grid_fit(t_s, rate, mask, switch_s, levels, h, taus, deads):
    """Best ``(rss, tau, d, K, b)`` over the grid ``taus`` x ``deads`` (vectorised over tau);
    the model is evaluated only at the window ends of the masked samples."""
    taus = np.asarray(taus, dtype=float)[:, None, None]
    steps = np.diff(np.concatenate([[0.0], levels]))
    index = np.flatnonzero(mask)
    t_plus, t_minus = t_s[index + h], t_s[index - h]
    ends = np.concatenate([t_plus, t_minus])
    y = rate[mask]
    best = (np.inf, 0.0, 0.0, 0.0, 0.0)
    for d in deads:
        sp = np.maximum(ends[:, None] - (switch_s[None, :] + d), 0.0)[None]              # (1, 2n, m)
        integral = (steps * (sp - taus * (1.0 - np.exp(-sp / taus)))).sum(axis=2)          # (T, 2n)
        x = (integral[:, :len(index)] - integral[:, len(index):]) / (t_plus - t_minus)    # (T, n)
        rss, i, k, b = _gain_and_bias(x, y)
        if rss < best[0]:
            best = (rss, float(taus[i, 0, 0]), float(d), k, b)
    return best


def _gain_and_bias(x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[float, int, float, float]:
    """The least-squares ``y ~ K x[i] + b`` of each unit-gain model ``x[i]`` (T, n) and the best
    one: ``(rss, i, K, b)``."""
    ym = y.mean()
    xm = x.mean(axis=1)
    xc = x - xm[:, None]
    sxx = (xc ** 2).sum(axis=1)
    k = np.where(sxx > 0, (xc @ (y - ym)) / np.where(sxx > 0, sxx, 1.0), 0.0)
    b = ym - k * xm
    rss = ((y[None, :] - (k[:, None] * x + b[:, None])) ** 2).sum(axis=1)
    i = int(np.argmin(rss))
    return float(rss[i]), i, float(k[i]), float(b[i])


def fit_first_order(t_s: ArrayLike, heading_rad: ArrayLike, switch_s: ArrayLike, levels: ArrayLike,
                    half_window_samples: int = 3, max_dead_time_s: float = 1.5,
                    min_dead_time_s: float = -0.2, dead_time_s: float | None = None) -> Fit:
    """Fit ``K, tau, d, b`` to a heading record.

    ``t_s`` (n,) sample times and ``heading_rad`` (n,) the heading, counter-clockwise positive
    (unwrapped here); ``switch_s`` (m,) the times the commanded rate changed to ``levels`` (m,)
    rad/s, on the same clock. Only samples from ``switch_s[0] - 1 s`` on are fitted. The dead time
    may come out negative down to ``min_dead_time_s``: physically it cannot, so a negative one says
    the two clocks disagree (the bench maps the autopilot's onto its own). ``dead_time_s`` given
    fixes it (0: eq. (31) as the paper writes it, a pure lag).
    """
    t = np.asarray(t_s, dtype=float)
    heading = np.unwrap(np.asarray(heading_rad, dtype=float))
    switch = np.asarray(switch_s, dtype=float)
    lv = np.asarray(levels, dtype=float)
    h = half_window_samples
    rate = central_difference(t, heading, h)
    mask = np.isfinite(rate) & (t >= switch[0] - 1.0)
    if mask.sum() < 20:
        raise ValueError(f"too few samples to fit ({int(mask.sum())})")

    taus = np.geomspace(0.02, 8.0, 40)
    if dead_time_s is not None:
        min_dead_time_s = max_dead_time_s = dead_time_s
    deads = np.arange(min_dead_time_s, max_dead_time_s + 1e-9, 0.05) if dead_time_s is None else np.array([dead_time_s])
    rss, tau, d, k, b = _grid_fit(t, rate, mask, switch, lv, h, taus, deads)
    for span_tau, span_d, n in ((1.25, 0.06, 15), (1.04, 0.012, 13)):
        taus = np.geomspace(tau / span_tau, tau * span_tau, n)
        deads = np.clip(np.linspace(d - span_d, d + span_d, n), min_dead_time_s, max_dead_time_s)
        rss, tau, d, k, b = _grid_fit(t, rate, mask, switch, lv, h, taus, np.unique(deads))

    residual = rate[mask] - (k * model_rate(t, switch, lv, tau, d, h)[mask] + b)
    n = int(mask.sum())
    rms = float(np.sqrt(np.mean(residual ** 2)))
    tau_sigma = _tau_sigma(t, rate, mask, switch, lv, h, (k, tau, d, b), residual, dead_time_s is None)

    per_step = []
    for i in range(len(switch)):
        end = switch[i + 1] if i + 1 < len(switch) else t[-1]
        window = mask & (t >= switch[i]) & (t < end)
        if window.sum() < 20 or (i > 0 and lv[i] == lv[i - 1]):
            continue
        taus = np.geomspace(tau / 3.0, tau * 3.0, 25)
        deads = np.unique(np.clip(np.linspace(d - 0.2, d + 0.2, 11), min_dead_time_s, max_dead_time_s))
        _, tau_i, d_i, _, _ = _grid_fit(t, rate, window, switch, lv, h, taus, deads)
        taus = np.geomspace(tau_i / 1.06, tau_i * 1.06, 13)
        deads = np.unique(np.clip(np.linspace(d_i - 0.02, d_i + 0.02, 9), min_dead_time_s, max_dead_time_s))
        per_step.append(_grid_fit(t, rate, window, switch, lv, h, taus, deads)[1])
    return Fit(k, tau, d, b, rms, tau_sigma, n, tuple(float(x) for x in per_step))


def _tau_sigma(t, rate, mask, switch, lv, h, params, residual, free_dead_time: bool) -> float:
    """1-sigma of tau from the Gauss-Newton covariance ``s^2 (J^T J)^-1``, with the effective
    sample count reduced by the residuals' lag-1 autocorrelation ``rho``: N (1 - rho) / (1 + rho)."""
    k, tau, d, b = params

    def predict(p):
        return p[0] * model_rate(t, switch, lv, p[1], p[2], h)[mask] + p[3]

    p0 = np.array([k, tau, d, b])
    steps = np.array([1e-4 * max(abs(k), 1e-3), 1e-4 * tau, 1e-3, 1e-5])
    jac = np.stack([(predict(p0 + e) - predict(p0 - e)) / (2 * e[i])
                    for i, e in enumerate(np.diag(steps)) if free_dead_time or i != 2], axis=1)
    n, p = jac.shape
    s2 = float(residual @ residual) / max(n - p, 1)
    rho = float(np.corrcoef(residual[:-1], residual[1:])[0, 1]) if n > 3 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    inflation = (1 + rho) / (1 - rho)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2 * inflation
    except np.linalg.LinAlgError:
        return float("nan")
    return float(np.sqrt(max(cov[1, 1], 0.0)))


@dataclass(frozen=True)
class StepMetrics:
    """Model-free figures of one transition: times from the command (s), overshoot as a fraction."""

    t63_s: float
    t90_s: float
    overshoot: float


def _first_time(progress: NDArray[np.float64], times_s: NDArray[np.float64], fraction: float) -> float:
    """The first time (s) at which a step's ``progress`` (0 before, 1 at its new level) reaches
    ``fraction``; NaN if it never does."""
    hit = np.flatnonzero(progress >= fraction)
    return float(times_s[hit[0]]) if len(hit) else float("nan")


def step_metrics(t_s: ArrayLike, heading_rad: ArrayLike, switch_s: ArrayLike, levels: ArrayLike,
                 half_window_samples: int = 3) -> list[StepMetrics]:
    """For each transition of the command: when the measured rate (central difference of the heading,
    as in :func:`fit_first_order`) first covers 63 % and 90 % of the way from its level before the
    switch (mean of the last second) to its level at the end of the step (mean of the step's last
    half), and how far it went beyond (fraction of the change). Transitions of zero size are skipped."""
    t = np.asarray(t_s, dtype=float)
    rate = central_difference(t, np.unwrap(np.asarray(heading_rad, dtype=float)), half_window_samples)
    switch = np.asarray(switch_s, dtype=float)
    lv = np.asarray(levels, dtype=float)
    out = []
    for i, start in enumerate(switch):
        end = switch[i + 1] if i + 1 < len(switch) else t[-1]
        before_level = lv[i - 1] if i > 0 else 0.0
        if lv[i] == before_level:
            continue
        ok = np.isfinite(rate)
        before = rate[ok & (t >= start - 1.0) & (t < start)]
        during = ok & (t >= start) & (t < end)
        final = rate[ok & (t >= (start + end) / 2) & (t < end)]
        if len(before) == 0 or len(final) == 0:
            continue
        r0, r1 = float(np.mean(before)), float(np.mean(final))
        progress = (rate[during] - r0) / (r1 - r0)
        times = t[during] - start
        out.append(StepMetrics(_first_time(progress, times, 0.632), _first_time(progress, times, 0.9),
                               max(float(np.max(progress)) - 1.0, 0.0)))
    return out


@dataclass(frozen=True)
class TickedFit:
    """A response fitted to a mission's commands: rates rad/s, times s; ``samples`` the measured
    rates fitted (each the central difference over ``2 h`` samples, :func:`central_difference`)."""

    gain: float
    tau_s: float
    dead_time_s: float
    bias_rad_s: float
    rms_rad_s: float
    samples: int
    #: the rms of the measured rate about its mean: ``rms_rad_s`` against it says how much the model explains
    rate_rms_rad_s: float


def _ticked_integrals(tick_s: NDArray[np.float64], command: NDArray[np.float64], taus: NDArray[np.float64]):
    """The unit-gain response to ``command[j]`` held over ``[tick_s[j], tick_s[j+1])`` from rest at
    ``tick_s[0]``, for each tau (T,): its turn rate and heading integral at every tick, (T, J) each."""
    dt = np.diff(tick_s)
    decay = np.exp(-dt[None, :] / taus[:, None])  # (T, J - 1)
    gain_s = taus[:, None] * (1.0 - decay)
    omega = np.zeros((len(taus), len(tick_s)))
    for j in range(len(dt)):
        omega[:, j + 1] = command[j] + (omega[:, j] - command[j]) * decay[:, j]
    increments = command[None, :-1] * dt[None, :] + (omega[:, :-1] - command[None, :-1]) * gain_s
    integral = np.concatenate([np.zeros((len(taus), 1)), np.cumsum(increments, axis=1)], axis=1)
    return omega, integral


def _integral_at(at_s, tick_s, command, taus, omega, integral):
    """The heading integral (T, n) at times ``at_s`` (n,): the closed form of (31) from the tick
    before each (0 before the first tick; the last tick's command held after it)."""
    j = np.clip(np.searchsorted(tick_s, at_s, side="right") - 1, 0, len(tick_s) - 1)
    since = np.maximum(at_s - tick_s[j], 0.0)[None, :]
    u = command[j][None, :]
    tau = taus[:, None]
    value = integral[:, j] + u * since + (omega[:, j] - u) * tau * (1.0 - np.exp(-since / tau))
    return np.where((at_s >= tick_s[0])[None, :], value, 0.0)


def _ticked_grid(tick_s, command, t_plus, t_minus, y, taus, deads):
    """Best ``(rss, tau, d, K, b)`` over ``taus`` x ``deads`` for rates ``y`` measured over the
    windows ``[t_minus, t_plus]``."""
    omega, integral = _ticked_integrals(tick_s, command, taus)
    best = (np.inf, 0.0, 0.0, 0.0, 0.0)
    span = t_plus - t_minus
    for d in deads:
        x = (_integral_at(t_plus - d, tick_s, command, taus, omega, integral)
             - _integral_at(t_minus - d, tick_s, command, taus, omega, integral)) / span
        rss, i, k, b = _gain_and_bias(x, y)
        if rss < best[0]:
            best = (rss, float(taus[i]), float(d), k, b)
    return best


def fit_ticked_commands(tick_s: ArrayLike, command_rad_s: ArrayLike, t_s: ArrayLike, heading_rad: ArrayLike,
                        valid: ArrayLike | None = None, half_window_samples: int = 3,
                        max_dead_time_s: float = 1.0, min_dead_time_s: float = -0.1,
                        dead_time_s: float | None = None, min_samples: int = 20) -> TickedFit:
    """Fit ``K, tau, d, b`` to a heading record flown on a mission's commands.

    ``tick_s`` (J,) the control ticks (increasing) and ``command_rad_s`` (J,) the command held from
    each; the response starts from rest at ``tick_s[0]``.  ``t_s`` (n,) and ``heading_rad`` (n,)
    the measured heading (counter-clockwise positive, unwrapped here; for the laws' heading, the
    course: the direction of motion), on the same clock; ``valid`` (n,) marks the samples that may
    be used (e.g. moving fast enough for a course): a rate is fitted where its whole window is
    valid and at or after the first tick.  ``dead_time_s`` given fixes d.  ``ValueError`` with
    fewer than ``min_samples`` rates.
    """
    ticks = np.asarray(tick_s, dtype=float)
    command = np.asarray(command_rad_s, dtype=float)
    t = np.asarray(t_s, dtype=float)
    ok = np.ones(len(t), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    heading = np.unwrap(np.asarray(heading_rad, dtype=float))
    h = half_window_samples
    rate = central_difference(t, heading, h)
    window_ok = np.zeros(len(t), dtype=bool)
    if len(t) > 2 * h:
        run = np.convolve(ok.astype(float), np.ones(2 * h + 1), mode="valid") == 2 * h + 1  # (n - 2h,)
        window_ok[h:-h] = run
    mask = np.isfinite(rate) & window_ok
    index = np.flatnonzero(mask)
    index = index[t[index - h] >= ticks[0]] if len(index) else index
    if len(index) < min_samples:
        raise ValueError(f"too few samples to fit ({len(index)}, at least {min_samples} needed)")
    t_plus, t_minus, y = t[index + h], t[index - h], rate[index]
    if dead_time_s is not None:
        min_dead_time_s = max_dead_time_s = dead_time_s
    deads = np.arange(min_dead_time_s, max_dead_time_s + 1e-9, 0.04)
    rss, tau, d, k, b = _ticked_grid(ticks, command, t_plus, t_minus, y, np.geomspace(0.02, 8.0, 40), deads)
    for span_tau, span_d, n in ((1.25, 0.05, 15), (1.04, 0.01, 13)):
        taus = np.geomspace(tau / span_tau, tau * span_tau, n)
        deads = np.unique(np.clip(np.linspace(d - span_d, d + span_d, n), min_dead_time_s, max_dead_time_s))
        rss, tau, d, k, b = _ticked_grid(ticks, command, t_plus, t_minus, y, taus, deads)
    return TickedFit(k, tau, d, b, float(np.sqrt(rss / len(y))), int(len(y)), float(np.std(y)))
