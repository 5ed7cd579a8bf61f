"""Benchmark: the paper's Fig. 8 grid in the in-process simulator, both engines (issue 13, goal 5).

8 delays x 8 steering time constants x 2 laws = 128 missions of 300 s at dt = 0.01 s (30 000
steps each, control at 50 Hz).  In the same run, medians of ``--repeats``:

* the naive loop: the numpy engine on one mission alone, times 128 (the baseline of the goal);
* the numpy engine on the whole grid as one batch;
* the numba engine on the whole grid as one batch, on one thread and on every core;
* whether the numba engine's J equals the numpy engine's on every mission (largest relative
  difference; the goal allows 1e-9);
* what the numba engine costs: its first call in a new process with an empty cache (compiling
  the kernel), with the cache, and the installed size of numba and llvmlite.

Goal: the grid in one batch at least 250x faster than the naive loop.

    python bench/sweep.py [--repeats 3] [--no-compile]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gcs.paper import FIG8_DELAYS_S, FIG8_TAUS_S, LAWS, fig8_grid
from sitl import simulator_kernel
from sitl.simulator import simulate

GOAL_SPEEDUP = 250.0
J_RELATIVE = 1e-9
FIRST_CALL = """
import time
started = time.perf_counter()
from sitl.simulator import simulate
from vehicle_agent.mission import load_mission
mission = load_mission({mission!r})
simulate([mission], record=False, engine="numba")
print(time.perf_counter() - started)
"""


def _timed(function) -> tuple[float, object]:
    started = time.perf_counter()
    value = function()
    return time.perf_counter() - started, value


def _installed_mb(package: str) -> float:
    spec = importlib.util.find_spec(package)
    if spec is None or spec.origin is None:
        return float("nan")
    root = Path(spec.origin).parent
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6


def first_call_s(cache_dir: str) -> float:
    """Seconds from a new interpreter's first import to the end of one numba mission."""
    mission = str(Path(__file__).resolve().parents[1] / "missions" / "default.yaml")
    out = subprocess.run([sys.executable, "-c", FIRST_CALL.format(mission=mission)], check=True, text=True,
                         capture_output=True, env={**os.environ, "NUMBA_CACHE_DIR": cache_dir})
    return float(out.stdout.strip().splitlines()[-1])


def run(repeats: int = 3, compile_cost: bool = True) -> dict:
    grid = fig8_grid()
    assert len(grid) == len(FIG8_DELAYS_S) * len(FIG8_TAUS_S) * len(LAWS) == 128
    if not simulator_kernel.AVAILABLE:
        raise SystemExit("bench/sweep.py compares both engines: pip install -e '.[fast]' first")
    load_before = os.getloadavg()
    simulate(grid[:1], record=False, engine="numba")  # compile (or load the cache) outside the timings
    times: dict[str, list[float]] = {"one mission, numpy": [], "grid, numpy": [], "grid, numba, 1 thread": [],
                                     "grid, numba": []}
    worst_relative = 0.0
    for _ in range(repeats):  # interleaved, so a load spike hits every variant alike
        times["one mission, numpy"].append(_timed(lambda: simulate(grid[:1], record=False, engine="numpy"))[0])
        elapsed, reference = _timed(lambda: simulate(grid, record=False, engine="numpy"))
        times["grid, numpy"].append(elapsed)
        times["grid, numba, 1 thread"].append(
            _timed(lambda: simulate(grid, record=False, engine="numba", threads=1))[0])
        elapsed, fast = _timed(lambda: simulate(grid, record=False, engine="numba"))
        times["grid, numba"].append(elapsed)
        worst_relative = max([worst_relative] + [abs(a.J - b.J) / abs(b.J) for a, b in zip(fast, reference)])
    load_after = os.getloadavg()
    median = {name: statistics.median(values) for name, values in times.items()}
    naive_s = median["one mission, numpy"] * len(grid)
    figures = {
        "missions": len(grid),
        "repeats": repeats,
        "median_s": median,
        "runs_s": times,
        "naive_loop_s": naive_s,
        "speedup_vs_naive": {name: naive_s / median[name] for name in median if name.startswith("grid")},
        "worst_J_relative_difference": worst_relative,
        "threads": simulator_kernel.numba.get_num_threads(),
        "load_average": [load_before, load_after],
        "installed_mb": {"numba": _installed_mb("numba"), "llvmlite": _installed_mb("llvmlite")},
    }

    print(f"Fig. 8 grid: {len(grid)} missions x 300 s at dt = 0.01 s, {repeats} interleaved repeats, "
          f"load average {load_before[0]:.2f} -> {load_after[0]:.2f}")
    print(f"  naive loop (numpy, one mission x {len(grid)}):  ~{naive_s:.0f} s  "
          f"(one mission: median {median['one mission, numpy']:.2f} s)")
    for name in ("grid, numpy", "grid, numba, 1 thread", "grid, numba"):
        label = name if name != "grid, numba" else f"grid, numba, {figures['threads']} threads"
        runs = ", ".join(f"{t:.2f}" for t in times[name])
        print(f"  {label + ':':28s} median {median[name]:6.2f} s  ({runs})  "
              f"{figures['speedup_vs_naive'][name]:5.0f}x the naive loop")
    print(f"  numba against numpy, grid batch: {median['grid, numpy'] / median['grid, numba, 1 thread']:.1f}x on one "
          f"thread, {median['grid, numpy'] / median['grid, numba']:.1f}x on {figures['threads']}")
    equal = worst_relative <= J_RELATIVE
    print(f"  J, numba vs numpy, worst relative difference over the grid: {worst_relative:.1e} "
          f"({'within' if equal else 'NOT within'} {J_RELATIVE:g})")
    best = max(figures["speedup_vs_naive"].values())
    print(f"  goal, >= {GOAL_SPEEDUP:.0f}x the naive loop in one batch: {'met' if best >= GOAL_SPEEDUP else 'NOT met'} "
          f"({best:.0f}x)")
    if compile_cost:
        with tempfile.TemporaryDirectory() as cache:
            cold = first_call_s(cache)
            warm = first_call_s(cache)
        figures["first_call_s"] = {"empty_cache": cold, "cached": warm}
        print(f"  numba's cost: first mission in a new process {cold:.1f} s with an empty cache (compiling), "
              f"{warm:.2f} s cached; installed numba {figures['installed_mb']['numba']:.0f} MB + llvmlite "
              f"{figures['installed_mb']['llvmlite']:.0f} MB")
    return figures


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-compile", action="store_true", help="skip timing the cold compile (~20 s)")
    args = parser.parse_args()
    run(args.repeats, compile_cost=not args.no_compile)
