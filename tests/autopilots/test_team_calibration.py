"""The simulator calibrated from a real ArduCopter team's own flight (``gcs.calibration``,
``swarmtrack calibrate``): two ArduCopter SITL quads fly the shipped copter team (25 s), and the
summary's as-flown simulation uses the fit from the run's tlog.  The fit must be physical (a lag
of eq. (31) of *Target Tracking Control with Limited Communication and Steering Dynamics* and a
dead time of a fraction of a second, the mission's speed reached after a hover start) and the
calibrated simulator's J must be closer to the stack's than the table lag's.  (Measured on
ArduCopter pairs: tau 0.27-0.33 s, d 0.40-0.48 s, ramp 0.86-0.88 s; stack/sim 0.997-0.999
calibrated against 1.073-1.078 with the table lag; on a loaded machine, whose SITL clock lagged,
tau + d 0.84-0.88 s, K 0.85-0.88, stack/sim about 0.98 against 1.19; 127 s wall,
``docs/fidelity.md``.)"""

from __future__ import annotations

import json
import math
import subprocess
import sys

from tests.autopilots.flight import pair_mission
from tests.processes import REPO

DURATION_S = 25.0


def test_an_arducopter_pairs_own_flight_calibrates_the_simulator(ardupilot_dir, mission_runs, tmp_path):
    out = tmp_path / "run"
    runner = mission_runs(pair_mission(tmp_path / "pair.yaml", DURATION_S), out, "--autopilot", "ardupilot-copter",
                          "--json")
    stdout, stderr = runner.reap(timeout_s=240.0)
    assert runner.returncode == 0, (runner.returncode, stderr[-3000:], stdout[-3000:])
    flown = json.loads(stdout)["as_flown"]
    assert flown["dynamics_from"] == "calibration fitted from this run's tlog", flown.get("calibration_problems")
    for entry in flown["calibration"]:
        # a multicopter's course: answers in a fraction of a second (tau + d: where the response is not
        # quite first-order, a SITL clock lagging on a loaded machine, the split between them is loose)
        assert 0.0 <= entry["steering_tau_s"] <= 1.5 and 0.0 <= entry["dead_time_s"] <= 1.0, entry
        assert 0.3 <= entry["steering_tau_s"] + entry["dead_time_s"] <= 1.5, entry
        assert 1.7 <= entry["speed_m_s"] <= 2.05, entry  # the mission's 2 m/s (per mission second: less if its clock lags)
        assert 0.2 <= entry["speed_ramp_tau_s"] <= 3.0, entry  # from the hover at t = 0
    calibrated, table = flown["J_ratio"], json.loads(stdout)["J"] / flown["J_sim_table_tau"]
    print(f"stack/sim calibrated {calibrated:.3f}, with the table lag {table:.3f}")
    assert abs(math.log(calibrated)) < abs(math.log(table)), (calibrated, table)

    done = subprocess.run([sys.executable, "-m", "gcs", "calibrate", str(out), "--json"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    fits = json.loads(done.stdout)["fits"]
    for fit in fits.values():
        # K is 0.99-1.02 when ArduCopter's SITL keeps real time; on a loaded machine its clock ran at
        # about 85 % of mission time and it turned (and flew) that much slower: K 0.85-0.88, 1.85 m/s
        assert 0.75 <= fit["turn_rate_gain"] <= 1.1, fit
        assert fit["rms_rad_s"] < 0.5 * fit["rate_rms_rad_s"], fit
