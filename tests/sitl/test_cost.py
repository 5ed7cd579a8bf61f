"""Tests of sitl.cost: the mission cost (29) with the excess distance (30),

    J = sqrt(mean_T rho_ct^2) + sum_k sqrt(mean_T h(rho_kt)^2),
    h(rho) = rho - rho_t0 for rho >= rho_t0, else 0.

The mean is over every sample, t = 0 included (the module's documented reading of the
paper's (1/N_T) sum_{T=0}^{N_T}).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.cost import RunningCost, excess_distance, mission_cost


def test_excess_distance_eq30():
    rho = np.array([0.0, 3.0, 9.999, 10.0, 10.5, 25.0])
    np.testing.assert_array_equal(excess_distance(rho, 10.0), [0.0, 0.0, 0.0, 0.0, 0.5, 15.0])
    # Zero everywhere below rho_t0.
    below = np.linspace(0.0, 9.99, 100)
    assert np.all(excess_distance(below, 10.0) == 0.0)
    # Broadcast against a per-mission rho_t0.
    np.testing.assert_array_equal(excess_distance([[4.0], [4.0]], np.array([[1.0], [5.0]])), [[3.0], [0.0]])


def _hand_cost(centroid, vehicles, rho_t0):
    """Eq. (29)/(30) in plain python.  centroid: T distances; vehicles: T lists of N."""
    T = len(centroid)
    n = len(vehicles[0])
    j_c = math.sqrt(sum(d * d for d in centroid) / T)
    j_v = 0.0
    for k in range(n):
        h2 = 0.0
        for t in range(T):
            rho = vehicles[t][k]
            h = rho - rho_t0 if rho >= rho_t0 else 0.0
            h2 += h * h
        j_v += math.sqrt(h2 / T)
    return j_c, j_v


def test_mission_cost_small_hand_example():
    # 4 samples, 3 vehicles, rho_t0 = 10.
    centroid = [1.0, 2.0, 2.0, 3.0]
    vehicles = [
        [5.0, 12.0, 10.0],
        [11.0, 9.0, 14.0],
        [8.0, 10.0, 13.0],
        [15.0, 7.0, 9.5],
    ]
    # By hand: J_c = sqrt((1 + 4 + 4 + 9)/4) = sqrt(4.5);
    # h: vehicle 1: 0, 1, 0, 5 -> sqrt(26/4); vehicle 2: 2, 0, 0, 0 -> sqrt(4/4) = 1;
    # vehicle 3: 0, 4, 3, 0 -> sqrt(25/4) = 2.5.
    assert _hand_cost(centroid, vehicles, 10.0) == pytest.approx(
        (math.sqrt(4.5), math.sqrt(6.5) + 1.0 + 2.5), rel=1e-15
    )
    terms = mission_cost(np.array(centroid), np.array(vehicles), 10.0)
    j_c, j_v = _hand_cost(centroid, vehicles, 10.0)
    assert float(terms.J_centroid) == pytest.approx(j_c, rel=1e-14)
    assert float(terms.J_vehicles) == pytest.approx(j_v, rel=1e-14)
    assert float(terms.J) == pytest.approx(j_c + j_v, rel=1e-14)


def test_mission_cost_batch_with_per_mission_rho_t0():
    rng = np.random.default_rng(0)
    M, T, N = 3, 50, 4
    centroid = rng.uniform(0, 5, size=(M, T))
    vehicles = rng.uniform(0, 20, size=(M, T, N))
    rho_t0 = np.array([5.0, 10.0, 30.0])
    terms = mission_cost(centroid, vehicles, rho_t0)
    assert terms.J.shape == (M,)
    for m in range(M):
        j_c, j_v = _hand_cost(list(centroid[m]), vehicles[m].tolist(), float(rho_t0[m]))
        assert terms.J_centroid[m] == pytest.approx(j_c, rel=1e-13)
        assert terms.J_vehicles[m] == pytest.approx(j_v, rel=1e-13)
        assert terms.J[m] == pytest.approx(j_c + j_v, rel=1e-13)
    assert terms.J_vehicles[2] == 0.0  # every vehicle within 30 m: (30) gives nothing


def test_mission_cost_zero_when_on_target():
    terms = mission_cost(np.zeros(10), np.full((10, 3), 4.0), 10.0)
    assert float(terms.J) == 0.0


def test_running_cost_equals_mission_cost():
    rng = np.random.default_rng(1)
    M, T, N = 4, 200, 3
    centroid = rng.uniform(0, 8, size=(T, M))
    vehicles = rng.uniform(0, 25, size=(T, M, N))
    rho_t0 = np.array([10.0, 10.0, 0.0, 15.0])
    running = RunningCost(rho_t0, N)
    with pytest.raises(ValueError):
        running.terms()
    for t in range(T):
        running.add(centroid[t], vehicles[t])
        if t in (0, 17, T - 1):  # running J(t) over samples 0..t
            batch = mission_cost(centroid[: t + 1].T, vehicles[: t + 1].transpose(1, 0, 2), rho_t0)
            terms = running.terms()
            np.testing.assert_allclose(terms.J, batch.J, rtol=1e-12)
            np.testing.assert_allclose(terms.J_centroid, batch.J_centroid, rtol=1e-12)
            np.testing.assert_allclose(terms.J_vehicles, batch.J_vehicles, rtol=1e-12)
    assert running.samples == T
    # ... and both equal the plain-python (29).
    for m in range(M):
        j_c, j_v = _hand_cost(list(centroid[:, m]), vehicles[:, m].tolist(), float(rho_t0[m]))
        assert running.terms().J[m] == pytest.approx(j_c + j_v, rel=1e-12)
