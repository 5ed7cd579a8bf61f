"""The in-process simulator flies the soft fence (``vehicle_agent.fence``) as the agents do: a
fenced mission stays inside its circle where the same mission unfenced follows its target out;
unfenced missions of a batch are untouched; the compiled engine, which has no fence, refuses it
in one line and ``auto`` flies it with numpy."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from sitl import simulator_kernel
from sitl.simulator import simulate
from vehicle_agent.mission import load_mission

FLEE = Path(__file__).resolve().parents[2] / "missions" / "safety" / "fence-flee.yaml"


def test_a_fenced_team_stays_inside_where_the_unfenced_one_follows_the_target_out():
    fenced = load_mission(FLEE)
    free = dataclasses.replace(fenced, safety=dataclasses.replace(fenced.safety, fence=None))
    a, b, again = simulate([free, fenced, free], engine="numpy")
    radius_m, margin_m = fenced.safety.fence.radius_m, fenced.safety.fence.margin_m
    free_far = np.abs(a.position_m).max()
    fenced_far = np.abs(b.position_m).max(axis=0)  # (N,): each vehicle's farthest from home
    print(f"farthest from home: unfenced {free_far:.1f} m, fenced {fenced_far.round(1)} m; fence turns "
          f"{b.extra['fence']['turns']}; J {a.J:.3f} vs {b.J:.3f}")
    assert free_far > 70.0  # (the target drives 75 m in 150 s)
    assert (fenced_far < radius_m).all() and (fenced_far > radius_m - margin_m).all()
    assert np.allclose(b.extra["fence"]["farthest_m"], fenced_far, atol=1e-9)
    assert all(turns >= 3 for turns in b.extra["fence"]["turns"])
    assert "fence" not in a.extra and again.J == a.J  # (an unfenced mission of the batch, untouched)
    assert b.J > a.J  # kept home, it tracks worse: the fence costs J, as it should


def test_the_compiled_engine_refuses_a_fence_and_auto_flies_it_with_numpy():
    fenced = load_mission(FLEE)
    (numpy_result,) = simulate([fenced], engine="numpy", record=False)
    (auto_result,) = simulate([fenced], engine="auto", record=False)
    assert auto_result.J == numpy_result.J
    if simulator_kernel.engine_problem() is None:
        with pytest.raises(RuntimeError, match=r"^the soft fence \(safety.fence\) runs on the numpy engine only"):
            simulate([fenced], engine="numba", record=False)
