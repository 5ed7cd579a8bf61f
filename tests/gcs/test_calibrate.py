"""``swarmtrack calibrate`` on a real multi-process run of our kinematic SITL, whose vehicles fly
the first-order steering lag of eq. (31) of *Target Tracking Control with Limited Communication
and Steering Dynamics* with the mission's ``vehicles.steering_tau_s`` exactly, no gain and no
dead time: the fit from the run's own tlog must give that lag back, K = 1 and d = 0; and the
one-line errors of a folder without a tlog and of a vehicle with too little data."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from gcs.tlog import TlogWriter, read_tlog
from sitl.simulator import simulate
from tests.processes import REPO, write_team_mission
from vehicle_agent.mission import load_mission

TAU_S = 0.8
#: Tolerances of the fit on a 40 s beacon mission (the course from GLOBAL_POSITION_INT at our SITL's
#: telemetry rate, the commands as the agents logged them, at 10 Hz): measured tau 0.80-0.82 s,
#: K 0.998-1.004, d -0.016..+0.010 s.
TAU_REL = 0.10
GAIN_ABS = 0.03
DEAD_TIME_ABS_S = 0.05


def _calibrate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs", "calibrate", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_calibrate_gives_back_the_kinematic_sitls_lag_gain_and_no_dead_time(mission_runs, tmp_path):
    path = write_team_mission(tmp_path / "mission.yaml", 40.0)
    path.write_text(path.read_text().replace("steering_tau_s: 1.0", f"steering_tau_s: {TAU_S}"))
    out = tmp_path / "run"
    runner = mission_runs(path, out, "--speedup", "2")
    _, stderr = runner.reap()
    assert runner.returncode == 0, stderr[-3000:]

    done = _calibrate(out, "--json", "--out", tmp_path / "calibrated.yaml", "--whole-mission")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    for k in ("1", "2", "3"):
        fit = result["fits"][k]
        assert fit["steering_tau_s"] == pytest.approx(TAU_S, rel=TAU_REL), fit
        assert fit["turn_rate_gain"] == pytest.approx(1.0, abs=GAIN_ABS), fit
        assert fit["dead_time_s"] == pytest.approx(0.0, abs=DEAD_TIME_ABS_S), fit
        assert fit["speed_m_s"] == pytest.approx(1.0, abs=0.01) and fit["speed_ramp_tau_s"] == 0.0, fit
        assert fit["samples"] > 200 and fit["rms_rad_s"] < 0.2 * fit["rate_rms_rad_s"], fit
    # The whole mission with the block: the simulator's J on it is the run's, as the file's is
    calibrated = load_mission(tmp_path / "calibrated.yaml")
    assert [entry.sysid for entry in calibrated.vehicles.calibration] == [1, 2, 3]
    (j_calibrated,) = simulate([calibrated], record=False)
    assert j_calibrated.J == pytest.approx(json.loads((out / "summary.json").read_text())["J"], rel=0.02)
    assert result["J"]["J_sim_calibrated"] == pytest.approx(result["J"]["J_run"], rel=0.02)

    # The table and the block as text
    text = _calibrate(out)
    assert text.returncode == 0 and "sysid  tau_s" in text.stdout and "calibration:" in text.stdout, text

    # A folder without a tlog: one line, status 2
    empty = tmp_path / "empty"
    empty.mkdir()
    missing = _calibrate(empty)
    assert missing.returncode == 2 and missing.stderr.strip().count("\n") == 0, missing.stderr
    assert "no mission.tlog in this folder" in missing.stderr

    # Vehicle 2 heard only for its first second of flight: the others are fitted and written,
    # it is named in one line, status 1
    short = tmp_path / "short.tlog"
    epoch = json.loads((out / "processes.json").read_text())["epoch_unix_s"]
    with TlogWriter(short) as writer:
        for record in read_tlog(out / "mission.tlog"):
            if record.message.get_srcSystem() == 2 and record.timestamp_us / 1e6 - epoch > 1.0:
                continue
            writer.write(record.timestamp_us, record.frame)
    (tmp_path / "short_block.yaml").unlink(missing_ok=True)
    partial = _calibrate(short, "--mission", out / "mission.yaml", "--out", tmp_path / "short_block.yaml")
    assert partial.returncode == 1, partial.stderr
    problem_lines = [line for line in partial.stderr.splitlines() if line.startswith("swarmtrack:")]
    assert len(problem_lines) == 1 and "vehicle 2:" in problem_lines[0] and "too few" in problem_lines[0], partial.stderr
    assert "sysid: 1" in (tmp_path / "short_block.yaml").read_text()
    assert "sysid: 2" not in (tmp_path / "short_block.yaml").read_text()


def test_a_sitl_clock_that_runs_slow_is_followed_window_by_window():
    """``boot_to_mission_s``: a vehicle clock at real time, then at 80 % for 30 s (a loaded SITL),
    then at real time again, heard with up to 20 ms of positive jitter: each stamp lands within a
    few milliseconds of its mission time, under 0.1 s at the clock's kinks (one line through the run
    would be seconds off)."""
    import numpy as np

    from gcs.calibration import boot_to_mission_s

    rng = np.random.default_rng(0)
    mission_s = np.arange(-60.0, 60.0, 0.1)
    rate = np.where((mission_s > -10.0) & (mission_s < 20.0), 0.8, 1.0)  # vehicle s per mission s
    boot_s = 100.0 + np.concatenate([[0.0], np.cumsum(rate[:-1] * 0.1)])
    received_s = mission_s + 0.001 + 0.02 * rng.uniform(size=len(mission_s))
    error = np.abs(boot_to_mission_s(received_s, boot_s) - mission_s)
    assert np.percentile(error, 95) < 0.02 and np.max(error) < 0.1, (np.percentile(error, 95), np.max(error))  # (the kinks)
    slope, intercept = np.polyfit(boot_s, received_s - boot_s, 1)
    assert np.max(np.abs(boot_s + intercept + slope * boot_s - mission_s)) > 1.0  # one line: seconds off
