"""Fidelity: J from the multi-process SITL stack against J from the in-process simulator.

For each of the paper's scenarios (``missions/paper/*.yaml``, or the files given), runs
``swarmtrack sim`` and ``swarmtrack mission run --speedup K`` on the same file and prints both
J, their ratio, and the stack's delivery figures.  Klein's law with steering lag is close to
chaotic (a 1 um change moves J by 10-13 %, see logs/paper/results.md), so agreement is only
expected for the other configurations.

    python bench/fidelity.py [--speedup 10] [--duration-s 300] [--set KEY=VALUE ...] [MISSION.yaml ...]

``--set control.estimator=predict`` (any dotted mission key, repeatable) flies every file so.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import yaml

from gcs.mission_runner import run_mission
from sitl.simulator import simulate
from vehicle_agent.mission import Mission, load_mission, with_overrides

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper"


def fly(mission: Mission, speedup: float, out_dir: Path, **run_options) -> tuple[dict, int]:
    """Fly ``mission`` on the multi-process stack (``gcs.mission_runner.run_mission``, no progress
    bar) into ``out_dir``: ``(summary, exit status)``.  ``run_options``: more of its keywords.  A
    bench measures what the machine does, so a team over its CPU budget is flown, not refused
    (``over_budget``, unless given)."""
    run_options.setdefault("over_budget", True)
    return run_mission(mission, out_dir / "mission.yaml", out_dir, speedup=speedup, progress=False, **run_options)


def stack_vs_simulator(mission: Mission, speedup: float, out_dir: Path, j_sim: float | None = None) -> tuple[dict, dict]:
    """J of ``mission`` from ``simulate()`` (or ``j_sim``, if already known) and from the stack at
    ``speedup`` (flown into ``out_dir``): ``(row, summary)``, the row with both J, their ratio,
    wall time, relay deliveries and the relay's p99 delay error (ms)."""
    if j_sim is None:
        (sim,) = simulate([mission], record=False)
        j_sim = sim.J
    summary, status = fly(mission, speedup, out_dir)
    relay = summary.get("relay") or {}
    j_stack = summary.get("J")
    row = {"mission": mission.name, "J_sim": j_sim, "J_stack": j_stack, "status": status,
           "ratio": (j_stack / j_sim) if j_stack else None, "wall_s": summary["wall_time_s"],
           "delivered": relay.get("totals", {}).get("delivered"),
           "delay_p99_ms": relay.get("delay_error_ms", {}).get("p99")}
    return row, summary


def run(files: list[Path], speedup: float, duration_s: float | None, overrides: dict | None = None) -> list[dict]:
    rows = []
    print(f"{'mission':28s} {'J sim':>8s} {'J stack':>8s} {'ratio':>7s}  wall s  delivered  p99 delay err ms")
    for path in files:
        mission = load_mission(path)
        if duration_s is not None:
            mission = with_overrides(mission, {"duration_s": duration_s})
        if overrides:
            mission = with_overrides(mission, overrides)
        with tempfile.TemporaryDirectory() as tmp:
            row, _ = stack_vs_simulator(mission, speedup, Path(tmp) / "run")
        rows.append(row)
        ratio = f"{row['ratio']:.3f}" if row["ratio"] else "n/a"
        j_stack = row["J_stack"]
        print(f"{mission.name:28s} {row['J_sim']:8.3f} {j_stack if j_stack is not None else float('nan'):8.3f} {ratio:>7s}  "
              f"{row['wall_s']:6.1f}  {row['delivered']}  {row['delay_p99_ms']}")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("missions", nargs="*", type=Path)
    parser.add_argument("--speedup", type=float, default=10.0)
    parser.add_argument("--duration-s", type=float, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a mission key in every file (YAML value), e.g. control.estimator=predict")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    files = args.missions or sorted(PAPER.glob("*.yaml"))
    overrides = {key: yaml.safe_load(value) for key, _, value in (item.partition("=") for item in args.set)}
    rows = run(files, args.speedup, args.duration_s, overrides)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
