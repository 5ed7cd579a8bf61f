"""The stack against the simulator: how much the simulator's J moves when the start states move.

A multi-process run never starts exactly where its mission file says (a real autopilot hovers
0.1-0.9 m off its take-off point; even our kinematic SITL's first state reaches the agents a
few milliseconds late), and on a sensitive loop that alone moves J.  So the stack's J is judged
against a distribution: the in-process simulator's J over missions whose start states are the
file's moved by seeded Gaussian noise (:func:`simulated_js`).  ``swarmtrack campaign`` flies
runs from such moved starts (:func:`perturbed_mission`, one draw per run) and sets its runs'
J beside that distribution.
"""

from __future__ import annotations

import numpy as np

from vehicle_agent.mission import Mission, with_overrides


def _moved(mission: Mission, rng: np.random.Generator, position_sigma_m: float,
           heading_sigma_rad: float) -> Mission:
    positions, headings = mission.initial_states()
    moved = positions + position_sigma_m * (rng.standard_normal(positions.shape)
                                            + 1j * rng.standard_normal(positions.shape))
    turned = headings + heading_sigma_rad * rng.standard_normal(headings.shape)
    return with_overrides(mission, {"vehicles.initial": [
        {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h)} for p, h in zip(moved, turned)]})


def perturbed_mission(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float, seed: int) -> Mission:
    """``mission`` from its start states moved by Gaussian noise drawn from ``seed``:
    ``position_sigma_m`` on each axis, ``heading_sigma_rad`` on the heading (the first mission
    of ``simulated_js(..., seed=seed)``)."""
    return _moved(mission, np.random.default_rng(seed), position_sigma_m, heading_sigma_rad)


def perturbed_missions(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float, samples: int,
                       seed: int = 0) -> list[Mission]:
    """``samples`` missions like ``mission`` from start states moved by Gaussian noise, seeded."""
    rng = np.random.default_rng(seed)
    return [_moved(mission, rng, position_sigma_m, heading_sigma_rad) for _ in range(samples)]


def simulated_js(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float, samples: int,
                 seed: int = 0) -> np.ndarray:
    """The in-process simulator's J on :func:`perturbed_missions` (one vectorised batch)."""
    from sitl.simulator import simulate

    missions = perturbed_missions(mission, position_sigma_m=position_sigma_m, heading_sigma_rad=heading_sigma_rad,
                                  samples=samples, seed=seed)
    return np.array([r.J for r in simulate(missions, record=False)])
