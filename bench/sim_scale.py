"""Benchmark: how far the in-process simulator scales (issue 6, item 4).

(a) One beacon mission of ``--vehicles`` (100) vehicles from random initial states (uniform in
    a disc of ``gcs.paper.RANDOM_WITHIN_M`` = 5 m, uniform headings), otherwise the paper's
    configuration 4 (``missions/paper/beacon-both.yaml``: broadcasts every 1 s, 0.5 s delay,
    steering lag tau = 1 s), 300 s at dt = 0.01 s, control at 50 Hz: median wall time of
    ``--repeats`` runs without recording and with the default recording (every 0.1 s).  Target:
    under 5 s.  The pairwise terms make a control tick O(N^2) (each vehicle's table of N).
(b) Missions per second against batch size: 1, 2, 4, ..., 128 missions taken evenly from the
    Fig. 8 grid (both laws from a batch of 2 on), each batch flown as one vectorised call.
(c) The whole Fig. 8 grid (128 missions x 300 s, one batch): the last row of (b).  Target:
    under 10 s.

Wall times are medians over the repeats (CPU time of this process is printed too: on a shared
machine it shows how much of the wall time was spent waiting for a core); the load averages
before and after are printed.  ``--profile`` adds a cProfile of one run of (a).

    python bench/sim_scale.py [--repeats 3] [--vehicles 100] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import statistics
import time
from pathlib import Path
from typing import Callable

from gcs.paper import RANDOM_WITHIN_M, fig8_grid
from sitl.simulator import simulate
from vehicle_agent.mission import Mission, load_mission, with_overrides

REPO = Path(__file__).resolve().parents[1]
LARGE_TEAM_BASE = REPO / "missions" / "paper" / "beacon-both.yaml"
BATCH_SIZES = (1, 2, 4, 8, 16, 32, 64, 128)
SINGLE_TARGET_S = 5.0
GRID_TARGET_S = 10.0


def large_team_mission(vehicles: int = 100, seed: int = 0) -> Mission:
    """The paper's beacon configuration 4 flown by ``vehicles`` vehicles from random starts."""
    return with_overrides(
        load_mission(LARGE_TEAM_BASE),
        {
            "vehicles.initial": {"random": {"count": vehicles, "within_m": RANDOM_WITHIN_M}},
            "seed": seed,
            "name": f"scale-beacon-{vehicles}",
        },
    )


def timed(run: Callable[[], object], repeats: int) -> dict:
    """Run ``run`` ``repeats`` times: wall and CPU seconds of each, and the median wall time."""
    wall_s, cpu_s = [], []
    for _ in range(repeats):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        run()
        wall_s.append(time.perf_counter() - wall0)
        cpu_s.append(time.process_time() - cpu0)
    return {"median_s": statistics.median(wall_s), "runs_s": wall_s, "cpu_median_s": statistics.median(cpu_s)}


def profile_top(run: Callable[[], object], lines: int = 12) -> str:
    """cProfile of one call of ``run``: the ``lines`` functions with the most own time."""
    profiler = cProfile.Profile()
    profiler.runcall(run)
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(lines)
    return out.getvalue()


def _runs(figure: dict) -> str:
    return ", ".join(f"{t:.2f}" for t in figure["runs_s"])


def run(repeats: int = 3, vehicles: int = 100, profile: bool = False) -> dict:
    load_before = os.getloadavg()
    team = large_team_mission(vehicles)
    steps = round(team.duration_s / team.dt_s)
    J = simulate([team], record=False)[0].J  # also warms imports and caches
    single = timed(lambda: simulate([team], record=False), repeats)
    recorded = timed(lambda: simulate([team]), repeats)

    grid = fig8_grid()
    assert len(grid) == BATCH_SIZES[-1]
    batches = {}
    for size in BATCH_SIZES:
        batch = grid[:: len(grid) // size]
        figure = timed(lambda batch=batch: simulate(batch, record=False), repeats)
        figure["missions_per_s"] = size / figure["median_s"]
        batches[size] = figure
    load_after = os.getloadavg()

    figures = {
        "vehicles": vehicles, "steps": steps, "J": J, "single": single, "single_recorded": recorded,
        "batches": batches, "grid": batches[len(grid)], "load_before": load_before, "load_after": load_after,
    }
    print(f"in-process simulator scale, {repeats} repeats, load average before "
          f"{' '.join(f'{x:.2f}' for x in load_before)}, after {' '.join(f'{x:.2f}' for x in load_after)}")
    print(f"(a) one beacon mission, N = {vehicles}, {team.duration_s:g} s at dt = {team.dt_s:g} s "
          f"({steps} steps, control {team.control.rate_hz:g} Hz), J = {J:.4f}")
    print(f"    no recording:         median {single['median_s']:.2f} s (runs {_runs(single)}; "
          f"CPU {single['cpu_median_s']:.2f} s)  target < {SINGLE_TARGET_S:g} s: "
          f"{'met' if single['median_s'] < SINGLE_TARGET_S else 'NOT met'}")
    print(f"    recording every 0.1 s: median {recorded['median_s']:.2f} s (runs {_runs(recorded)}; "
          f"CPU {recorded['cpu_median_s']:.2f} s)")
    print("(b) Fig. 8-like missions (300 s each), one batch per row:")
    print("    batch   median s   CPU s   missions/s   throughput vs batch 1")
    for size, figure in batches.items():
        print(f"    {size:5d}   {figure['median_s']:8.2f}   {figure['cpu_median_s']:5.2f}   "
              f"{figure['missions_per_s']:10.1f}   {figure['missions_per_s'] / batches[1]['missions_per_s']:6.1f}x")
    grid_figure = figures["grid"]
    print(f"(c) Fig. 8 grid, {len(grid)} missions, one batch: median {grid_figure['median_s']:.2f} s "
          f"(runs {_runs(grid_figure)})  target < {GRID_TARGET_S:g} s: "
          f"{'met' if grid_figure['median_s'] < GRID_TARGET_S else 'NOT met'}")
    if profile:
        print(f"cProfile of one run of (a), top functions by own time:\n{profile_top(lambda: simulate([team], record=False))}")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per figure (default: %(default)s)")
    parser.add_argument("--vehicles", type=int, default=100, help="team size of (a) (default: %(default)s)")
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of one run of (a)")
    args = parser.parse_args()
    if args.repeats < 1 or args.vehicles < 1:
        parser.error("need --repeats >= 1 and --vehicles >= 1")
    run(args.repeats, args.vehicles, args.profile)
