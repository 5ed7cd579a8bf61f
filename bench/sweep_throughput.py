"""Benchmark: sweep throughput on the local Dask cluster against one in-process batch.

The Fig. 8 grid (8 delays x 8 steering time constants x 2 laws = 128 missions of 300 s at
dt = 0.01 s), flown in the same run, ``--repeats`` times each way:

* ``simulate(all 128)``: one vectorised batch in this process, on one core;
* :func:`gcs.sweep.run_points`: what ``swarmtrack sweep`` does, a fresh local cluster of
  ``--workers`` processes (default: every core), the grid split into batches over them.

Prints medians of missions/s (the cluster's run time is first submission to last result; its
start-up is timed apart) and checks that both ways give the same J.  The machine this runs on
may be shared: run it when it is quiet, or read the figures as noisy.

    python bench/sweep_throughput.py [--repeats 3] [--workers N] [--batch-missions M] [--copies K]

``--copies K`` flies the grid K times over (K x 128 missions): the simulator's cost per step
is mostly fixed, so splitting a batch over workers pays off more as the batch grows.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from gcs.paper import LAWS, fig8_missions, paper_missions
from gcs.sweep import SweepPoint, local_cores, run_points
from sitl.simulator import simulate


def run(repeats: int = 3, workers: int | None = None, batch_missions: int = 0, copies: int = 1) -> dict:
    base = paper_missions()
    grid = fig8_missions({law: base[(law, "periodic")] for law in LAWS}) * copies
    points = [SweepPoint(i, {}, mission) for i, mission in enumerate(grid)]
    workers = workers or local_cores()
    single_s, cluster_s, startup_s, batches = [], [], [], 0
    for _ in range(repeats):
        started = time.perf_counter()
        direct = simulate(grid, record=False)
        single_s.append(time.perf_counter() - started)
        swept = run_points(points, workers=workers, batch_missions=batch_missions, progress=False)
        cluster_s.append(swept.run_s)
        startup_s.append(swept.startup_s)
        batches = swept.batches
        worst = max(abs(swept.outcomes[i]["J"] / r.J - 1.0) for i, r in enumerate(direct))
        assert len(swept.outcomes) == len(grid) and worst < 1e-9, f"J differs by {worst:.2e}"
    figures = {
        "missions": len(grid),
        "workers": workers,
        "batches": batches,
        "single_batch_median_s": statistics.median(single_s),
        "cluster_median_s": statistics.median(cluster_s),
        "cluster_startup_median_s": statistics.median(startup_s),
        "single_batch_missions_per_s": len(grid) / statistics.median(single_s),
        "cluster_missions_per_s": len(grid) / statistics.median(cluster_s),
    }
    figures["speedup"] = figures["cluster_missions_per_s"] / figures["single_batch_missions_per_s"]
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())

    def runs(times: list[float]) -> str:
        return ", ".join(f"{t:.2f}" for t in times)

    print(f"Fig. 8 grid x {copies}: {len(grid)} missions x 300 s at dt = 0.01 s, {repeats} repeats, "
          f"{local_cores()} cores, load average {load}")
    print(f"  in-process, one batch:   median {figures['single_batch_median_s']:.2f} s "
          f"= {figures['single_batch_missions_per_s']:.1f} missions/s  (runs: {runs(single_s)})")
    print(f"  local cluster, {workers} workers: median {figures['cluster_median_s']:.2f} s "
          f"= {figures['cluster_missions_per_s']:.1f} missions/s in {batches} batches  (runs: {runs(cluster_s)}); "
          f"+ {figures['cluster_startup_median_s']:.1f} s cluster start-up")
    print(f"  cluster vs one batch:    {figures['speedup']:.2f}x  (same J to 1e-9 in every repeat)")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=None, help="local cluster size (default: every core)")
    parser.add_argument("--batch-missions", type=int, default=0, help="missions per task (default: auto)")
    parser.add_argument("--copies", type=int, default=1, help="fly the grid this many times over (a bigger sweep)")
    args = parser.parse_args()
    run(args.repeats, args.workers, args.batch_missions, args.copies)
