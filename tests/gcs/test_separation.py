"""``gcs.separation``: the closest approach of every pair (3D) and the passes below
``safety.min_separation_m``, by hand-built geometry; and in a recording read back from a tlog."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.separation import Separation


def test_the_closest_approach_is_3d_per_pair_and_a_pass_below_the_minimum_counts_once():
    separation = Separation(3, min_separation_m=2.0)
    altitudes = np.array([45.0, 45.0, 50.0])
    # vehicles 1 and 2 close in along x at the same altitude, pass at 1.0 m, part again; vehicle 3 is
    # right above vehicle 1 all along, 5 m higher
    for k, gap_m in enumerate([6.0, 4.0, 1.5, 1.0, 1.5, 4.0, 1.8, 6.0]):
        positions = np.array([0j, complex(gap_m, 0.0), 0j])
        nearest = separation.add(0.1 * k, positions, altitudes)
        assert nearest == pytest.approx(min(gap_m, 5.0))
    summary = separation.to_dict()
    assert summary["closest"] == {"pair": "1-2", "distance_m": 1.0, "horizontal_m": 1.0, "time_s": pytest.approx(0.3)}
    assert summary["pairs"]["1-3"]["distance_m"] == 5.0 and summary["pairs"]["1-3"]["horizontal_m"] == 0.0
    assert summary["pairs"]["2-3"]["distance_m"] == pytest.approx(math.hypot(1.0, 5.0), abs=1e-3)
    assert summary["pairs"]["1-2"]["passes_below_min"] == 2  # (1.5, 1.0, 1.5 is one pass; 1.8 another)
    assert summary["passes_below_min"] == 2 and summary["samples"] == 8


def test_a_team_of_one_has_no_pair_and_an_unknown_altitude_counts_as_zero():
    assert Separation(1, 2.0).add(0.0, np.array([0j]), np.array([np.nan])) == math.inf
    assert Separation(1, 2.0).to_dict()["closest"] is None
    assert Separation(2, 2.0).add(0.0, np.array([0j, 3 + 4j]), np.array([np.nan, 12.0])) == pytest.approx(13.0)
