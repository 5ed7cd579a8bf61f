"""Which missions are chaotic: the simulator's J from starts moved by 1 mm, 1 cm and 10 cm.

For each mission file (default: every shipped one under ``missions/`` but the sweeps), flies the
in-process simulator from its own starts and from ``--samples`` starts moved by Gaussian noise
of each size (position sigma on each axis; heading sigma a fifth of it in mrad per cm:
1 mm / 0.2 mrad, 1 cm / 2 mrad, 10 cm / 20 mrad) and prints J and the 5-95 % range of each as a
share of the median.  A mission whose range at 1 cm is more than 2 % of J is one where a single
stack J cannot be compared with a single simulator J (docs/fidelity.md): only distributions can.

    python bench/chaos.py [--samples 64] [--duration-s S] [MISSION.yaml ...]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from gcs.fidelity import start_spread
from sitl.simulator import simulate
from vehicle_agent.mission import load_mission, with_overrides

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
#: (position sigma m, heading sigma rad) of each perturbation
SIZES = ((0.001, 0.0002), (0.01, 0.002), (0.1, 0.02))
#: A 5-95 % range wider than this share of the median at 1 cm: chaotic at that scale.
CHAOTIC_SHARE = 0.02


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("missions", nargs="*", type=Path)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--duration-s", type=float, default=None, help="fly every mission this long instead")
    args = parser.parse_args()
    paths = args.missions or sorted(p for p in MISSIONS.rglob("*.yaml") if "sweeps" not in p.parts)
    print(f"{'mission':34s} {'J':>8s} " + " ".join(f"{f'{1000 * s:g} mm 5-95 %':>24s}" for s, _ in SIZES) + "  verdict")
    for path in paths:
        mission = load_mission(path)
        if args.duration_s:
            mission = with_overrides(mission, {"duration_s": args.duration_s})
        started = time.perf_counter()
        (own,) = simulate([mission], record=False)
        cells, shares = [], []
        for position_sigma_m, heading_sigma_rad in SIZES:
            spread = start_spread(mission, position_sigma_m=position_sigma_m, heading_sigma_rad=heading_sigma_rad,
                                  samples=args.samples)
            share = (spread["J_p95"] - spread["J_p5"]) / spread["J_median"]
            shares.append(share)
            cells.append(f"{spread['J_p5']:8.3f}..{spread['J_p95']:<8.3f}({100 * share:4.1f} %)")
        verdict = "chaotic" if shares[1] > CHAOTIC_SHARE else "not chaotic"
        name = str(path.relative_to(MISSIONS)) if path.is_relative_to(MISSIONS) else str(path)
        print(f"{name:34s} {own.J:8.3f} " + " ".join(f"{c:>24s}" for c in cells)
              + f"  {verdict} ({mission.duration_s:g} s, {time.perf_counter() - started:.0f} s to fly)", flush=True)


if __name__ == "__main__":
    main()
