"""Benchmark: what each kind of mission process costs this machine's CPU, fitted to the model
of ``gcs.budget`` (issue 24, goal 3), and how well the model predicts whole missions.

Each run flies the benchmark's beacon mission (``bench/realtime_scale.scale_mission``: the paper's
configuration 4, 1 s broadcasts, 0.5 s delay, random starts within 5 m) with ``gcs.mission_runner``
for ``--duration-s`` of wall time, as ``LAYOUT:N:RATE_HZ[:SPEEDUP]`` says (``processes`` or
``fleet``, N vehicles, control at RATE_HZ, at SPEEDUP, default 1), and reads what every process used in flight from the summary (``budget``: the runner
reads each child's CPU time from ``/proc`` at mission time 0 and at the end).  Then, per process
kind, the model's coefficients by least squares over the ``--fit`` runs, and for every run the
model's prediction against what it used (the ``--check`` runs are not in the fit).  The load
average and the host's steal are printed with every run: this machine is shared.

``--write`` stores the fit in ``gcs/budget_costs.json`` (what ``mission run`` predicts with), with
the date, the machine and the runs it came from.

    python bench/budget_costs.py [--fit processes:3:50,processes:12:50,...] [--check fleet:40:50,...]
                                 [--duration-s 30] [--write]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from arguments import comma_separated
from fidelity import fly
from machine import StealMeter
from realtime_scale import QuietWaiter, load_text, scale_mission
from gcs.budget import COSTS_FILE, FEATURES, FIT_FRACTION, Costs, available_cores, fit, process_counts
from vehicle_agent.mission import with_overrides

#: Runs that vary what the model's features depend on: team size, control rate, layout.
FIT_RUNS = ("processes:3:50", "processes:3:50:4", "processes:3:50:8", "processes:12:50", "processes:12:20",
            "processes:20:50", "fleet:12:50", "fleet:24:20", "fleet:40:20")
CHECK_RUNS = ("processes:3:50:10", "processes:10:50", "fleet:20:50", "fleet:40:50", "fleet:100:20")


def parse_run(text: str) -> tuple[str, int, float, float]:
    """``LAYOUT:N:RATE_HZ[:SPEEDUP]`` -> ``(layout, N, rate_hz, speedup)``; ValueError if it is not one."""
    layout, n, rate, *speedup = text.split(":")
    if layout not in ("processes", "fleet") or len(speedup) > 1:
        raise ValueError(text)
    return layout, int(n), float(rate), float(speedup[0]) if speedup else 1.0


RUNS = comma_separated(parse_run, "runs LAYOUT:N:RATE_HZ[:SPEEDUP] (LAYOUT processes or fleet)",
                       lambda run: run[1] >= 1 and run[2] > 0 and run[3] > 0, "at least 1 vehicle at a positive rate")


def fly_one(layout: str, n: int, rate_hz: float, speedup: float, duration_s: float, folder: Path,
            waiter: QuietWaiter) -> dict:
    """One mission (``duration_s`` of mission time at ``speedup``); its row: the run's parameters,
    the per-process per cent of one core of each kind, the cores it used, the load and the steal."""
    load_before = waiter.wait()
    mission = with_overrides(scale_mission(n, duration_s * speedup), {"control.rate_hz": rate_hz})
    steal = StealMeter().start()
    summary, status = fly(mission, speedup, folder / f"{layout}-{n}-{rate_hz:g}-x{speedup:g}", sitl=layout)
    budget = summary.get("budget") or {}
    used = budget.get("measured_cores_by_kind") or {}
    counts = process_counts(n, layout)
    percent = {kind: 100.0 * used[kind] / counts[kind] for kind in counts if kind in used}
    return {"layout": layout, "vehicles": n, "rate_hz": rate_hz, "period_s": mission.comms.period_s, "speedup": speedup,
            "status": status, "percent": percent, "measured_cores": budget.get("measured_cores"),
            "load_before": load_before, "load_after": os.getloadavg(), "steal_percent": steal.percent()}


def predicted_cores(costs: Costs, row: dict) -> float:
    mission = with_overrides(scale_mission(row["vehicles"], 30.0), {"control.rate_hz": row["rate_hz"]})
    return costs.predict(mission, row["layout"], row["speedup"], cores=available_cores()).total_cores


def print_rows(costs: Costs, rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    print(f"{'run':>18s} {'exit':>4s} {'used':>6s} {'model':>6s} {'model/used':>10s}  per process, % of a core "
          f"(agent, vehicle or fleet, relay, target, logger)   load before -> after, steal")
    for row in rows:
        model = predicted_cores(costs, row)
        used = row["measured_cores"]
        kinds = " ".join(f"{kind} {row['percent'][kind]:.2f}" for kind in FEATURES if kind in row["percent"])
        ratio = f"{model / used:10.2f}" if used else f"{'n/a':>10s}"
        name = f"{row['layout']}:{row['vehicles']}:{row['rate_hz']:g}" + (f":{row['speedup']:g}" if row["speedup"] != 1 else "")
        print(f"{name:>18s} {row['status']:4d} "
              f"{used or float('nan'):6.2f} {model:6.2f} {ratio}  {kinds}   {load_text(row['load_before'])} -> "
              f"{load_text(row['load_after'])}, steal {row['steal_percent']:.1f} %")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fit", type=RUNS, default=RUNS(",".join(FIT_RUNS)),
                        help=f"the runs to fit the model to, LAYOUT:N:RATE_HZ,... (default: {','.join(FIT_RUNS)})")
    parser.add_argument("--check", type=RUNS, default=RUNS(",".join(CHECK_RUNS)),
                        help=f"runs to check the fitted model on, not fitted to (default: {','.join(CHECK_RUNS)})")
    parser.add_argument("--duration-s", type=float, default=30.0, help="mission time of each run")
    parser.add_argument("--write", action="store_true", help=f"store the fit in {COSTS_FILE.name}")
    parser.add_argument("--quiet-load", type=float, default=1.5, help="wait for the 1-minute load to fall below this")
    args = parser.parse_args(argv)
    cores = available_cores()
    print(f"budget costs: {cores} cores ({platform.processor() or platform.machine()}), beacon missions of "
          f"{args.duration_s:g} s of wall time; a team fits in {FIT_FRACTION:.0%} of the cores")
    waiter = QuietWaiter(args.quiet_load)
    with tempfile.TemporaryDirectory(prefix="budget-costs-") as folder:
        fitted_rows = [fly_one(*run, args.duration_s, Path(folder), waiter) for run in args.fit]
        coefficients = fit(fitted_rows)
        costs = Costs(coefficients, f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {cores} cores")
        print("\nfitted coefficients, % of one core at speedup 1:")
        for kind, values in coefficients.items():
            print(f"  {kind:8s} " + ", ".join(f"{name} {value:.4g}" for name, value in values.items()))
        print_rows(costs, fitted_rows, "fitted runs:")
        checked_rows = [fly_one(*run, args.duration_s, Path(folder), waiter) for run in args.check]
        if checked_rows:
            print_rows(costs, checked_rows, "checked runs (not in the fit):")
    if args.write:
        COSTS_FILE.write_text(json.dumps({
            "measured": costs.measured, "by": "bench/budget_costs.py", "cores": cores,
            "machine": platform.processor() or platform.machine(), "coefficients": coefficients,
            "runs": fitted_rows, "checked": checked_rows}, indent=1) + "\n", encoding="utf-8")
        print(f"\nwrote {COSTS_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
