"""The ``swarmtrack`` command, run as a real child process as a user would run it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sitl.simulator import simulate
from vehicle_agent.mission import load_mission

REPO = Path(__file__).resolve().parents[2]
PAPER = REPO / "missions" / "paper"


def swarmtrack(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    """Run ``python -m gcs ARGS`` (what the console script runs); always reaped."""
    return subprocess.run(
        [sys.executable, "-m", "gcs", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s
    )


def test_sim_json_matches_the_library_for_each_file():
    files = [PAPER / "beacon-both.yaml", PAPER / "klein-periodic.yaml"]
    done = swarmtrack("sim", *map(str, files), "--json", "-q")
    assert done.returncode == 0, done.stderr
    printed = json.loads(done.stdout)
    assert isinstance(printed, list) and len(printed) == 2
    expected = simulate([load_mission(f) for f in files], record=False)
    for row, result in zip(printed, expected):
        assert set(row) >= {"J", "J_centroid", "J_vehicles", "messages"}
        assert row["J"] == pytest.approx(result.J, rel=1e-12)
        assert row["J"] == pytest.approx(row["J_centroid"] + row["J_vehicles"], rel=1e-12)


def test_sim_one_file_prints_one_object():
    done = swarmtrack("sim", str(PAPER / "beacon-ideal.yaml"), "--json", "-q")
    assert done.returncode == 0, done.stderr
    assert isinstance(json.loads(done.stdout), dict)


@pytest.mark.parametrize(
    "content, expected",
    [
        ("control: {law: beacon}\nvehicles: {initial: [{position_m: [0, 0], heading_rad: 0}]}\ncomms: {dealy_s: 1}\n",
         "comms.dealy_s: unknown key; did you mean 'delay_s'?"),
        ("control: {law: klein}\nvehicles: {initial: {random: {count: 4}}}\n",
         "control.law: klein's spacing law (28) needs exactly 3 vehicles"),
        ("control: {law: beacon}\nvehicles: {initial: [{position_m: [0, 0], heading_rad: 0}]}\ncomms: {delay_s: -1}\n",
         "comms.delay_s: must be >= 0, got -1"),
        ("control: {law: beacon\n", "not valid YAML: line"),
        ("vehicles: {initial: [{position_m: [0, 0], heading_rad: 0}]}\n", "control: is required"),
    ],
)
def test_bad_mission_file_is_one_line_and_status_2(tmp_path, content, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    done = swarmtrack("sim", str(path), "-q")
    assert done.returncode == 2
    assert done.stdout == ""
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert str(path) in lines[0] and expected in lines[0]
    assert "Traceback" not in done.stderr


def test_missing_file_is_one_line_and_status_2(tmp_path):
    done = swarmtrack("sim", str(tmp_path / "nope.yaml"), "-q")
    assert done.returncode == 2
    assert done.stderr.strip().endswith("nope.yaml: no such file")


def test_help_explains_the_commands():
    done = swarmtrack("--help")
    assert done.returncode == 0
    assert "sim" in done.stdout and "paper" in done.stdout
    done = swarmtrack("paper", "--help")
    assert "--out" in done.stdout and "--seeds" in done.stdout


def test_paper_study_writes_figures_and_tables(tmp_path):
    """The whole study end to end (2 seeds, no dt/2 pass to keep CI time down)."""
    out = tmp_path / "paper"
    done = swarmtrack("paper", "--out", str(out), "--seeds", "2", "--no-dt-check", "-q", timeout_s=600)
    assert done.returncode == 0, done.stderr
    for k in range(1, 9):
        png = out / f"fig{k}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
        assert png.stat().st_size > 20_000  # a drawn figure, not an empty canvas
    results = json.loads((out / "results.json").read_text())
    assert set(results["configurations"]) == {"klein", "beacon"}
    for law in ("klein", "beacon"):
        configs = results["configurations"][law]
        assert set(configs) == {"ideal", "periodic", "delay", "lag", "both"}
        for entry in configs.values():
            assert entry["random"]["J"]["n"] == 2
    assert len(results["fig8"]["J"]["klein"]) == 8 and len(results["fig8"]["J"]["klein"][0]) == 8
    table = (out / "results.md").read_text()
    assert "| klein | 4: delay and lag |" in table
    assert len(list((out / "missions").glob("*.yaml"))) == 10
    # The resolved missions load back and are the shipped scenarios.
    resolved = load_mission(out / "missions" / "paper-beacon-both.yaml")
    assert resolved == load_mission(PAPER / "beacon-both.yaml")


def test_sim_and_paper_refuse_an_engine_that_cannot_run_here_in_one_line(monkeypatch, capsys):
    """Where the numba engine cannot run (not installed, or numpy's arithmetic on this CPU is
    not the one it repeats: ``engine_problem``), ``--engine numba`` is a one-line error, exit 2,
    before any work; ``auto`` falls back to numpy.  (In process: the tests have numba installed,
    so its absence is set here with monkeypatch.)"""
    from gcs.cli import main
    from sitl import simulator_kernel
    from sitl.simulator import resolve_engine

    monkeypatch.setattr(simulator_kernel, "engine_problem", lambda: "the numba engine needs numba")
    for argv in (["sim", str(REPO / "missions" / "default.yaml"), "--engine", "numba", "-q"],
                 ["paper", "--engine", "numba", "-q"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--engine: the numba engine needs numba" in err[0]
    assert resolve_engine("auto") == "numpy"
