"""Fidelity of one run as a distribution: the simulator's J from starts perturbed as the run
perturbed them, and whether the stack's J lies in it.

Many of these missions are chaotic: moving the starts by a centimetre changes J by tens of per
cent (docs/fidelity.md lists which), so a single simulator J says little about a single stack J.
What the stack and the simulator can share is a *distribution*: the simulator flown ``samples``
times from the run's starts, each moved by Gaussian noise the size of what the stack itself did to
them, measured in the run (:func:`measured_perturbation`, never assumed):

- how far the stack's track strayed from the reference simulator's, flown from those same starts,
  over the first ``EARLY_TRACK_S`` seconds (``early_residual``): the stack's timing (ticks used a
  few milliseconds late), the wire's quantisation and, on real autopilots, what the simulator's
  dynamics leave out.  Over so short a window the chaos has not yet amplified anything, so the
  residual is the size of the disturbance itself.

The perturbation's position sigma (m, each axis) and heading sigma (rad) are the root mean
square of that residual, over the vehicles and the window's samples.  The reference starts where
the run really started (the file's starts on our SITL, which starts on them exactly; a real
autopilot's hover or loiter point), so how far those were from the file's
(``start_offset``) is reported beside it, not drawn from: a plane team loiters 220 m from its
file's starts, and drawing starts 220 m about its own made the range meaningless.  The verdict is whether the stack's J
lies in the simulator's 5-95 % range (:func:`fidelity`).

The cost is eq. (29) of *Target Tracking Control with Limited Communication and Steering
Dynamics*, J of eq. (30), as ``sitl.simulator`` computes it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gcs.cost_sampler import EARLY_TRACK_S
from vehicle_agent.mission import Mission, with_overrides

#: Simulator draws behind each run's distribution (its 5-95 % range moves by a few per cent of
#: its width between seeds at this size).
SPREAD_SAMPLES = 64
#: An early residual over this (m, each axis) is not the stack's timing or the wire's grids but
#: dynamics the simulator does not have (a hover start's acceleration, another lag): the spread
#: it makes is wide and says little (the summary says so).
DYNAMICS_MISMATCH_M = 0.1


def moved_starts(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float, samples: int,
                 seed: int = 0) -> list[Mission]:
    """``samples`` copies of ``mission`` whose start states are moved by seeded Gaussian noise:
    ``position_sigma_m`` (m) on each axis of each vehicle's start, ``heading_sigma_rad`` (rad) on
    its heading."""
    rng = np.random.default_rng(seed)
    positions, headings = mission.initial_states()
    out = []
    for _ in range(samples):
        moved = positions + position_sigma_m * (rng.standard_normal(positions.shape)
                                                + 1j * rng.standard_normal(positions.shape))
        turned = headings + heading_sigma_rad * rng.standard_normal(headings.shape)
        out.append(with_overrides(mission, {"vehicles.initial": [
            {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h)} for p, h in zip(moved, turned)]}))
    return out


def simulated_js(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float,
                 samples: int = SPREAD_SAMPLES, seed: int = 0) -> np.ndarray:
    """The simulator's J (eq. (30)) of ``samples`` missions like ``mission`` with moved starts
    (:func:`moved_starts`), shape (samples,), in draw order."""
    from sitl.simulator import simulate

    missions = moved_starts(mission, position_sigma_m=position_sigma_m, heading_sigma_rad=heading_sigma_rad,
                            samples=samples, seed=seed)
    return np.array([r.J for r in simulate(missions, record=False)], dtype=float)


def start_spread(mission: Mission, *, position_sigma_m: float, heading_sigma_rad: float,
                 samples: int = SPREAD_SAMPLES, seed: int = 0) -> dict:
    """The 5th, 50th and 95th percentiles of :func:`simulated_js`, with the noise and draws used."""
    js = simulated_js(mission, position_sigma_m=position_sigma_m, heading_sigma_rad=heading_sigma_rad,
                      samples=samples, seed=seed)
    p5, p50, p95 = (float(v) for v in np.percentile(js, [5, 50, 95]))
    return {"samples": samples, "position_sigma_m": position_sigma_m, "heading_sigma_rad": heading_sigma_rad,
            "J_p5": p5, "J_median": p50, "J_p95": p95}


def flown_starts(mission: Mission, cost: dict) -> list[dict] | None:
    """The start states of the mission as flown (the logger's ``cost.json``: where each vehicle
    was at the first cost sample), as ``vehicles.initial`` entries; a vehicle whose heading was
    not reported keeps the file's.  None without every vehicle's."""
    starts = cost.get("start_states") or {}
    if len(starts) != mission.vehicle_count:
        return None
    _, headings = mission.initial_states()
    initial = []
    for k in range(1, mission.vehicle_count + 1):
        start = starts.get(f"vehicle_{k}")
        if start is None:
            return None
        heading = start["heading_rad"] if start.get("heading_rad") is not None else float(np.atleast_1d(headings)[k - 1])
        initial.append({"position_m": [float(v) for v in start["position_m"]], "heading_rad": float(heading)})
    return initial


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else 0.0


def measured_perturbation(reference: Mission, cost: dict, file_mission: Mission | None = None) -> dict | None:
    """How far the run strayed from the simulator, measured (the module's docstring says how).

    ``reference`` starts where the run really started (:func:`flown_starts`) with the dynamics the
    simulator judges it by; ``file_mission`` (default ``reference``) starts where the file says.
    Returns the sigmas (the early residual: the RMS of the stack's track from the reference
    simulator's over the window, m each axis and rad), the window's samples, and for information
    ``start_offset_m`` / ``start_offset_rad``, the RMS of the reference's starts from the file's;
    None without the stack's early track (a cost.json from before it was recorded)."""
    from sitl.simulator import simulate

    track = cost.get("early_track") or {}
    if len(track) != reference.vehicle_count:
        return None
    file_mission = file_mission or reference
    file_positions, file_headings = file_mission.initial_states()
    flown_positions, flown_headings = reference.initial_states()
    offsets_m = [abs(d) / math.sqrt(2.0) for d in np.atleast_1d(flown_positions - file_positions)]
    offsets_rad = [math.remainder(float(d), math.tau) for d in np.atleast_1d(flown_headings - file_headings)]

    (sim,) = simulate([with_overrides(reference, {"duration_s": min(reference.duration_s, EARLY_TRACK_S + 1.0)})],
                      record=True, record_period_s=reference.dt_s)
    first_s = float(cost.get("first_sample_s") or 0.0)
    residual_m, residual_rad = [], []
    for k in range(1, reference.vehicle_count + 1):
        sim_x, sim_y = sim.position_m[:, k - 1].real, sim.position_m[:, k - 1].imag
        sim_heading = np.unwrap(sim.heading_rad[:, k - 1])
        for time_s, x_m, y_m, heading_rad in track.get(f"vehicle_{k}") or ():
            t = time_s - first_s
            if t <= 0.0 or t > EARLY_TRACK_S + 1e-9:
                continue
            residual_m.append(math.hypot(x_m - float(np.interp(t, sim.time_s, sim_x)),
                                         y_m - float(np.interp(t, sim.time_s, sim_y))) / math.sqrt(2.0))
            if heading_rad is not None:
                residual_rad.append(math.remainder(heading_rad - float(np.interp(t, sim.time_s, sim_heading)), math.tau))
    start_m, start_rad = _rms(offsets_m), _rms(offsets_rad)
    early_m, early_rad = _rms(residual_m), _rms(residual_rad)
    # (the reference starts where the run did: the offsets from the file are how far it was from
    # the file's starts, not a disturbance about its own, so they are reported, not drawn from)
    return {"position_sigma_m": early_m, "heading_sigma_rad": early_rad,
            "start_offset_m": start_m, "start_offset_rad": start_rad,
            "early_residual_m": early_m, "early_residual_rad": early_rad,
            "early_window_s": EARLY_TRACK_S, "early_samples": len(residual_m),
            "headings_reported": len(residual_rad) == len(residual_m)}


def fidelity(reference: Mission, cost: dict, file_mission: Mission | None = None, *,
             samples: int = SPREAD_SAMPLES) -> dict[str, Any] | None:
    """The run judged by the simulator's distribution: the measured perturbation, the simulator's
    J percentiles from ``samples`` starts about the reference's moved by it, the simulator's J from
    the reference's own starts, and whether the stack's J (``cost["J"]``) lies in the 5-95 %
    range (``J_within``; None without a J).  None when the perturbation cannot be measured."""
    from sitl.simulator import simulate

    perturbation = measured_perturbation(reference, cost, file_mission)
    if perturbation is None:
        return None
    spread = start_spread(reference, position_sigma_m=perturbation["position_sigma_m"],
                          heading_sigma_rad=perturbation["heading_sigma_rad"], samples=samples)
    (own,) = simulate([reference], record=False)
    j_stack = cost.get("J")
    within = None if j_stack is None else bool(spread["J_p5"] <= j_stack <= spread["J_p95"])
    return {"perturbation": perturbation, "samples": samples, "J_sim_flown_starts": float(own.J),
            "J_sim_p5": spread["J_p5"], "J_sim_median": spread["J_median"], "J_sim_p95": spread["J_p95"],
            "J_stack": j_stack, "J_within": within,
            "dynamics_mismatch": perturbation["early_residual_m"] > DYNAMICS_MISMATCH_M}
