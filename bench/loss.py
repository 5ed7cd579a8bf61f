"""The cost of random message loss and jitter: J against loss and jitter, both laws, both estimators.

The seed paper names random dropouts as future work.  This flies the paper's configuration 4
(``missions/paper/{klein,beacon}-both.yaml``: periodic 1 s broadcasts, 0.5 s delay, steering lag
tau = 1 s) in the in-process simulator with ``comms.loss`` in {0, 0.1, 0.3, 0.5} (independently per
receiver) and ``comms.jitter_s`` in {0, 0.5, 1.0} s (uniform extra delay, up to the broadcast
period), for the hold and predict estimators, each from ``--seeds`` random starts
(``gcs.paper.random_variants``: the same starts in every cell), all in one vectorised batch
(``sitl.simulator.simulate``), and prints the mean J (and its standard error) per cell, and
each cell's change against its lossless, jitter-free one, start by start.

    python bench/loss.py [--seeds 10] [--duration-s 300] [--json FILE]

The loss and jitter draws come from each mission's seed (``sitl.broadcast_model``), so a cell
differs from another only by its comms; a random start is the same in every cell.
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

LOSSES = (0.0, 0.1, 0.3, 0.5)
JITTERS_S = (0.0, 0.5, 1.0)
ESTIMATORS = ("hold", "predict")
CONFIGURATION = "both"


def loss_missions(seeds: int, duration_s: float | None = None) -> list[tuple[tuple, object]]:
    """``[((law, estimator, jitter_s, loss), mission), ...]``: every cell from every random start."""
    base = paper_missions()
    cells = []
    for law in LAWS:
        mission = base[(law, CONFIGURATION)]
        if duration_s is not None:
            mission = with_overrides(mission, {"duration_s": duration_s})
        starts = random_variants(mission, range(1, seeds + 1))
        for estimator in ESTIMATORS:
            for jitter_s in JITTERS_S:
                for loss in LOSSES:
                    overrides = {"control.estimator": estimator, "comms.jitter_s": jitter_s, "comms.loss": loss}
                    cells += [((law, estimator, jitter_s, loss), with_overrides(start, overrides)) for start in starts]
    return cells


def _mean_sem(values: np.ndarray) -> tuple[float, float]:
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0


def run(seeds: int, duration_s: float | None = None) -> list[dict]:
    """One row per (law, estimator, jitter, loss): mean J over the starts with its standard error,
    and the change of J against the lossless, jitter-free cell of the same law and estimator,
    start by start (paired: the starts are the same), in per cent, mean and standard error."""
    cells = loss_missions(seeds, duration_s)
    results = simulate([mission for _, mission in cells], record=False)
    by_cell: dict[tuple, list[float]] = {}
    for (key, _), result in zip(cells, results):
        by_cell.setdefault(key, []).append(result.J)
    rows = []
    for (law, estimator, jitter_s, loss), values in by_cell.items():
        v = np.asarray(values)
        reference = np.asarray(by_cell[(law, estimator, 0.0, 0.0)])
        j_mean, j_sem = _mean_sem(v)
        change_mean, change_sem = _mean_sem(100.0 * (v / reference - 1.0))
        rows.append({"law": law, "estimator": estimator, "jitter_s": jitter_s, "loss": loss, "n": len(v),
                     "J_mean": j_mean, "J_sem": j_sem, "change_pct_mean": change_mean, "change_pct_sem": change_sem})
    return rows


def table(rows: list[dict]) -> str:
    """Markdown: a line per law, estimator and jitter; a column per loss: mean J ± s.e. (the paired
    change against the lossless, jitter-free cell of that law and estimator, % ± s.e.)."""
    lookup = {(r["law"], r["estimator"], r["jitter_s"], r["loss"]): r for r in rows}
    header = "| law | estimator | jitter s | " + " | ".join(f"loss {p:g}" for p in LOSSES) + " |"
    lines = [header, "|" + "---|" * (3 + len(LOSSES))]
    for law in LAWS:
        for estimator in ESTIMATORS:
            for jitter_s in JITTERS_S:
                cells = []
                for loss in LOSSES:
                    r = lookup[(law, estimator, jitter_s, loss)]
                    cells.append(f"{r['J_mean']:.2f} ± {r['J_sem']:.2f} ({r['change_pct_mean']:+.0f} ± {r['change_pct_sem']:.0f} %)")
                lines.append(f"| {law} | {estimator} | {jitter_s:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="random starts per cell (default: %(default)s)")
    parser.add_argument("--duration-s", type=float, default=None, help="shorten the missions (default: 300 s)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = parser.parse_args()
    started = time.monotonic()
    rows = run(args.seeds, args.duration_s)
    print(table(rows))
    print(f"\n{len(rows)} cells x {args.seeds} random starts in {time.monotonic() - started:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
