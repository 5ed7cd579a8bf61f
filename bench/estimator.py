"""What ``control.estimator: predict`` does to the cost under delay, for both laws (in-process).

For each law, from the paper's configuration 4 (broadcast every 1 s, steering lag tau = 1 s) at
delays 0 .. 1 s, J with ``hold`` (the paper: use the last message as it is) and with ``predict``
(carry each neighbour's last state forward to now along its arc, with its reported turn rate,
and the target along its reported velocity), against J with continuous communication (period 0,
no delay; the same lag).  Each figure is the mean over the paper-like start and ``--seeds``
random starts (``gcs.paper.random_variants``).  The issue's target: beacon law, ``predict``,
J within 1.1x of continuous communication for every delay up to 1 s (``hold`` about 2x).

    python bench/estimator.py [--seeds 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gcs.paper import LAWS, paper_missions, random_variants
from sitl.simulator import simulate
from vehicle_agent.mission import with_overrides

DELAYS_S = (0.0, 0.25, 0.5, 0.75, 1.0)
ESTIMATORS = ("hold", "predict")
TARGET_RATIO = 1.1


def run(seeds: int = 10) -> dict:
    base = paper_missions()
    cases, missions = [], []
    for law in LAWS:
        both = base[(law, "both")]
        starts = [both] + random_variants(both, range(1, seeds + 1))
        continuous = [with_overrides(m, {"comms.period_s": 0.0, "comms.delay_s": 0.0}) for m in starts]
        cases.append((law, "continuous", None, len(missions), len(starts)))
        missions += continuous
        for estimator in ESTIMATORS:
            for delay_s in DELAYS_S:
                cases.append((law, estimator, delay_s, len(missions), len(starts)))
                missions += [with_overrides(m, {"comms.delay_s": delay_s, "control.estimator": estimator})
                             for m in starts]
    started = time.perf_counter()
    results = simulate(missions, record=False)
    wall_s = time.perf_counter() - started
    J = np.array([r.J for r in results])
    table: dict = {}
    for law, estimator, delay_s, first, count in cases:
        table.setdefault(law, {})[(estimator, delay_s)] = float(J[first:first + count].mean())
    print(f"{len(missions)} missions of 300 s ({1 + seeds} starts per figure) in {wall_s:.1f} s")
    print("mean J, and its ratio to continuous communication")
    rows = []
    for law in LAWS:
        continuous = table[law][("continuous", None)]
        print(f"\n{law}: continuous communication J = {continuous:.3f}")
        print(f"  {'delay s':>7s}  {'hold':>14s}  {'predict':>14s}  predict/hold")
        for delay_s in DELAYS_S:
            hold, predict = table[law][("hold", delay_s)], table[law][("predict", delay_s)]
            rows.append({"law": law, "delay_s": delay_s, "J_hold": hold, "J_predict": predict,
                         "J_continuous": continuous, "ratio_hold": hold / continuous,
                         "ratio_predict": predict / continuous})
            print(f"  {delay_s:7.2f}  {hold:7.3f} ({hold / continuous:4.2f}x)  {predict:7.3f} ({predict / continuous:4.2f}x)"
                  f"  {predict / hold:5.2f}")
    worst = max(r["ratio_predict"] for r in rows if r["law"] == "beacon")
    print(f"\nbeacon, predict, delays up to 1 s: worst {worst:.2f}x continuous "
          f"(target {TARGET_RATIO}x: {'met' if worst <= TARGET_RATIO else 'NOT met'})")
    return {"rows": rows, "seeds": seeds, "missions": len(missions), "wall_s": wall_s, "beacon_worst_predict_ratio": worst}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="random starts besides the paper-like one")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    figures = run(args.seeds)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
