"""Benchmark: start-up of a multi-process mission (issue 6, item 3).

For each team size N (``--vehicles``, default 3, 10, 20, 40) a short beacon mission
(``bench/realtime_scale.scale_mission``, ``--duration-s`` 5 s) is flown with ``run_mission`` and
timed from the call (before any process is spawned) to

* every process loaded (the runner's ``startup.all_loaded_s``: each child's ready marker);
* every agent streaming setpoints (its first setpoint: ``first_setpoint_s`` in its stats), the
  target: under 3 s for N = 3;
* every agent "flying" (armed, in the profile's mode: ``flying_since_s``), which takes a
  further ``PRE_SWITCH_STREAM_S`` (1 s) of streaming before the mode switch, and a round trip.

The runner sets mission time 0 once every process is loaded, ``PREFLIGHT_WALL_S`` ahead, and at
least ``--lead-s`` (default the runner's ``STARTUP_WALL_S``) after launch: the "lead" column is
what it chose, and the next says whether every agent was flying by then.  ``--lead-s 30`` shows
the start-up alone, with nothing else running.  Load averages are printed before and after each N.

    python bench/startup.py [--vehicles 3,10,20,40] [--lead-s S] [--duration-s 5]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

from gcs.mission_plan import STARTUP_WALL_S
from fidelity import fly
from realtime_scale import TEAM_SIZES, QuietWaiter, parse_team_sizes, agent_stats, load_text, scale_mission

TARGET_READY_S = 3.0


def startup_figures(vehicles: int, lead_s: float, duration_s: float, out_dir: Path) -> dict:
    """Fly one short mission of ``vehicles``; when (wall s after the call) each agent sent its
    first setpoint and reached "flying", and the lead."""
    load_before = os.getloadavg()
    started_unix_s = time.time()
    summary, status = fly(scale_mission(vehicles, duration_s), 1.0, out_dir, startup_wall_s=lead_s)
    epoch_unix_s = (summary.get("cost") or {}).get("epoch_unix_s", math.nan)
    all_loaded_s = (summary.get("startup") or {}).get("all_loaded_s", math.nan)

    def after_start(stats: dict, key: str) -> float:
        mission_s = stats.get(key)
        return math.nan if mission_s is None else epoch_unix_s + mission_s - started_unix_s

    agents = agent_stats(out_dir, vehicles)
    streaming = [after_start(stats, "first_setpoint_s") for stats in agents]
    flying = [after_start(stats, "flying_since_s") for stats in agents]
    # (an agent that never got there is NaN, and makes "all" NaN)
    return {"vehicles": vehicles, "status": status, "lead_s": epoch_unix_s - started_unix_s, "all_loaded_s": all_loaded_s,
            "all_streaming_s": _latest(streaming), "first_streaming_s": min(streaming),
            "all_flying_s": _latest(flying), "never_flying": sum(math.isnan(t) for t in flying),
            "load_before": load_before, "load_after": os.getloadavg()}


def _latest(times_s: list[float]) -> float:
    return math.nan if any(math.isnan(t) for t in times_s) else max(times_s)


def run(team_sizes: tuple[int, ...] = TEAM_SIZES, lead_s: float = STARTUP_WALL_S,
        duration_s: float = 5.0, quiet_load: float = 1.5, max_wait_s: float = 600.0) -> list[dict]:
    waiter = QuietWaiter(quiet_load, max_wait_s)
    print(f"start-up: beacon missions of {duration_s:g} s, least lead {lead_s:g} s; wall seconds after run_mission() "
          "is called")
    print("    N   all loaded   first agent streaming   all streaming   all flying   lead s   flying by t = 0   "
          "load before -> after")
    rows = []
    for vehicles in team_sizes:
        waiter.wait()
        with tempfile.TemporaryDirectory(prefix=f"startup-{vehicles}-") as tmp:
            row = startup_figures(vehicles, lead_s, duration_s, Path(tmp) / "run")
        rows.append(row)
        in_time = "yes" if row["all_flying_s"] <= row["lead_s"] else "NO"
        notes = []
        if vehicles == 3:
            notes.append(f"target {TARGET_READY_S:g} s: {'met' if row['all_streaming_s'] < TARGET_READY_S else 'NOT met'}")
        if row["never_flying"]:
            notes.append(f"{row['never_flying']} agents never flying")
        if row["status"] != 0:
            notes.append(f"runner exit status {row['status']}")
        print(f"  {vehicles:3d}   {row['all_loaded_s']:10.2f}   {row['first_streaming_s']:21.2f}   {row['all_streaming_s']:13.2f}   "
              f"{row['all_flying_s']:10.2f}   {row['lead_s']:6.2f}   {in_time:>15s}   "
              f"{load_text(row['load_before'])} -> {load_text(row['load_after'])}"
              f"{'  (' + '; '.join(notes) + ')' if notes else ''}", flush=True)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=parse_team_sizes, default=TEAM_SIZES, help="team sizes (default: 3,10,20,40)")
    parser.add_argument("--lead-s", type=float, default=STARTUP_WALL_S,
                        help="least wall seconds from launch to mission time 0 (default: the runner's, %(default)s)")
    parser.add_argument("--duration-s", type=float, default=5.0, help="mission time flown (default: %(default)s)")
    parser.add_argument("--quiet-load", type=float, default=1.5, help="wait for a load average below this first")
    parser.add_argument("--max-wait-s", type=float, default=600.0, help="total waiting for quiet (default: %(default)s)")
    args = parser.parse_args()
    run(args.vehicles, args.lead_s, args.duration_s, args.quiet_load, args.max_wait_s)
