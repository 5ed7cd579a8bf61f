"""The CPU budget of a mission (``gcs.budget``): the model, its fit, the refusal before anything
starts, and what the runner measures (``mission run`` reads every child's CPU time from /proc)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import yaml

from gcs.budget import COSTS_FILE, FEATURES, FIT_FRACTION, Costs, fit, measured_cores, process_cpu_s, process_kind, \
    refusal, what_would_fit
from tests.processes import REPO, write_team_mission
from vehicle_agent.mission import load_mission, with_overrides

#: Coefficients of a made-up machine, per cent of one core at speedup 1.
KNOWN = {"agent": {"base": 0.5, "per_tick_hz": 0.02, "per_peer_state_hz": 0.03},
         "vehicle": {"base": 0.4, "per_setpoint_hz": 0.03},
         "fleet": {"base": 1.0, "per_vehicle": 0.2, "per_setpoint_hz": 0.02},
         "relay": {"base": 0.3, "per_copy_hz": 0.004},
         "target": {"base": 0.2, "per_vehicle": 0.01},
         "logger": {"base": 2.0, "per_vehicle": 0.4, "per_report_hz": 0.001}}


def _mission(tmp_path, vehicles: int, rate_hz: float = 50.0):
    path = write_team_mission(tmp_path / "m.yaml", 30.0)
    return with_overrides(load_mission(path), {"vehicles.initial": {"random": {"count": vehicles, "within_m": 5.0}},
                                               "control.rate_hz": rate_hz})


def test_a_team_costs_what_its_processes_do(tmp_path):
    costs = Costs(KNOWN)
    mission = _mission(tmp_path, 10)
    one = costs.predict(mission, "processes", 1.0, cores=2)
    # 10 agents: 0.5 + 0.02 * 50 + 0.03 * 9 / 1 s = 1.77 % each; 10 vehicles 0.4 + 1.5 = 1.9 % each;
    # relay 0.3 + 0.004 * 90 = 0.66 %; target 0.3 %; logger 2 + 4 + 0.5 = 6.5 %
    assert one.cores_by_kind == pytest.approx({"agent": 0.177, "vehicle": 0.19, "relay": 0.0066, "target": 0.003,
                                               "logger": 0.065})
    # at speedup 3 the work per mission second comes 3 times as fast; the loops' base cost does not
    base = sum(n * KNOWN[k]["base"] for k, n in (("agent", 10), ("vehicle", 10), ("relay", 1), ("target", 1),
                                                ("logger", 1))) / 100.0
    assert costs.predict(mission, "processes", 3.0, cores=2).total_cores == pytest.approx(
        base + 3.0 * (one.total_cores - base))
    fleet = costs.predict(mission, "fleet", 1.0, cores=2)
    assert fleet.cores_by_kind["fleet"] == pytest.approx((1.0 + 0.2 * 10 + 0.02 * 10 * 50) / 100.0)
    assert "vehicle" not in fleet.cores_by_kind
    real = costs.predict(mission, "processes", 1.0, autopilot="px4-copter", cores=2)
    assert not real.complete and "vehicle" not in real.cores_by_kind  # (the autopilots' SITL is not modelled)


def test_the_fit_recovers_the_coefficients_of_runs_that_follow_the_model():
    costs = Costs(KNOWN)
    rows = []
    for layout, n, rate_hz, speedup in (("processes", 3, 50.0, 1.0), ("processes", 12, 50.0, 2.0),
                                        ("processes", 12, 20.0, 1.0), ("processes", 20, 50.0, 1.0),
                                        ("fleet", 12, 50.0, 1.0), ("fleet", 24, 20.0, 1.0), ("fleet", 40, 20.0, 1.0)):
        percent = {kind: costs.percent_per_process(kind, n, rate_hz, 1.0, speedup)
                   for kind in ("agent", "relay", "target", "logger", "vehicle" if layout == "processes" else "fleet")}
        rows.append({"vehicles": n, "rate_hz": rate_hz, "period_s": 1.0, "speedup": speedup, "percent": percent})
    fitted = fit(rows)
    for kind in FEATURES:
        assert fitted[kind] == pytest.approx(KNOWN[kind], rel=1e-6, abs=1e-9), kind


def test_a_coefficient_that_would_be_negative_is_dropped():
    # a relay that costs the same at every size: its per-copy cost is 0, not a negative number
    rows = [{"vehicles": n, "rate_hz": 50.0, "period_s": 1.0, "speedup": 1.0, "percent": {"relay": 1.0 - 0.001 * n}}
            for n in (3, 10, 20)]
    assert fit(rows, ("relay",))["relay"]["per_copy_hz"] == 0.0


def test_a_team_over_the_budget_is_told_what_would_fit(tmp_path):
    costs = Costs(KNOWN)
    mission = _mission(tmp_path, 60)
    prediction = costs.predict(mission, "processes", 1.0, cores=2)
    assert not prediction.fits and prediction.total_cores > FIT_FRACTION * 2
    options = what_would_fit(costs, mission, "processes", 1.0, 2)
    line = refusal(prediction, options)
    assert "\n" not in line and line.startswith("this team needs about ") and "--over-budget flies it anyway" in line
    most = int(next(o for o in options if o.startswith("at most")).split()[2])
    assert costs.predict(mission, "processes", 1.0, cores=2, vehicles=most).fits
    assert not costs.predict(mission, "processes", 1.0, cores=2, vehicles=most + 1).fits
    assert any(o.startswith("--sitl fleet") for o in options) == costs.predict(mission, "fleet", 1.0, cores=2).fits


def test_the_cores_a_process_used_come_from_proc():
    busy = subprocess.Popen([sys.executable, "-c", "import time\nt = time.process_time()\n"
                             "while time.process_time() - t < 0.6: pass\nprint(flush=True)\ntime.sleep(30)"],
                            stdout=subprocess.PIPE, text=True)
    try:
        busy.stdout.readline()  # (it has spun 0.6 CPU s)
        assert 0.6 <= process_cpu_s(busy.pid) < 1.5
    finally:
        busy.kill()
        busy.wait()
    assert math.isnan(process_cpu_s(busy.pid))  # (gone)
    start = {"agent1": (10.0, 1.0, 101), "agent2": (10.0, 2.0, 102), "relay": (10.0, 0.5, 103), "vehicle1": (10.0, 4.0, 104)}
    end = {"agent1": (12.0, 1.5, 101), "agent2": (12.0, 2.5, 102), "relay": (12.0, math.nan, 103),
           "logger": (12.0, 3.0, 105), "vehicle1": (12.0, 0.2, 106)}
    # two agents at 0.25 cores each; the relay gone before the end, the logger read once and the
    # vehicle restarted in between (another pid, its CPU time from 0 again): left out
    assert measured_cores(start, end) == {"agent": pytest.approx(0.5)}
    assert process_kind("agent12") == "agent" and process_kind("fleet") == "fleet"


def test_the_shipped_costs_say_where_they_were_measured():
    data = json.loads(COSTS_FILE.read_text())
    assert data["by"] == "bench/budget_costs.py" and data["measured"]
    assert set(data["coefficients"]) == set(FEATURES)
    assert all(value >= 0.0 for values in data["coefficients"].values() for value in values.values())


def test_mission_run_refuses_a_team_this_machine_cannot_hold_before_anything_starts(tmp_path):
    """150 vehicles at 50 Hz, one process each (their agents alone over a core and a half by the
    shipped costs), on a machine of a few cores: refused in one line, exit 2, nothing started."""
    path = write_team_mission(tmp_path / "big.yaml", 30.0)
    data = yaml.safe_load(path.read_text())
    data["vehicles"]["initial"] = {"random": {"count": 150, "within_m": 20.0}}
    path.write_text(yaml.safe_dump(data))
    prediction = Costs.load().predict(load_mission(path), "processes", 1.0)
    if prediction.fits:
        pytest.skip(f"{prediction.cores} cores hold {prediction.text()}: no team of 150 goes over them")
    assert prediction.cores_by_kind["agent"] > 1.5
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "gcs", "mission", "run", str(path), "--out", str(out), "-q"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "this team needs about" in line and "--over-budget flies it anyway" in line and "at most" in line, line
    assert not (out / "processes.json").exists()  # nothing started
