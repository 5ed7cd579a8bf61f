"""Which calibrated parameters move J: the simulator on runs as flown, with each parameter of the
fit (``gcs.calibration``) added in turn and each left out of the full set, beside the stack's J.

    python bench/calibration_terms.py RUN_DIR [RUN_DIR ...]

For each run (a ``swarmtrack mission run`` folder: its tlog, mission.yaml, cost.json and
summary.json) it prints the fit table, then J of the simulator from the run's own start states
(``gcs.fidelity.flown_starts``) with: the file's lag, the airframe's table lag
(``FITTED_TAU_S``), the fitted lag alone, then +dead time, +gain, +speed, +ramp, +bias
(cumulative), then the block ``calibrate`` writes (``BLOCK_KEYS``) and it without each of its
keys or with each other; each with its ratio to the stack's J.  Then how far (mean over the
vehicles, m) the simulator's vehicles are from where the stack's were (its ``mission.rrd``) at
``TRACK_TIMES_S`` with the file's lag, the table's, calibrated, and calibrated with or without the gain: on a long mission J is chaotic
(a 0.1 % change of one gain moves it by 25 % on the 150 s copter team), the first seconds are not.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.calibration import BLOCK_KEYS, calibrate, calibration_block, table  # noqa: E402
from gcs.fidelity import flown_starts  # noqa: E402
from gcs.mission_summary import FITTED_TAU_S  # noqa: E402
from sitl.simulator import simulate  # noqa: E402
from vehicle_agent.mission import with_overrides  # noqa: E402

TRACK_TIMES_S = (2.0, 5.0, 10.0, 20.0, 30.0)
ORDER = ("steering_tau_s", "dead_time_s", "turn_rate_gain", "speed_m_s", "speed_ramp_tau_s", "turn_rate_bias_rad_s")


def main(runs: list[str]) -> int:
    for run in map(Path, runs):
        mission, fits, problems = calibrate(run)
        summary = json.loads((run / "summary.json").read_text())
        cost = json.loads((run / "cost.json").read_text())
        j_stack = summary["J"]
        print(f"{run}: {summary.get('autopilot')}, {mission.vehicle_count} vehicles, {mission.duration_s:g} s, "
              f"stack J {j_stack:.3f}")
        print(table(fits, problems))
        if problems:
            continue
        start = with_overrides(mission, {"vehicles.initial": flown_starts(mission, cost)})
        cases = {"file lag": start,
                 f"table lag {FITTED_TAU_S.get(summary.get('autopilot'), mission.vehicles.steering_tau_s)}":
                 with_overrides(start, {"vehicles.steering_tau_s":
                                        FITTED_TAU_S.get(summary.get("autopilot"), mission.vehicles.steering_tau_s)})}
        for i in range(1, len(ORDER) + 1):
            cases["+".join(ORDER[:i])] = with_overrides(start, {"vehicles.calibration":
                                                                calibration_block(fits, ORDER[:i])})
        cases[f"the block ({', '.join(BLOCK_KEYS)})"] = with_overrides(
            start, {"vehicles.calibration": calibration_block(fits, BLOCK_KEYS)})
        for key in ORDER:
            keys = tuple(k for k in BLOCK_KEYS if k != key) if key in BLOCK_KEYS else BLOCK_KEYS + (key,)
            cases[f"the block {'without' if key in BLOCK_KEYS else 'with'} {key}"] = with_overrides(
                start, {"vehicles.calibration": calibration_block(fits, keys)})
        results = simulate(list(cases.values()), record_period_s=0.1)
        for (name, _), result in zip(cases.items(), results):
            print(f"  {name:80s} J {result.J:7.3f}  stack/sim {j_stack / result.J:6.3f}")
        by_name = dict(zip(cases, results))
        block_name = f"the block ({', '.join(BLOCK_KEYS)})"
        _tracks(run / "mission.rrd", mission, {"file lag": results[0], "table lag": results[1],
                                               "calibrated": by_name[block_name],
                                               **{name[len("the block "):]: result for name, result in by_name.items()
                                                  if name.endswith(" turn_rate_gain") and name.startswith("the block ")}})
    return 0


def _tracks(recording_path: Path, mission, results: dict) -> None:
    """Mean distance (m) between the stack's vehicles (the recording's positions) and each
    simulation's, at ``TRACK_TIMES_S``."""
    import numpy as np

    from gcs.recording_reader import read_recording

    recording = read_recording(recording_path)
    for t in (t for t in TRACK_TIMES_S if t <= mission.duration_s):
        distances = {}
        for name, result in results.items():
            k = np.searchsorted(result.time_s, t - 1e-6)
            errors = []
            for v in range(mission.vehicle_count):
                entity = recording[f"/map/vehicles/{v + 1}/position"]
                i = min(np.searchsorted(entity.times_s, t - 1e-6), len(entity.times_s) - 1)
                errors.append(abs(complex(*entity.columns["Points2D:positions"][i][0]) - result.position_m[k, v]))
            distances[name] = float(np.mean(errors))
        print(f"  t {t:5.1f} s: stack-sim distance " + ", ".join(f"{n} {d:.2f} m" for n, d in distances.items()))


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
