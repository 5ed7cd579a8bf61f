"""``swarmtrack campaign``: real ``mission run`` children on a 2-worker local Dask cluster, the
table, the picture, resume, failed runs as rows, spec errors; and the mission slots of
``gcs.ports`` that keep missions flown at once apart."""

from __future__ import annotations

import csv
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import yaml

from gcs.campaign import COLUMNS, ks_statistic, load_campaign, plan_runs
from gcs.ports import FIRST_INSTANCE_VARIABLE, PORT_RANGE_VARIABLE, claim_slot, free_udp_ports, slot_environment, \
    slot_ports
from tests.gcs.test_cli import REPO, swarmtrack
from tests.processes import as_from_a_terminal, kill_with_stacks
from vehicle_agent.mission import MissionError, load_mission

CI_SPEC = REPO / "missions" / "campaigns" / "ci.yaml"
SHORT = REPO / "missions" / "short.yaml"


def campaign(*args: str, env: dict | None = None, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    child = subprocess.Popen([sys.executable, "-m", "gcs", "campaign", *args], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})},
                             start_new_session=True)
    try:
        stdout, stderr = child.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stdout, stderr = kill_with_stacks(child)
        raise AssertionError(f"campaign did not finish in {timeout_s} s:\n{stderr[-4000:]}")
    return subprocess.CompletedProcess(child.args, child.returncode, stdout, stderr)


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def csv_cell(value) -> str:
    """A Parquet value as the CSV writes it (None: an empty cell)."""
    return "" if value is None else str(value)


def test_the_ci_campaign_on_two_workers_every_row_then_a_resume_flies_only_what_is_missing(tmp_path):
    out = tmp_path / "out"
    done = campaign(str(CI_SPEC), "--out", str(out), "--workers", "2")
    assert done.returncode == 0, done.stderr[-4000:]
    assert "Traceback" not in done.stderr, done.stderr[-4000:]
    progress = [line for line in done.stderr.splitlines() if line.startswith("campaign: ")]
    assert len(progress) == 4 and progress[-1].startswith("campaign: 4/4 "), done.stderr
    assert re.search(r"campaign ci: 4 of 4 runs \(4 flown now, 0 kept from before\), 4 ok", done.stdout), done.stdout

    rows = read_csv(out / "results.csv")
    assert list(rows[0]) == list(COLUMNS)
    assert [r["run"] for r in rows] == ["short-0", "short-1", "short-fleet-0", "short-fleet-1"]
    assert all(r["status"] == "ok" and r["exit_code"] == "0" and r["J_complete"] == "True" for r in rows), rows
    assert len({(r["host"], r["worker"]) for r in rows}) == 2  # both workers flew
    for row in rows:
        assert float(row["J"]) == pytest.approx(float(row["J_sim"]), rel=0.02)  # the stack agrees on its own starts
        summary = json.loads((out / "runs" / row["run"] / "summary.json").read_text())
        lo, hi = slot_ports(int(row["slot"]))  # every planned port inside the run's slot
        assert summary["ports"] and all(lo <= port < hi for port in summary["ports"].values()), summary["ports"]
        assert json.loads((out / "runs" / row["run"] / "row.json").read_text())["row"]["J"] == float(row["J"])
    # the runs' starts were moved, each by its own seed
    starts = {r["run"]: load_mission(out / "runs" / r["run"] / "input.yaml").initial_states()[0][0] for r in rows}
    assert len(set(starts.values())) == 2 and starts["short-0"] == starts["short-fleet-0"] != 0

    import pyarrow.parquet as pq

    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [{k: csv_cell(v) for k, v in row.items()} for row in table] == rows
    png = out / "campaign.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    summary = json.loads((out / "campaign.json").read_text())
    assert summary["completed"] and summary["flown_now"] == 4 and len(summary["workers_used"]) == 2
    assert summary["resolved_spec"]["missions"][0]["mission"] == str(SHORT)
    for entry in summary["entries"]:
        assert entry["completed"] == 2 and entry["failed"] == 0
        sim = entry["simulator_J"]
        assert sim["samples"] == 32 and sim["p5"] < sim["median"] < sim["p95"]
        used = entry["simulator_perturbation"]  # the spec's 1 cm and what the runs measured, added
        assert used["measured_runs"] == 2 and 0.01 < used["position_sigma_m"] < 0.05, used
        assert 0 <= entry["inside_simulator_p5_p95"] <= 2 and 0.0 <= entry["ks_statistic"] <= 1.0

    # Resume: one run's row gone, only that one is flown again.
    (out / "runs" / "short-1" / "row.json").unlink()
    kept = {r["run"]: (out / "runs" / r["run"] / "row.json").stat().st_mtime_ns for r in rows if r["run"] != "short-1"}
    again = campaign(str(CI_SPEC), "--out", str(out), "--workers", "2")
    assert again.returncode == 0, again.stderr[-4000:]
    assert "(1 flown now, 3 kept from before)" in again.stdout, again.stdout
    summary = json.loads((out / "campaign.json").read_text())
    assert summary["flown_runs"] == ["short-1"] and summary["reused"] == 3
    assert {run: (out / "runs" / run / "row.json").stat().st_mtime_ns for run in kept} == kept
    assert [r["run"] for r in read_csv(out / "results.csv")] == [r["run"] for r in rows]


@pytest.fixture
def external_cluster(tmp_path, monkeypatch):
    """A cluster the campaign did not start (``--scheduler``), as ``dask worker --resources
    mission=1`` makes one, its workers without any ArduPilot build."""
    from distributed import LocalCluster

    monkeypatch.setenv("SWARMTRACK_ARDUPILOT_DIR", str(tmp_path / "no-ardupilot"))  # (the workers inherit it)
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=None,
                      resources={"mission": 1}) as local:
        yield local


def test_a_run_that_cannot_fly_is_a_row_with_its_reason(tmp_path, external_cluster):
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"name": "failing", "simulator_samples": 4, "missions": [
        {"mission": str(SHORT), "name": "copter", "autopilot": "ardupilot-copter"},
        {"mission": str(SHORT), "name": "bad-flag", "speedup": 3, "args": ["--sitl", "nonsense"]},
    ]}))
    out = tmp_path / "out"
    done = campaign(str(spec), "--out", str(out), "--scheduler", external_cluster.scheduler_address, timeout_s=120)
    assert done.returncode == 1, done.stderr[-4000:]
    rows = {r["run"]: r for r in read_csv(out / "results.csv")}
    assert set(rows) == {"copter-0", "bad-flag-0"}
    for row in rows.values():
        assert row["status"] == "failed" and row["exit_code"] == "2" and row["J"] == "", row
    assert rows["copter-0"]["reason"].startswith("exit 2: swarmtrack: error: --autopilot: "), rows["copter-0"]
    assert "no-ardupilot" in rows["copter-0"]["reason"]
    assert "nonsense" in rows["bad-flag-0"]["reason"]
    assert "swarmtrack: copter-0: failed: exit 2: " in done.stderr
    summary = json.loads((out / "campaign.json").read_text())
    assert [e["failed"] for e in summary["entries"]] == [1, 1] and summary["not_ok"] == 2
    assert (out / "campaign.png").is_file()
    assert external_cluster.scheduler_info["workers"]  # (still up: the campaign only left it)


def test_a_scheduler_whose_workers_offer_no_mission_slot_is_refused_in_one_line(tmp_path):
    from distributed import LocalCluster

    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"missions": [{"mission": str(SHORT)}]}))
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=None) as local:
        done = campaign(str(spec), "--out", str(tmp_path / "out"), "--scheduler", local.scheduler_address,
                        timeout_s=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip() == (f"swarmtrack: error: --scheduler: no worker of {local.scheduler_address} offers the "
                                   "resource mission: start them with `dask worker ... --nthreads 1 --resources "
                                   "mission=1`"), done.stderr


def test_ctrl_c_stops_the_missions_keeps_nothing_half_flown_and_exits_130(tmp_path):
    out = tmp_path / "out"
    child = subprocess.Popen([sys.executable, "-m", "gcs", "campaign", str(CI_SPEC), "--out", str(out),
                              "--workers", "2"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True, preexec_fn=as_from_a_terminal)
    try:
        deadline = time.monotonic() + 90
        while len(list(out.glob("runs/*/processes.json"))) < 2:  # both missions flying
            assert time.monotonic() < deadline and child.poll() is None, child.communicate()
            time.sleep(0.2)
        family = psutil.Process(child.pid).children(recursive=True)
        os.killpg(child.pid, signal.SIGINT)
        stdout, stderr = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            kill_with_stacks(child)
    assert child.returncode == 130, stderr[-4000:]
    assert stderr.strip().endswith("swarmtrack: interrupted"), stderr[-4000:]
    assert "Traceback" not in stderr, stderr[-4000:]
    assert "(interrupted)" in stdout
    gone, alive = psutil.wait_procs(family, timeout=30)
    assert not alive, [p.cmdline() for p in alive]
    assert not list(out.glob("runs/*/row.json"))  # nothing was flown whole: a resume flies it all
    assert (out / "results.csv").is_file() and json.loads((out / "campaign.json").read_text())["interrupted"]


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ({"missions": []}, "missions: must list at least one mission entry"),
        ({"missions": [{"mission": "nope.yaml"}]}, "missions[0].mission: no such file"),
        ({"missions": [{"mission": str(SHORT), "rnus": 3}]}, "missions[0].rnus: unknown key; did you mean 'runs'?"),
        ({"missions": [{"mission": str(SHORT), "runs": 0}]}, "missions[0].runs: must be >= 1, got 0"),
        ({"missions": [{"mission": str(SHORT), "autopilot": "ardupilot"}]}, "missions[0].autopilot: must be one of"),
        ({"missions": [{"mission": str(SHORT), "args": ["--out", "x"]}]}, "missions[0].args[0]: --out is the campaign's"),
        ({"missions": [{"mission": str(SHORT), "perturb_starts": {"position_sigma_m": -1}}]},
         "missions[0].perturb_starts.position_sigma_m: must be >= 0"),
        ({"missions": [{"mission": str(SHORT), "autopilot": "px4-copter", "speedup": 3}]},
         "missions[0].speedup: real autopilots fly in real time"),
        ({"missions": [{"mission": str(SHORT), "name": "a"}, {"mission": str(SHORT), "name": "a"}]},
         "missions[1].name: 'a' names an earlier entry too"),
        ({"missions": [{"mission": str(SHORT), "overrides": {"duration_z": 5}}]}, "missions[0].overrides: "),
        ({"missions": [{"mission": str(SHORT), "overrides": {"duration_s": -5}}]}, "missions[0].overrides: "),
    ],
)
def test_a_bad_spec_is_one_line_naming_the_key(tmp_path, spec, expected):
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(MissionError) as error:
        load_campaign(path)
    assert str(error.value).startswith(f"{path}: ") and expected in str(error.value), str(error.value)


def test_an_entrys_overrides_are_in_every_runs_mission(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"missions": [{"mission": str(SHORT), "runs": 2, "overrides": {"duration_s": 4.0,
                                                                                                 "comms.delay_s": 0.25}}]}))
    campaign = load_campaign(spec)
    assert campaign.entries[0].to_plain()["overrides"] == {"duration_s": 4.0, "comms.delay_s": 0.25}
    for task in plan_runs(campaign, tmp_path / "out"):
        flown = yaml.safe_load(task.mission_yaml)
        assert flown["duration_s"] == 4.0 and flown["comms"]["delay_s"] == 0.25


def test_a_bad_spec_from_the_command_line_is_status_2_and_flies_nothing(tmp_path):
    path = tmp_path / "spec.yaml"
    path.write_text("missions:\n  - {mission: nope.yaml}\n")
    out = tmp_path / "out"
    done = swarmtrack("campaign", str(path), "--out", str(out), timeout_s=60)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.strip() == f"swarmtrack: error: {path}: missions[0].mission: no such file '{tmp_path / 'nope.yaml'}'"
    assert not out.exists()
    done = swarmtrack("campaign", "--help")
    for word in ("--scheduler", "--workers", "--out", "resources mission=1", "results.csv", "perturb_starts"):
        assert word in done.stdout


def test_runs_and_repeats_entry_names_and_perturbed_starts(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"missions": [
        {"mission": str(SHORT), "runs": 3, "perturb_starts": {"position_sigma_m": 0.5}},
        {"mission": str(SHORT)}]}))
    runs = plan_runs(load_campaign(spec), tmp_path / "out")
    assert [r.run for r in runs] == ["short-0", "short-1", "short-2", "short-2-0"]  # (the second entry: short-2)
    file_starts = load_mission(SHORT).initial_states()[0]
    moved = [yaml.safe_load(r.mission_yaml)["vehicles"]["initial"][0]["position_m"] for r in runs]
    assert len({tuple(m) for m in moved[:3]}) == 3 and moved[3] == [file_starts[0].real, file_starts[0].imag]
    assert plan_runs(load_campaign(spec), tmp_path / "out")[1].key == runs[1].key  # the same run, every time


def test_ks_statistic():
    assert ks_statistic([1, 2, 3], [1, 2, 3]) == 0.0
    assert ks_statistic([1, 2], [5, 6, 7]) == 1.0
    assert ks_statistic([1, 2, 3, 4], [3, 4, 5, 6]) == 0.5


# --------------------------------------------------------------------------------------------
# Mission slots (gcs.ports).


def test_slots_held_at_once_differ_and_their_ports_stay_in_range(tmp_path, monkeypatch):
    with claim_slot(tmp_path) as first, claim_slot(tmp_path) as second:
        assert first != second
        for slot in (first, second):
            lo, hi = slot_ports(slot)
            monkeypatch.setenv(PORT_RANGE_VARIABLE, f"{lo}-{hi}")
            ports = free_udp_ports(8, random.Random(slot))
            assert len(set(ports)) == 8 and all(lo <= p < hi for p in ports)
        assert slot_environment(second, 3)[FIRST_INSTANCE_VARIABLE] == str(3 * second)
    with claim_slot(tmp_path) as again:
        assert again == min(first, second)  # released on leaving


@pytest.mark.parametrize("value", ["20000", "2000-1000", "a-b", "100-200"])
def test_a_bad_port_range_is_one_line(monkeypatch, value):
    monkeypatch.setenv(PORT_RANGE_VARIABLE, value)
    with pytest.raises(MissionError, match=f"{PORT_RANGE_VARIABLE}: expected LO-HI"):
        free_udp_ports(2)


def test_a_real_teams_instances_start_at_the_slots_first_and_must_fit_the_port_layout(tmp_path, monkeypatch):
    from gcs.mission_plan import check_runnable, plan_mission

    copters = load_mission(REPO / "missions" / "autopilots" / "copter-team.yaml")
    monkeypatch.setenv(FIRST_INSTANCE_VARIABLE, "6")
    plan = plan_mission(copters, REPO / "missions" / "autopilots" / "copter-team.yaml", tmp_path, 1.0,
                        autopilot="ardupilot-copter")
    instances = [c.argv[c.argv.index("--instance") + 1] for c in plan.children if c.name.startswith("vehicle")]
    assert instances == ["6", "7", "8"]
    monkeypatch.setenv(FIRST_INSTANCE_VARIABLE, "8")  # PX4 has instances 0-9: 8, 9, 10 do not fit
    with pytest.raises(MissionError, match=f"{FIRST_INSTANCE_VARIABLE}: instances 8..10, but px4's port layout has 10"):
        check_runnable(copters, tmp_path / "out", "px4-copter")


def test_a_runs_fidelity_block_is_in_its_row_and_the_simulators_perturbation_adds_the_spec_and_the_runs(tmp_path):
    from gcs.campaign import _summary_fields, simulator_perturbation

    summary = {"J": 7.3, "J_complete": True, "warnings": ["a"], "fidelity": {
        "perturbation": {"position_sigma_m": 0.3, "heading_sigma_rad": 0.001, "start_offset_m": 0.0,
                         "early_residual_m": 0.3},
        "samples": 64, "J_sim_flown_starts": 7.1, "J_sim_p5": 7.0, "J_sim_median": 7.2, "J_sim_p95": 7.4,
        "J_within": True, "dynamics_mismatch": True}}
    row = _summary_fields(summary)
    assert row["warnings"] == 1 and row["fidelity_position_sigma_m"] == 0.3 and row["fidelity_J_within"] is True
    assert row["fidelity_early_residual_m"] == 0.3 and row["fidelity_J_sim_p95"] == 7.4
    assert row["fidelity_dynamics_mismatch"] is True and row["fidelity_J_sim_flown_starts"] == 7.1
    assert _summary_fields({"J": None})["fidelity_samples"] is None  # (a run that flew no fidelity block)
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"missions": [
        {"mission": str(SHORT), "perturb_starts": {"position_sigma_m": 0.4, "heading_sigma_rad": 0.01}}]}))
    entry = load_campaign(spec).entries[0]
    rows = [{**row, "fidelity_position_sigma_m": sigma, "fidelity_heading_sigma_rad": None} for sigma in (0.2, 0.3, 0.5)]
    used = simulator_perturbation(entry, rows)
    assert used["position_sigma_m"] == pytest.approx(0.5)  # hypot(0.4, the runs' median 0.3)
    assert used["heading_sigma_rad"] == 0.01 and used["measured_runs"] == 3
    assert used["from_spec"] == {"position_sigma_m": 0.4, "heading_sigma_rad": 0.01}


def test_a_real_autopilot_entry_is_judged_by_each_runs_calibrated_simulator_as_flown(tmp_path):
    """A real-autopilot run's summary carries the mission as flown (``as_flown.mission_overrides``:
    its starts, its calibrated dynamics): the entry's simulator distribution pools draws about
    each run's reference, with each run's measured perturbation, not the file's starts."""
    from gcs.campaign import RunTask, pooled_as_flown_js, same_starts_js
    from sitl.simulator import simulate
    from vehicle_agent.mission import with_overrides

    mission = with_overrides(load_mission(SHORT), {"duration_s": 5.0})
    tasks, rows, references = [], [], []
    for k, shift_m in enumerate((0.0, 2.0)):
        positions, headings = mission.initial_states()
        overrides = {"vehicles.initial": [{"position_m": [float(p.real) + shift_m, float(p.imag)], "heading_rad": float(h)}
                                          for p, h in zip(positions, headings)], "vehicles.steering_tau_s": 0.3}
        folder = tmp_path / f"run-{k}"
        folder.mkdir()
        (folder / "summary.json").write_text(json.dumps({"as_flown": {"mission_overrides": overrides}}))
        tasks.append(RunTask(f"real-{k}", "real", k, str(SHORT), yaml.safe_dump(mission.to_dict()), mission.vehicle_count,
                             "ardupilot-copter", 1.0, (), str(folder), None))
        rows.append({"status": "ok", "fidelity_position_sigma_m": 0.0, "fidelity_heading_sigma_rad": 0.0})
        references.append(with_overrides(mission, overrides))
    expected = [r.J for r in simulate(references, record=False)]
    pooled = pooled_as_flown_js(tasks, rows, samples=4, seed=0)
    assert len(pooled) == 4 and sorted(set(np.round(pooled, 12))) == sorted(set(np.round(expected, 12)))
    assert same_starts_js(tasks) == pytest.approx(expected, rel=1e-12)
    # a run without a reference (our SITL, or no as_flown) falls back to the file: no pooled draws
    assert pooled_as_flown_js(tasks, [{"status": "failed"}] * 2, samples=4, seed=0) is None
