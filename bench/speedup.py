"""Benchmark: how much faster than real time the multi-process stack flies (issue 6, item 2).

The shipped ``missions/default.yaml`` (three vehicles, beacon, 0.5 s delay, tau = 1 s, 150 s)
is flown by ``run_mission`` at each ``--speedups`` (2, 3, 5, 10; 1 costs 150 s of wall time and
is left out unless asked for) and compared with ``simulate()`` on the same file
(``bench/fidelity.stack_vs_simulator``).  A speed-up holds when

* J agrees with the simulator's within 2 % (the CI tolerance of ``tests/gcs/test_mission_run.py``);
* every agent missed under 1 % of its control ticks (``vehicle_agent.timing.TickAccounting``:
  at speed-up K the control period is 20 ms / K of wall time).

Per speed-up it prints both J, their ratio, the worst agent's missed ticks and tick lateness
(p99, wall ms), the relay's p99 delay error (wall ms; in mission time it is K times that), the
wall time and the load averages; then the largest speed-up that holds.

    python bench/speedup.py [--speedups 2,3,5,10] [--mission missions/default.yaml]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path

from arguments import comma_separated
from fidelity import stack_vs_simulator
from realtime_scale import MISSED_LIMIT_PERCENT, QuietWaiter, agent_stats, load_text, logger_figures, relay_p99_ms, \
    tick_figures
from sitl.simulator import simulate
from vehicle_agent.mission import load_mission

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MISSION = REPO / "missions" / "default.yaml"
SPEEDUPS = (2.0, 3.0, 5.0, 10.0)
J_TOLERANCE = 0.02


def holds(row: dict, duration_s: float) -> bool:
    """J (over the whole mission) within 2 % of the simulator's and under 1 % of ticks missed
    (worst agent)."""
    covered = (row["logger"]["last_sample_s"] or 0.0) >= duration_s - 1.0
    return (row["status"] == 0 and row["ratio"] is not None and abs(row["ratio"] - 1.0) <= J_TOLERANCE and covered
            and row["ticks"]["missed_percent_max"] < MISSED_LIMIT_PERCENT)


def run(speedups: tuple[float, ...] = SPEEDUPS, mission_path: Path = DEFAULT_MISSION, quiet_load: float = 1.5,
        max_wait_s: float = 600.0) -> list[dict]:
    mission = load_mission(mission_path)
    (sim,) = simulate([mission], record=False)
    waiter = QuietWaiter(quiet_load, max_wait_s)
    print(f"speed-up: {mission.name} ({mission.vehicle_count} vehicles, {mission.duration_s:g} s), simulator J {sim.J:.4f}; "
          f"holds = |ratio - 1| <= {100 * J_TOLERANCE:g} % and missed ticks < {MISSED_LIMIT_PERCENT:g} %")
    print("  speed-up   J stack    ratio   missed ticks %   tick late p99 ms   relay p99 ms   J over s   logger drops   "
          "wall s   holds   load before -> after")
    rows = []
    for speedup in speedups:
        load_before = waiter.wait()
        with tempfile.TemporaryDirectory(prefix=f"speedup-{speedup:g}-") as tmp:
            out_dir = Path(tmp) / "run"
            row, summary = stack_vs_simulator(mission, speedup, out_dir, j_sim=sim.J)
            row.update(speedup=speedup, ticks=tick_figures(agent_stats(out_dir, mission.vehicle_count)),
                       relay_p99_ms=relay_p99_ms(summary), logger=logger_figures(summary.get("cost") or {}),
                       load_before=load_before, load_after=os.getloadavg())
        row["holds"] = holds(row, mission.duration_s)
        rows.append(row)
        ratio = math.nan if row["ratio"] is None else row["ratio"]
        j_stack = math.nan if row["J_stack"] is None else row["J_stack"]
        print(f"  {speedup:8g}   {j_stack:7.4f}   {ratio:6.4f}   {row['ticks']['missed_percent_max']:14.3f}   "
              f"{row['ticks']['late_p99_ms_max']:16.3f}   {row['relay_p99_ms']:12.3f}   "
              f"{row['logger']['last_sample_s'] or math.nan:8.1f}   {row['logger']['kernel_drops']!s:>12s}   {row['wall_s']:6.1f}   "
              f"{'yes' if row['holds'] else 'NO':>5s}   {load_text(row['load_before'])} -> {load_text(row['load_after'])}",
              flush=True)
    holding = [r["speedup"] for r in rows if r["holds"]]
    print(f"largest speed-up that holds: {max(holding) if holding else 'none'}")
    return rows


_speedups = comma_separated(float, "speed-ups", lambda v: v > 0, "> 0")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speedups", type=_speedups, default=SPEEDUPS, help="speed-ups to fly (default: 2,3,5,10)")
    parser.add_argument("--mission", type=Path, default=DEFAULT_MISSION, help="mission file (default: %(default)s)")
    parser.add_argument("--quiet-load", type=float, default=1.5, help="wait for a load average below this first")
    parser.add_argument("--max-wait-s", type=float, default=600.0, help="total waiting for quiet (default: %(default)s)")
    args = parser.parse_args()
    run(args.speedups, args.mission, args.quiet_load, args.max_wait_s)
