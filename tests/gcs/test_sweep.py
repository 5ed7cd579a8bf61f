"""``swarmtrack sweep``: spec expansion, spec errors, and real runs on Dask clusters."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import psutil
import pytest
import yaml

from gcs.sweep import SweepSpec, expand, load_spec, plan_batches
from sitl.simulator import batch_key, simulate
from tests.gcs.test_cli import REPO, swarmtrack
from tests.processes import as_from_a_terminal
from vehicle_agent.mission import RandomInitial, load_mission, read_yaml

BASE = REPO / "missions" / "paper" / "beacon-periodic.yaml"


def write_spec(folder: Path, spec: dict, duration_s: float = 10.0, base: Path = BASE, **mission_keys) -> Path:
    """``folder/sweep.yaml`` over ``folder/base.yaml`` (the beacon mission, ``duration_s`` long)."""
    mission = read_yaml(base)
    mission.update(duration_s=duration_s, **mission_keys)
    (folder / "base.yaml").write_text(yaml.safe_dump(mission), encoding="utf-8")
    path = folder / "sweep.yaml"
    path.write_text(yaml.safe_dump({"mission": "base.yaml", **spec}, sort_keys=False), encoding="utf-8")
    return path


def points_of(folder: Path, spec: dict, **mission_keys):
    return expand(load_spec(write_spec(folder, spec, **mission_keys)))


# --------------------------------------------------------------------------------------------
# Expansion.


def test_grid_times_seeds_in_order_with_the_values_in_the_missions(tmp_path):
    points = points_of(tmp_path, {"grid": {"comms.delay_s": [0.0, 0.5, 1.0], "vehicles.steering_tau_s": [0.0, 2.0]},
                                  "seeds": 2}, seed=7)
    assert len(points) == 3 * 2 * 2
    assert [p.index for p in points] == list(range(12))
    expected = [(d, t, s) for d in (0.0, 0.5, 1.0) for t in (0.0, 2.0) for s in (7, 8)]  # seeds fastest
    assert [(p.values["comms.delay_s"], p.values["vehicles.steering_tau_s"], p.values["seed"]) for p in points] \
        == expected
    for point, (delay, tau, seed) in zip(points, expected):
        m = point.mission
        assert (m.comms.delay_s, m.vehicles.steering_tau_s, m.seed) == (delay, tau, seed)
        assert m.duration_s == 10.0 and m.control.law == "beacon"  # the rest is the base mission


def test_team_size_key_sets_random_starts(tmp_path):
    points = points_of(tmp_path, {"grid": {"N": [3, 5]}})
    assert [p.mission.vehicle_count for p in points] == [3, 5]
    assert all(isinstance(p.mission.vehicles.initial, RandomInitial) for p in points)
    assert points[0].mission.vehicles.initial.within_m == 5.0  # the schema's default disc
    # a base mission with random starts keeps its disc
    points = points_of(tmp_path, {"grid": {"N": [4]}}, vehicles={"initial": {"random": {"count": 3, "within_m": 2.0}}})
    assert points[0].mission.vehicles.initial == RandomInitial(count=4, within_m=2.0)


def test_random_sample_is_reproducible_from_its_seed(tmp_path):
    spec = {"random": {"control.K": {"uniform": [0.1, 0.9]}, "control.estimator": {"choice": ["hold", "predict"]}},
            "samples": 40, "sample_seed": 3}
    first = points_of(tmp_path, spec)
    again = points_of(tmp_path, spec)
    assert [p.values for p in first] == [p.values for p in again]
    assert len(first) == 40
    gains = [p.mission.control.K for p in first]
    assert all(0.1 <= k < 0.9 for k in gains) and len(set(gains)) == 40
    assert {p.mission.control.estimator for p in first} == {"hold", "predict"}
    assert [p.mission.control.K for p in first] == [p.values["control.K"] for p in first]
    other = points_of(tmp_path, {**spec, "sample_seed": 4})
    assert [p.mission.control.K for p in other] != gains
    # one stream per key: dropping or reordering keys leaves the other key's draws as they were
    alone = points_of(tmp_path, {**spec, "random": {"control.K": spec["random"]["control.K"]}})
    assert [p.mission.control.K for p in alone] == gains
    swapped = points_of(tmp_path, {**spec, "random": dict(reversed(spec["random"].items()))})
    assert [p.values for p in swapped] == [p.values for p in first]


def test_grid_crossed_with_samples(tmp_path):
    points = points_of(tmp_path, {"grid": {"comms.loss": [0.0, 0.2]}, "random": {"control.K": {"uniform": [0.1, 1]}},
                                  "samples": 3, "seeds": [4, 9]})
    assert len(points) == 2 * 3 * 2
    # the same draws at every grid point
    assert [p.mission.control.K for p in points[:6]] == [p.mission.control.K for p in points[6:]]
    assert [p.mission.seed for p in points[:4]] == [4, 9, 4, 9]


def test_resolved_spec_loads_back_to_the_same_missions(tmp_path):
    spec = {"overrides": {"N": 3, "duration_s": 12.0}, "grid": {"comms.delay_s": [0.0, 0.5]},
            "random": {"control.K": {"uniform": [0.2, 0.4]}}, "samples": 2, "seeds": 2}
    sweep: SweepSpec = load_spec(write_spec(tmp_path, spec))
    out = tmp_path / "out"
    out.mkdir()
    (out / "mission.yaml").write_text(yaml.safe_dump(sweep.base.to_dict()), encoding="utf-8")
    (out / "spec.yaml").write_text(yaml.safe_dump(sweep.to_plain("mission.yaml")), encoding="utf-8")
    again = expand(load_spec(out / "spec.yaml"))
    points = expand(sweep)
    assert [p.mission for p in again] == [p.mission for p in points]
    assert [p.values for p in again] == [p.values for p in points]


def test_batches_never_mix_groups_and_split_over_the_workers(tmp_path):
    points = points_of(tmp_path, {"grid": {"N": [3, 4], "duration_s": [5.0, 10.0]}, "seeds": 5})
    missions = [p.mission for p in points]
    batches = plan_batches(missions, workers=2)
    assert sorted(i for b in batches for i in b) == list(range(len(missions)))
    for batch in batches:
        assert len({batch_key(missions[i]) for i in batch}) == 1
    assert sorted(len(b) for b in batches) == [2] * 4 + [3] * 4  # four groups of 5, each in two
    assert [len(b) for b in plan_batches(missions, workers=2, batch_missions=2)] == [2, 2, 1] * 4


# --------------------------------------------------------------------------------------------
# Spec errors, through the real command: one line naming the file and key, status 2, nothing run.


@pytest.mark.parametrize(
    "spec, expected",
    [
        ({"grid": {"comms.dealy_s": [0.0, 1.0]}}, "grid.comms.dealy_s: unknown key; did you mean 'delay_s'?"),
        ({"grid": {"comm.delay_s": [0.0]}}, "grid.comm.delay_s: comm: unknown key; did you mean 'comms'?"),
        ({"grid": {"comms.delay_s": [0.0, -1]}}, "grid.comms.delay_s[1]: must be >= 0, got -1"),
        ({"gird": {"comms.delay_s": [0.0]}}, "gird: unknown key; did you mean 'grid'?"),
        ({"random": {"control.K": {"normal": [0, 1]}}, "samples": 2},
         "random.control.K: must be {uniform: [lo, hi]} or {choice: [a, b, ...]}"),
        ({"random": {"control.K": {"uniform": [0.1, 1]}}}, "samples: is required with random"),
        ({"grid": {"N": [3, 5], "control.law": ["klein"]}},
         "mission 1 (N=5, control.law='klein'): control.law: klein's spacing law (28) needs exactly 3 vehicles"),
        ({"grid": {"N": [3], "vehicles.initial": [[]]}}, "grid.vehicles.initial: overlaps grid.N"),
        ({"seeds": 0}, "seeds: must be >= 1, got 0"),
        ({}, "nothing to sweep"),
    ],
)
def test_bad_spec_is_one_line_status_2_and_runs_nothing(tmp_path, spec, expected):
    path = write_spec(tmp_path, spec)
    out = tmp_path / "out"
    done = swarmtrack("sweep", str(path), "--out", str(out), "-q", timeout_s=60)
    assert done.returncode == 2, done.stderr
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"swarmtrack: error: {path}: ") and expected in lines[0], lines[0]
    assert not out.exists()


def test_missing_base_mission_names_the_spec_key(tmp_path):
    path = tmp_path / "sweep.yaml"
    path.write_text("mission: nope.yaml\nseeds: 2\n")
    done = swarmtrack("sweep", str(path), timeout_s=60)
    assert done.returncode == 2
    assert done.stderr.strip() == f"swarmtrack: error: {path}: mission: no such file '{tmp_path / 'nope.yaml'}'"


def test_help_explains_the_spec():
    done = swarmtrack("sweep", "--help")
    assert done.returncode == 0
    for word in ("--scheduler", "--out", "--workers", "--batch-missions", "grid:", "random:", "seeds:", "results.csv"):
        assert word in done.stdout
    assert "sweep" in swarmtrack("--help").stdout


# --------------------------------------------------------------------------------------------
# Real runs.


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as local:
        yield local


def read_rows(path: Path) -> list[dict]:
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def test_sweep_on_a_cluster_matches_simulate(tmp_path, cluster):
    spec = {"overrides": {"dt_s": 0.01}, "grid": {"comms.delay_s": [0.0, 0.5], "N": [3, 4]},
            "random": {"control.K": {"uniform": [0.2, 0.8]}}, "samples": 2, "seeds": 2}
    path = write_spec(tmp_path, spec, duration_s=10.0)
    out = tmp_path / "out"
    done = swarmtrack("sweep", str(path), "--scheduler", cluster.scheduler_address, "--out", str(out),
                      "--batch-missions", "3", timeout_s=120)
    assert done.returncode == 0, done.stderr
    assert re.search(r"16 missions .* on 2 workers, 6 batches: [\d.]+ missions/s", done.stdout), done.stdout
    assert "sweep: 16 / 16 missions (100 %)" in done.stderr  # the progress line (stderr is a pipe), in missions

    rows = read_rows(out / "results.csv")
    assert [int(r["index"]) for r in rows] == list(range(16))
    assert list(rows[0]) == ["index", "comms.delay_s", "N", "control.K", "seed", "J", "J_centroid", "J_vehicles",
                             "messages_sent", "messages_delivered", "messages_lost", "messages_stale"]
    points = expand(load_spec(path))
    direct = simulate([p.mission for p in points], record=False)
    for row, point, result in zip(rows, points, direct):
        assert float(row["comms.delay_s"]) == point.mission.comms.delay_s
        assert int(row["N"]) == point.mission.vehicle_count
        assert float(row["control.K"]) == point.mission.control.K
        assert int(row["seed"]) == point.mission.seed
        assert float(row["J"]) == pytest.approx(result.J, rel=1e-9)
        assert float(row["J_centroid"]) == pytest.approx(result.J_centroid, rel=1e-9)
        assert int(row["messages_delivered"]) == result.messages["delivered"]
    assert len({r["J"] for r in rows}) == 16  # the swept keys and seeds do change the missions

    import pyarrow.parquet as pq

    assert pq.read_table(out / "results.parquet").column("J").to_pylist() == [float(r["J"]) for r in rows]
    png = out / "heatmap.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["finished"] == 16 and summary["workers"] == 2
    assert load_mission(out / "mission.yaml") == load_spec(path).base  # the resolved base mission
    assert len(expand(load_spec(out / "spec.yaml"))) == 16


def test_ctrl_c_writes_what_finished_and_exits_130(tmp_path):
    """On the default local cluster: Ctrl-C (SIGINT to the whole process group, as a terminal
    sends it) once a mission has finished; every child process is gone afterwards.  The sweep
    outlasts the test's reaction with room to spare: 24 of these missions take 1.5 s with the
    compiled engine, 240 about 15 s.  (The sweep runs with SIGINT as a terminal leaves it,
    ``tests.processes.as_from_a_terminal``: started from a shell's background job, it ignored the
    SIGINT, finished and exited 0.)"""
    path = write_spec(tmp_path, {"overrides": {"N": 3}, "grid": {"comms.delay_s": [0.0, 0.5, 1.0, 1.5]},
                                 "seeds": 60, "batch_missions": 1}, duration_s=300.0)
    out = tmp_path / "out"
    child = subprocess.Popen([sys.executable, "-m", "gcs", "sweep", str(path), "--out", str(out), "--workers", "2"],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True, preexec_fn=as_from_a_terminal)
    stderr: list[str] = []
    first_done = threading.Event()

    def read_stderr() -> None:
        while text := child.stderr.read(1):
            stderr.append(text)
            if re.search(r"\b[1-9]\d* ?/ ?240\b", "".join(stderr[-200:])):
                first_done.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    try:
        assert first_done.wait(timeout=120), "".join(stderr)
        family = psutil.Process(child.pid).children(recursive=True)
        assert len(family) >= 2  # the worker processes
        os.killpg(child.pid, signal.SIGINT)
        assert child.wait(timeout=60) == 130
        stdout = child.stdout.read()
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    reader.join(timeout=10)
    text = "".join(stderr)
    assert text.strip().endswith("swarmtrack: interrupted"), text[-3000:]
    assert "Traceback" not in text, text[-6000:]  # (all of it: the repr pytest prints is cut short)
    rows = read_rows(out / "results.csv")
    assert 1 <= len(rows) < 240
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["finished"] == len(rows) and not summary["completed"]
    assert f"{len(rows)} finished" in stdout
    gone, alive = psutil.wait_procs(family, timeout=10)
    assert not alive
