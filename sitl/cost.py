"""The paper's mission cost, eqs. (29) and (30).

    J = sqrt(mean_T rho_ct^2) + sum_k sqrt(mean_T h(rho_kt)^2),
    h(rho) = rho - rho_t0 if rho >= rho_t0 else 0,

where ``rho_ct`` is the true centroid's distance to the true target and ``rho_kt`` vehicle k's.
The mean is over every sample of the mission, t = 0 included (the paper divides its sum over
T = 0..N_T by N_T; with tens of thousands of samples the difference is below 1e-4 relative).

It lives in ``sitl`` because the in-process simulator scores missions while they run (a sweep
does not keep trajectories); the GCS scores multi-process missions with the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


def excess_distance(distance_m: ArrayLike, rho_t0_m: ArrayLike) -> NDArray[np.float64]:
    """Eq. (30): ``h(rho) = max(rho - rho_t0, 0)``."""
    return np.maximum(np.asarray(distance_m, dtype=float) - np.asarray(rho_t0_m), 0.0)


@dataclass(frozen=True)
class CostTerms:
    """J of (29) and its two terms; each of shape (...,), the batch shape."""

    J: NDArray[np.float64]
    J_centroid: NDArray[np.float64]
    J_vehicles: NDArray[np.float64]


def mission_cost(
    centroid_distance_m: ArrayLike, vehicle_distance_m: ArrayLike, rho_t0_m: ArrayLike
) -> CostTerms:
    """Eq. (29) from sampled distances.

    ``centroid_distance_m`` (..., T); ``vehicle_distance_m`` (..., T, N); ``rho_t0_m``
    broadcastable to (...,).
    """
    rho_ct = np.asarray(centroid_distance_m, dtype=float)
    h = excess_distance(vehicle_distance_m, np.asarray(rho_t0_m)[..., None, None])
    centroid = np.sqrt(np.mean(rho_ct**2, axis=-1))
    vehicles = np.sqrt(np.mean(h**2, axis=-2)).sum(axis=-1)
    return CostTerms(J=centroid + vehicles, J_centroid=centroid, J_vehicles=vehicles)


class RunningCost:
    """Eq. (29) accumulated sample by sample, for a batch of missions.

    ``rho_t0_m`` (M,).  :meth:`add` takes (M,) centroid and (M, N) vehicle distances;
    :meth:`terms` gives J over every sample added so far (the running cost J(t)).
    """

    def __init__(self, rho_t0_m: ArrayLike, vehicle_count: int) -> None:
        self.rho_t0_m = np.asarray(rho_t0_m, dtype=float)
        self.samples = 0
        self.centroid_sum = np.zeros(self.rho_t0_m.shape)
        self.vehicle_sum = np.zeros(self.rho_t0_m.shape + (vehicle_count,))

    def add(self, centroid_distance_m: NDArray, vehicle_distance_m: NDArray) -> None:
        self.samples += 1
        self.centroid_sum += centroid_distance_m**2
        self.vehicle_sum += excess_distance(vehicle_distance_m, self.rho_t0_m[..., None]) ** 2

    def terms(self) -> CostTerms:
        if self.samples == 0:
            raise ValueError("no cost sample yet")
        centroid = np.sqrt(self.centroid_sum / self.samples)
        vehicles = np.sqrt(self.vehicle_sum / self.samples).sum(axis=-1)
        return CostTerms(J=centroid + vehicles, J_centroid=centroid, J_vehicles=vehicles)
