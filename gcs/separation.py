"""How close the team's vehicles came to each other (the closest approach of every pair, in 3D)
and how far each went from home, from the vehicles' own telemetry (their GLOBAL_POSITION_INT:
position and altitude above home).

The laws of *Target Tracking Control with Limited Communication and Steering Dynamics* do not avoid
collisions (our missions keep vehicles apart by altitude, ``gcs.mission_plan.altitude_stack_m``):
this says what that was worth.  It is measured at the cost samples (``gcs.cost_sampler``, 10 Hz by
default), each vehicle's position there as the cost uses it and its altitude its latest report:
between two samples vehicles at 1 m/s move 0.1 m, which bounds how much closer a pair may have come.
A pass below ``safety.min_separation_m`` counts once, however many samples it lasts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PairApproach:
    """One pair's closest approach so far: distance (m, 3D), its horizontal part (m), when (mission s)."""

    distance_m: float = math.inf
    horizontal_m: float = math.inf
    time_s: float | None = None
    passes_below: int = 0
    below: bool = False


@dataclass
class Separation:
    """Every pair of vehicles 1..N (``pairs["1-2"]``), updated with :meth:`add` at each sample."""

    vehicle_count: int
    min_separation_m: float
    pairs: dict[str, PairApproach] = field(default_factory=dict)
    samples: int = 0
    #: each vehicle's farthest horizontal distance from home so far (m, shape (N,))
    farthest_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._index = [(i, j) for i in range(self.vehicle_count) for j in range(i + 1, self.vehicle_count)]
        self.pairs = {f"{i + 1}-{j + 1}": PairApproach() for i, j in self._index}
        self._rows = np.array([i for i, _ in self._index], dtype=int)
        self._cols = np.array([j for _, j in self._index], dtype=int)
        self.farthest_m = np.zeros(self.vehicle_count)

    def add(self, time_s: float, positions_m: np.ndarray, altitudes_m: np.ndarray) -> float:
        """One sample at ``time_s``: positions (complex, mission frame, shape (N,)) and altitudes
        above home (m, shape (N,); NaN where unknown: counted as 0).  The closest pair's distance now
        (inf for a team of one)."""
        self.samples += 1
        np.maximum(self.farthest_m, np.abs(positions_m), out=self.farthest_m)
        if not self._index:
            return math.inf
        altitudes = np.nan_to_num(np.asarray(altitudes_m, dtype=float))
        horizontal = np.abs(positions_m[self._rows] - positions_m[self._cols])
        distance = np.hypot(horizontal, altitudes[self._rows] - altitudes[self._cols])
        for k, pair in enumerate(self.pairs.values()):
            d = float(distance[k])
            if d < pair.distance_m:
                pair.distance_m, pair.horizontal_m, pair.time_s = d, float(horizontal[k]), time_s
            below = d < self.min_separation_m
            if below and not pair.below:
                pair.passes_below += 1
            pair.below = below
        return float(distance.min())

    def closest(self) -> tuple[str, PairApproach] | None:
        """The pair that came closest, or None (no sample, or a team of one)."""
        if not self.samples or not self.pairs:
            return None
        return min(self.pairs.items(), key=lambda kv: kv[1].distance_m)

    def to_dict(self) -> dict[str, Any]:
        """For the stats and the summary: the closest pair, the passes below the minimum, every pair."""
        closest = self.closest()
        return {
            "min_separation_m": self.min_separation_m, "samples": self.samples,
            "closest": None if closest is None else {"pair": closest[0], "distance_m": round(closest[1].distance_m, 3),
                                                     "horizontal_m": round(closest[1].horizontal_m, 3),
                                                     "time_s": closest[1].time_s},
            "passes_below_min": sum(p.passes_below for p in self.pairs.values()),
            "farthest_from_home_m": {str(k + 1): round(float(d), 3) for k, d in enumerate(self.farthest_m)},
            "pairs": {name: {"distance_m": round(p.distance_m, 3) if math.isfinite(p.distance_m) else None,
                             "horizontal_m": round(p.horizontal_m, 3) if math.isfinite(p.horizontal_m) else None,
                             "time_s": p.time_s, "passes_below_min": p.passes_below}
                      for name, p in self.pairs.items()},
        }
