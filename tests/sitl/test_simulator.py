"""The in-process simulator: checked against an independent integration of the closed loop,
against itself across batches, and against the paper's conclusions (section V)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.paper import measure_splay, paper_missions, perturbed, random_variants, splay_missions
from sitl.simulator import simulate
from sitl.target import TargetTrajectory
from vehicle_agent import laws
from vehicle_agent.mission import with_overrides


@pytest.fixture(scope="module")
def base():
    return paper_missions()


def _reference_ideal_klein(mission, duration_s: float, dt_s: float) -> np.ndarray:
    """RK4 of eqs. (1), (2), (4), (14), (28) with global truth and the true target, no
    sockets, no tables, no zero-order hold: the ideal case written out independently."""
    target = TargetTrajectory(mission.target)
    c = mission.control
    position, heading = mission.initial_states()
    state = np.concatenate([position.real, position.imag, heading])

    def f(t: float, x: np.ndarray) -> np.ndarray:
        r = x[0:3] + 1j * x[3:6]
        theta = x[6:9]
        ts = target.state(t)
        u = np.empty(3)
        for k in range(3):
            u[k] = (
                laws.velocity_matching(theta[k], theta, ts.velocity_m_s, c.K)
                + laws.position_tracking(theta[k], r, ts.position_m, ts.velocity_m_s, c.K, c.alpha)
                + laws.klein_spacing(theta, k)
            )
        return np.concatenate([np.cos(theta), np.sin(theta), u])

    t = 0.0
    for _ in range(int(round(duration_s / dt_s))):
        k1 = f(t, state)
        k2 = f(t + dt_s / 2, state + dt_s / 2 * k1)
        k3 = f(t + dt_s / 2, state + dt_s / 2 * k2)
        k4 = f(t + dt_s, state + dt_s * k3)
        state = state + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += dt_s
    return state[0:3] + 1j * state[3:6]


def test_ideal_case_matches_independent_integration_of_the_closed_loop(base):
    """Fig. 1's closed loop, eqs. (1)+(2)+(4)+(14)+(28): the simulator (command held over
    each step, rate_hz = 0) converges at first order in dt to a fine RK4 of the continuous
    loop.  Measured at 5 s: 3.2e-2 m at dt = 0.01, 1.6e-2 m at dt = 0.005 (the early
    transient has |u| up to ~2 rad/s, and the loop amplifies differences: 0.41 m at 20 s)."""
    duration = 5.0
    reference = _reference_ideal_klein(base[("klein", "ideal")], duration, 0.001)
    errors = []
    for dt in (0.01, 0.005):
        mission = with_overrides(base[("klein", "ideal")], {"duration_s": duration, "dt_s": dt, "control.rate_hz": 0})
        (result,) = simulate([mission], record_period_s=duration)
        errors.append(np.max(np.abs(result.position_m[-1] - reference)))
    assert errors[0] < 0.05
    assert 1.8 < errors[0] / errors[1] < 2.2  # first order: halving dt halves the error


def test_a_mission_flies_the_same_alone_and_in_a_mixed_batch(base):
    """Vectorisation must not couple missions: same J to 1e-12 relative, whatever the batch."""
    lossy = with_overrides(base[("beacon", "both")], {"comms.loss": 0.3, "comms.jitter_s": 0.4, "seed": 7})
    others = [base[("klein", "both")], base[("beacon", "ideal")],
              with_overrides(base[("beacon", "lag")], {"control.estimator": "predict"})]
    (alone,) = simulate([lossy], record=False)
    batch = simulate(others[:2] + [lossy] + others[2:], record=False)
    assert batch[2].J == pytest.approx(alone.J, rel=1e-12)
    assert batch[2].messages == alone.messages
    (klein_alone,) = simulate([others[0]], record=False)
    assert batch[0].J == pytest.approx(klein_alone.J, rel=1e-12)


def test_message_accounting_and_loss(base):
    """301 broadcasts (t = 0..300 s) x 3 senders x 2 receivers; loss 0.3 drops ~30 %."""
    lossless, lossy = simulate(
        [base[("beacon", "delay")], with_overrides(base[("beacon", "delay")], {"comms.loss": 0.3})], record=False
    )
    copies = 301 * 3 * 2
    assert lossless.messages["sent"] == copies
    # The last broadcast (t = 300 s) would arrive after the end, t = 300.5 s.
    assert lossless.messages["delivered"] == copies - 6
    assert lossless.messages["lost"] == 0
    assert lossy.messages["sent"] == copies
    assert abs(lossy.messages["lost"] / copies - 0.3) < 0.05  # binomial sd ~0.014
    assert lossy.messages["delivered"] + lossy.messages["lost"] + lossy.messages["stale"] <= copies


def test_recorded_running_cost_ends_at_J(base):
    (result,) = simulate([base[("beacon", "both")]])
    assert result.time_s[0] == 0.0 and result.time_s[-1] == pytest.approx(300.0)
    assert result.running_J[-1] == pytest.approx(result.J, rel=1e-12)
    assert result.position_m.shape == (len(result.time_s), 3)
    assert np.allclose(result.centroid_m, result.position_m.mean(axis=1))


def _late_centroid_error(result) -> float:
    return float(np.mean(result.centroid_distance_m[result.time_s >= 200.0]))


@pytest.fixture(scope="module")
def conclusions(base):
    """Both laws, configurations 1 and 4, paper-like start and 8 random starts."""
    missions, labels = [], []
    for law in ("klein", "beacon"):
        for config in ("periodic", "both"):
            runs = [base[(law, config)]] + random_variants(base[(law, config)], range(1, 9))
            missions += runs
            labels += [(law, config)] * len(runs)
    results = simulate(missions, record_period_s=1.0)
    grouped: dict = {}
    for label, result in zip(labels, results):
        grouped.setdefault(label, []).append(result)
    return grouped


def test_klein_spacing_degrades_badly_with_delay_and_lag(conclusions):
    """Section V: with Klein's spacing, configuration 4 costs many times configuration 1 and
    the centroid does not converge to the target.  Measured (9 starts): ratio of mean J ~20,
    late centroid error ~13 m against ~0.4 m."""
    j1 = np.mean([r.J for r in conclusions[("klein", "periodic")]])
    j4 = np.mean([r.J for r in conclusions[("klein", "both")]])
    assert j4 > 5.0 * j1
    late4 = np.mean([_late_centroid_error(r) for r in conclusions[("klein", "both")]])
    late1 = np.mean([_late_centroid_error(r) for r in conclusions[("klein", "periodic")]])
    assert late4 > 3.0
    assert late1 < 1.0


def test_beacon_term_keeps_tracking_with_delay_and_lag(conclusions):
    """Section V: with the beacon term (34) the increase from configuration 1 to 4 is small
    and the centroid stays near the target.  Measured (9 starts): ratio ~1.2, late centroid
    error ~2 m; Klein's configuration 4 costs ~9x the beacon's."""
    j1 = np.mean([r.J for r in conclusions[("beacon", "periodic")]])
    j4 = np.mean([r.J for r in conclusions[("beacon", "both")]])
    assert j4 < 1.6 * j1
    late4 = [_late_centroid_error(r) for r in conclusions[("beacon", "both")]]
    assert np.mean(late4) < 3.5
    assert max(np.max(r.centroid_distance_m[r.time_s >= 50.0]) for r in conclusions[("beacon", "both")]) < 10.0
    klein4 = np.mean([r.J for r in conclusions[("klein", "both")]])
    assert klein4 > 3.0 * j4


@pytest.fixture(scope="module")
def splay(base):
    """Beacon law with centroid matching, stationary target, ideal communication, 600 s."""
    missions = [with_overrides(m, {"dt_s": 0.02, "control.rate_hz": 0})
                for m in splay_missions(base[("beacon", "ideal")], counts=(3, 5, 8), seeds=(0, 2))]
    results = simulate(missions, record_period_s=0.5)
    return {(m.vehicle_count, m.seed): measure_splay(r) for m, r in zip(missions, results)}


def test_three_vehicles_do_not_reach_the_splay_state(splay):
    """The paper claims convergence to the splay state; for N = 3 we find a persistent limit
    cycle instead (the same at 2000 s): radii wobble by ~2.2 m, centroid ~0.32 m off."""
    for seed in (0, 2):
        s = splay[(3, seed)]
        assert s.clockwise
        assert s.radius_wobble_m > 1.0
        assert 0.1 < s.centroid_error_m < 1.0


def test_larger_teams_balance_on_the_circle_but_not_evenly(splay):
    """N = 5 and 8 settle onto one clockwise circle of radius 1/omega0 = 5 m with the
    centroid on the target (a balanced state), but with unequal phase gaps: not the splay
    state.  Measured: N = 8 exact to 1e-3 m, gap errors 1.6-1.8 rad; N = 5 still closing in
    at 600 s (centroid ~0.08 m), gap errors ~1.2 rad."""
    for seed in (0, 2):
        eight = splay[(8, seed)]
        assert eight.clockwise
        assert eight.centroid_error_m < 0.01
        assert eight.radius_spread_m < 0.01
        assert eight.mean_radius_m == pytest.approx(5.0, abs=0.01)
        assert eight.phase_gap_error_rad > 0.5
        five = splay[(5, seed)]
        assert five.centroid_error_m < 0.2
        assert five.mean_radius_m == pytest.approx(5.0, abs=0.1)
        assert five.phase_gap_error_rad > 0.5


def test_which_configurations_are_sensitive_to_tiny_perturbations(base):
    """Moving one start by 1 um: Klein's law with steering lag (configurations 3, 4) is close
    to chaotic (measured: J moves by 10-13 %), the beacon law is not (< 0.01 %).  The
    multi-process fidelity check must therefore use a beacon configuration."""
    keys = [("klein", "lag"), ("klein", "both"), ("beacon", "both"), ("beacon", "lag")]
    results = simulate([base[k] for k in keys] + [perturbed(base[k]) for k in keys], record=False)
    change = {k: abs(results[i + len(keys)].J / results[i].J - 1.0) for i, k in enumerate(keys)}
    assert change[("klein", "lag")] > 0.01 and change[("klein", "both")] > 0.01
    assert change[("beacon", "both")] < 1e-3 and change[("beacon", "lag")] < 1e-3
