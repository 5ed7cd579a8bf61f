"""Benchmark: the paper's Fig. 8 grid in the in-process simulator.

8 delays x 8 steering time constants x 2 laws = 128 missions of 300 s at dt = 0.01 s
(30 000 steps each, control at 50 Hz), flown as one vectorised batch.  Target: under 10 s on
the project's 2-core machine.  For scale, it also times one mission alone (the per-mission
cost of a naive loop over missions is that time x 128) and prints missions per second.

    python bench/sweep.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

from gcs.paper import FIG8_DELAYS_S, FIG8_TAUS_S, LAWS, fig8_grid
from sitl.simulator import simulate


def run(repeats: int = 3) -> dict:
    grid = fig8_grid()
    assert len(grid) == len(FIG8_DELAYS_S) * len(FIG8_TAUS_S) * len(LAWS) == 128
    grid_times, single_times = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        simulate(grid, record=False)
        grid_times.append(time.perf_counter() - started)
        started = time.perf_counter()
        simulate(grid[:1], record=False)
        single_times.append(time.perf_counter() - started)
    grid_s = statistics.median(grid_times)
    single_s = statistics.median(single_times)
    figures = {
        "missions": len(grid),
        "grid_median_s": grid_s,
        "grid_runs_s": grid_times,
        "missions_per_s": len(grid) / grid_s,
        "one_mission_median_s": single_s,
        "naive_loop_estimate_s": single_s * len(grid),
        "speedup_vs_loop": single_s * len(grid) / grid_s,
    }
    print(f"Fig. 8 grid: {len(grid)} missions x 300 s at dt = 0.01 s, {repeats} repeats")
    print(f"  whole grid, one batch:  median {grid_s:.2f} s  (runs: {', '.join(f'{t:.2f}' for t in grid_times)})")
    print(f"  throughput:             {figures['missions_per_s']:.1f} missions/s")
    print(f"  one mission alone:      median {single_s:.2f} s -> a loop over 128 would take ~{figures['naive_loop_estimate_s']:.0f} s")
    print(f"  batch vs loop:          {figures['speedup_vs_loop']:.0f}x  (target: grid under 10 s: "
          f"{'met' if grid_s < 10 else 'NOT met'})")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    run(parser.parse_args().repeats)
