"""The simulator's numba engine against its numpy engine (``sitl.simulator_kernel``).

Some of the study's missions are chaotic (Klein's law (28) with a delay: a last-bit change
moves J by tens of per cent over 300 s), so the engines can only agree there if they perform
the same floating-point operations.  The primitives are checked bit for bit against numpy
first: if one fails on a new machine, numpy's arithmetic there differs from what the kernel
repeats, and the mission-level comparisons say by how much that matters.
"""

from __future__ import annotations

import numpy as np
import pytest

from gcs.paper import fig8_grid, paper_missions
from sitl import simulator_kernel
from sitl.simulator import resolve_engine, simulate, work_units
from vehicle_agent.mission import with_overrides

pytestmark = pytest.mark.skipif(not simulator_kernel.AVAILABLE, reason="numba is not installed")

#: The goal's tolerance (issue 13, goal 5): J of every mission within 1e-9 relative.
J_RELATIVE = 1e-9


@pytest.fixture(scope="module")
def complex_samples():
    rng = np.random.default_rng(7)
    a = rng.normal(size=4000) * 10 + 1j * rng.normal(size=4000) * 10
    b = np.exp(1j * rng.uniform(-60, 60, size=4000)) * rng.uniform(0.01, 3, size=4000)
    # |z| at the edges: zeros, one part zero, tiny and huge magnitudes
    edges = np.array([0, 1e-300, 1e300j, 3.0, -4j, 1e-9 + 1e-9j, -0.0 + 0j, 5e-324 + 1j])
    return np.concatenate([a, edges]), np.concatenate([b, b[: len(edges)]])


def _kernel_map(function, *columns):
    out = [function(*values) for values in zip(*columns)]
    return np.array(out)


def test_complex_product_is_numpys_bit_for_bit(complex_samples):
    """The product of the law's error with the conjugate direction, eq. (2)'s u_match + u_track."""
    a, b = complex_samples
    np.testing.assert_array_equal(_kernel_map(simulator_kernel._multiply, a, b), a * b)


def test_absolute_value_is_numpys_bit_for_bit(complex_samples):
    """|r_bar - r_t| of (11) and of the cost (29), including zeros and extreme magnitudes."""
    a, _ = complex_samples
    np.testing.assert_array_equal(_kernel_map(simulator_kernel._absolute, a), np.abs(a))


def test_complex_over_real_and_team_mean_are_numpys_bit_for_bit(complex_samples):
    a, b = complex_samples
    d = np.abs(b) + 0.1
    np.testing.assert_array_equal(_kernel_map(lambda z, x: simulator_kernel._scale(z, 1.0 / x), a, d), a / d)
    team = a[: 3 * (len(a) // 3)].reshape(-1, 3)
    kernel_mean = np.array([simulator_kernel._scale((row[0] + row[1]) + row[2], 1.0 / 3) for row in team])
    np.testing.assert_array_equal(kernel_mean, team.mean(axis=1))


def test_fig8_grid_equal_on_every_mission():
    """The goal's check: all 128 missions of Fig. 8 (8 delays x 8 lags x both laws, 300 s),
    J and its terms within 1e-9 relative, and the same message counts.  (Bit-identical when
    measured: 0.0 on every mission.)"""
    grid = fig8_grid()
    numba_results = simulate(grid, record=False, engine="numba")
    numpy_results = simulate(grid, record=False, engine="numpy")
    for fast, reference in zip(numba_results, numpy_results):
        for term in ("J", "J_centroid", "J_vehicles"):
            assert getattr(fast, term) == pytest.approx(getattr(reference, term), rel=J_RELATIVE, abs=0), (
                fast.mission.name, term)
        assert fast.messages == reference.messages, fast.mission.name


def _variants():
    base = paper_missions()
    klein = base[("klein", "periodic")]
    beacon = base[("beacon", "periodic")]
    return [
        with_overrides(klein, {"name": "jitter-loss-predict", "duration_s": 60.0, "comms.delay_s": 0.3,
                               "comms.jitter_s": 0.4, "comms.loss": 0.3, "control.estimator": "predict",
                               "vehicles.steering_tau_s": 0.5, "seed": 3}),
        with_overrides(beacon, {"name": "continuous-every-step", "duration_s": 60.0, "comms.period_s": 0.0,
                                "control.rate_hz": 0, "target.sensor_period_s": 0.0}),
        with_overrides(beacon, {"name": "slow-radio-stale", "duration_s": 60.0, "comms.period_s": 0.2,
                                "comms.delay_s": 1.1, "comms.jitter_s": 0.9, "control.rate_hz": 20,
                                "target.sensor_period_s": 0.7, "control.estimator": "predict", "seed": 11}),
        with_overrides(beacon, {"name": "fast-plane", "duration_s": 60.0, "vehicles.speed_m_s": 22.0,
                                "vehicles.steering_tau_s": 0.3, "control.omega0": 0.15}),
    ]


def test_jitter_loss_predict_continuous_and_records_are_equal():
    """Every branch of the kernel against numpy in one mixed batch (different rates, radios and
    estimators fly as one group): J, message counts (lost and stale included) and every
    recorded trajectory sample."""
    missions = _variants()
    fast = simulate(missions, engine="numba")
    reference = simulate(missions, engine="numpy")
    assert sum(r.messages["lost"] for r in reference) > 0 and sum(r.messages["stale"] for r in reference) > 0
    for a, b in zip(fast, reference):
        assert a.J == pytest.approx(b.J, rel=J_RELATIVE, abs=0), a.mission.name
        assert a.messages == b.messages, a.mission.name
        for key in ("time_s", "position_m", "heading_rad", "turn_rate_rad_s", "command_rad_s", "target_position_m",
                    "target_velocity_m_s", "centroid_m", "running_J"):
            np.testing.assert_allclose(getattr(a, key), getattr(b, key), rtol=1e-12, atol=1e-12,
                                       err_msg=f"{a.mission.name}: {key}")


def test_a_larger_team_agrees_to_rounding():
    """N = 10 on the beacon law (34): numpy sums teams of more than 3 in its own SIMD order,
    which the kernel does not repeat, so here the engines agree to rounding on a mission that
    is not chaotic (measured: under 1e-12 relative)."""
    beacon = paper_missions()[("beacon", "periodic")]
    mission = with_overrides(beacon, {"name": "ten", "duration_s": 60.0,
                                      "vehicles.initial": {"random": {"count": 10, "within_m": 5.0}}})
    fast, reference = simulate([mission], record=False, engine="numba")[0], simulate([mission], record=False,
                                                                                    engine="numpy")[0]
    assert fast.J == pytest.approx(reference.J, rel=1e-9)
    assert fast.messages == reference.messages


def test_progress_counts_every_step_once_and_threads_do_not_change_results():
    missions = _variants()[:2]
    counted = []
    one_thread = simulate(missions, record=False, engine="numba", threads=1, progress=counted.append)
    assert sum(counted) == work_units(missions)
    assert [r.J for r in one_thread] == [r.J for r in simulate(missions, record=False, engine="numba")]


def test_engine_names_are_checked():
    assert simulator_kernel.engine_problem() is None  # this CPU's numpy is the one the kernel repeats
    assert resolve_engine("auto") == "numba"
    assert resolve_engine("numpy") == "numpy"
    with pytest.raises(ValueError, match="unknown simulator engine 'fortran'"):
        resolve_engine("fortran")
