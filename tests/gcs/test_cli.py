"""The ``swarmtrack`` command, run as a real child process as a user would run it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sitl.simulator import simulate
from vehicle_agent.mission import load_mission, with_overrides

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
    assert "dt = 0.01 s, 300 s missions, control at 50 Hz" in table and "delay: 0.5 s" in table
    assert len(list((out / "missions").glob("*.yaml"))) == 10
    # The resolved missions load back and are the shipped scenarios.
    resolved = load_mission(out / "missions" / "paper-beacon-both.yaml")
    assert resolved == load_mission(PAPER / "beacon-both.yaml")


def test_the_study_tables_text_is_read_from_the_missions_flown():
    # results.md used to say "dt = 0.01 s, 300 s missions, control at 50 Hz", "0.5 s" and "5 m" as
    # fixed text, whatever the missions were (issue 22).
    from gcs.paper import flown_facts, paper_missions, results_markdown, splay_missions
    from vehicle_agent.mission import with_overrides

    base = {key: with_overrides(m, {"dt_s": 0.005, "duration_s": 120.0, "control.rate_hz": 40.0,
                                    **({"comms.delay_s": 0.75} if key[1] in ("delay", "both") else {})})
            for key, m in paper_missions().items()}
    splay = splay_missions(with_overrides(base[("beacon", "ideal")], {"control.omega0": 0.25}), counts=(3,),
                           seeds=(0,), duration_s=300.0)
    flown = flown_facts(base, splay)
    text = results_markdown({"seeds": [0], "flown": flown, "delay_s_note": "note", "configurations": {},
                             "random_within_m": 5.0, "fig8": {"J": {}, "taus_s": [], "delays_s": [], "base": ""},
                             "splay": []})
    assert "dt = 0.005 s, 120 s missions, control at 40 Hz" in text and "delay: 0.75 s (note)" in text
    assert "Last 100 s of 300 s missions" in text and "radius V/omega0 = 4 m" in text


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


def test_radio_study_writes_its_figures_and_finds_the_capacity_of_its_channel(tmp_path):
    """The radio study end to end on a slow channel (8 kbit/s: the capacity checks fly small
    teams), two team sizes and two periods.  The largest team at 1 Hz is the floor of 1 / (the
    airtime of a state frame and a HEARTBEAT, each plus 17 bytes): 8000 / ((245 + 17 + 21 + 17) 8)
    = 3.3 with ODOMETRY, 8000 / ((40 + 17 + 21 + 17) 8) = 10.5 with SWARM_STATE; that team asks for
    at most all of the airtime, one more for more."""
    base = load_mission(REPO / "missions" / "radio" / "sik-64k.yaml")
    slow = with_overrides(base, {"duration_s": 20.0, "comms.radio.air_rate_bps": 8000.0})
    base_path = tmp_path / "slow.yaml"
    base_path.write_text(yaml.safe_dump(slow.to_dict(), sort_keys=False))
    out = tmp_path / "radio"
    done = swarmtrack("radio-study", "--mission", str(base_path), "--out", str(out), "--seeds", "2", "--teams", "3,5",
                      "--periods", "0.5,1", "--period-team", "3", "-q", timeout_s=600)
    assert done.returncode == 0, done.stderr
    for name in ("radio_team.png", "radio_period.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (out / name).stat().st_size > 20_000
    results = json.loads((out / "radio.json").read_text())
    capacity = results["capacity"]
    assert capacity["odometry"]["largest_team"] == 3 and capacity["compact"]["largest_team"] == 10
    for message in ("odometry", "compact"):
        assert capacity[message]["at_largest"]["radio"]["offered_airtime_share"] <= 1.0 + 1 / 20  # (t = 0..20: 21 rounds)
        assert capacity[message]["one_more"]["radio"]["offered_airtime_share"] > 1.0
    assert {(row["vehicles"], row["message"], row["estimator"]) for row in results["team"]} == {
        (n, m, e) for n in (3, 5) for m in ("odometry", "compact", "no radio") for e in ("hold", "predict")}
    assert all(row["J"]["n"] == 2 for row in results["team"] + results["period"])
    five = {row["message"]: row for row in results["team"] if row["vehicles"] == 5 and row["estimator"] == "hold"}
    assert five["odometry"]["radio"]["offered_airtime_share"] > 1.0     # 5 x 37.5 % of an 8 kbit/s channel
    assert five["odometry"]["radio"]["max_wait_s"] > 2.0               # the backlog grows ...
    assert five["compact"]["radio"]["max_wait_s"] < 1.0                # ... where 48 % of it does not
    assert "| odometry | 245 |" in (out / "radio.md").read_text()
    assert "carries 3 vehicles" in done.stdout and "carries 10 vehicles" in done.stdout
