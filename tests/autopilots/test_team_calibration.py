"""The simulator calibrated from a real ArduCopter team's own flight (``gcs.calibration``,
``swarmtrack calibrate``): two ArduCopter SITL quads fly the shipped copter team (25 s), and the
summary's as-flown simulation uses the fit from the run's tlog.  The fit must be physical (a lag
of eq. (31) of *Target Tracking Control with Limited Communication and Steering Dynamics* and a
dead time of a fraction of a second, the mission's speed reached after a hover start) and the
calibrated simulator's J must be closer to the stack's than the table lag's.  (Measured on
ArduCopter pairs: tau 0.28-0.33 s, d 0.39-0.48 s, ramp 0.86-0.88 s; stack/sim 0.997-0.999
calibrated against 1.073-1.078 with the table lag; 127 s wall, ``docs/fidelity.md``.)"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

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
        assert 0.05 <= entry["steering_tau_s"] <= 1.5, entry  # a multicopter's course: a fraction of a second
        assert 0.0 <= entry["dead_time_s"] <= 1.0, entry
        assert entry["speed_m_s"] == pytest.approx(2.0, rel=0.05), entry  # the mission's 2 m/s
        assert 0.2 <= entry["speed_ramp_tau_s"] <= 3.0, entry  # from the hover at t = 0
    calibrated, table = flown["J_ratio"], json.loads(stdout)["J"] / flown["J_sim_table_tau"]
    print(f"stack/sim calibrated {calibrated:.3f}, with the table lag {table:.3f}")
    assert abs(math.log(calibrated)) < abs(math.log(table)), (calibrated, table)

    done = subprocess.run([sys.executable, "-m", "gcs", "calibrate", str(out), "--json"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    fits = json.loads(done.stdout)["fits"]
    for fit in fits.values():
        assert fit["turn_rate_gain"] == pytest.approx(1.0, abs=0.1) and fit["rms_rad_s"] < 0.5 * fit["rate_rms_rad_s"]
