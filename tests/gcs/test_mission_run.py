"""``swarmtrack mission run`` end to end: every process real, on loopback; the runner itself a
child of the test, so Ctrl-C and dead children are tested as a user meets them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.recording import read_recording
from gcs.tlog import read_tlog
from sitl.simulator import simulate
from tests.processes import REPO
from vehicle_agent.mission import load_mission

MISSION = """
name: ci-beacon-both
duration_s: {duration}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  turns: [{{start_s: 10.0, end_s: 20.0, rate_rad_s: 0.05}}]
  sensor_period_s: 1.0
vehicles:
  steering_tau_s: 1.0
  initial:
    - {{position_m: [0.0, 0.0], heading_rad: 0.0}}
    - {{position_m: [3.0, 0.0], heading_rad: 1.5708}}
    - {{position_m: [0.0, 3.0], heading_rad: 3.1416}}
control: {{law: beacon}}
comms: {{period_s: 1.0, delay_s: 0.5}}
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split()[2] != "Z"
    except OSError:
        return False


def _runner(mission: Path, out: Path, *flags: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "gcs", "mission", "run", str(mission), "--out", str(out), "-q",
                             *flags], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _reap(runner: subprocess.Popen, timeout_s: float = 120.0) -> tuple[str, str]:
    try:
        return runner.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        runner.kill()
        return runner.communicate()


def _kill_children(summary_path: Path) -> None:
    if summary_path.exists():
        for entry in json.loads(summary_path.read_text())["processes"].values():
            if entry["pid"] and _alive(entry["pid"]):
                os.kill(entry["pid"], signal.SIGKILL)


@pytest.fixture
def mission_file(tmp_path):
    def write(duration_s: float) -> Path:
        path = tmp_path / "mission.yaml"
        path.write_text(MISSION.format(duration=duration_s))
        return path

    return write


def test_a_mission_runs_logs_everything_and_agrees_with_the_simulator(mission_file, tmp_path):
    """Beacon law, 0.5 s delay and tau = 1 s (a configuration insensitive to perturbations):
    the multi-process J agrees with the in-process simulator's.  Over 40 s the simulator's own J
    moves by under 0.3 % for centimetre perturbations of the starts, so 2 % is the stack's error
    (ties, actuation, quantisation: README, Fidelity), not the loop's sensitivity."""
    path = mission_file(40.0)
    out = tmp_path / "run"
    runner = _runner(path, out, "--speedup", "2", "--json")
    try:
        stdout, stderr = _reap(runner)
    finally:
        runner.kill()
        _kill_children(out / "summary.json")
    assert runner.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["completed"] and not summary["died"]
    for name in ("mission.rrd", "mission.tlog", "summary.json", "mission.yaml"):
        assert (out / name).stat().st_size > 0, name
    assert load_mission(out / "mission.yaml") == load_mission(path)
    assert not any(_alive(p["pid"]) for p in summary["processes"].values())  # no orphan

    (expected,) = simulate([load_mission(path)], record=False)
    print(f"J stack {summary['J']:.4f}, simulator {expected.J:.4f}: ratio {summary['J'] / expected.J:.4f}")
    assert summary["J"] == pytest.approx(expected.J, rel=0.02)

    relay = summary["relay"]["totals"]
    broadcasts = 3 * 41  # t = 0..40 s
    assert relay["received"] >= broadcasts - 3
    assert relay["delivered"] >= 2 * (broadcasts - 3) - 6  # the last ones are still in flight at the end
    # Every child but the logger reports what it received and dropped; a clean run drops nothing.
    for name, entry in summary["processes"].items():
        if name == "logger":
            continue
        received = entry["input"]
        assert received is not None and (received["datagrams_in"] > 0) == (name != "target"), name  # nobody talks to the target
        assert received["bad_frames"] == received["rejected"] == received["kernel_drops"] == 0, (name, received)
        if name != "relay":
            assert received["messages_in"] == received["used"] + received["ignored"], name

    frames = list(read_tlog(out / "mission.tlog"))
    kinds = {(f.message.get_srcSystem(), f.message.get_type()) for f in frames}
    for k in (1, 2, 3):
        assert (k, "ODOMETRY") in kinds and (k, "GLOBAL_POSITION_INT") in kinds
    assert (200, "FOLLOW_TARGET") in kinds
    recording = read_recording(out / "mission.rrd")
    assert any(path.startswith("/map/vehicles/1") for path in recording)
    final_J = recording["/cost/J"]
    assert final_J.times_s[-1] > 35.0  # the running cost reaches the end of the mission


def test_ctrl_c_stops_every_process_and_keeps_a_readable_log(mission_file, tmp_path):
    path = mission_file(300.0)
    out = tmp_path / "run"
    runner = _runner(path, out, "--speedup", "2")
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not ((out / "mission.tlog").exists()
                                                   and (out / "mission.tlog").stat().st_size > 20_000):
            time.sleep(0.5)
        runner.send_signal(signal.SIGINT)
        _, stderr = _reap(runner)
    finally:
        runner.kill()
        _kill_children(out / "summary.json")
    assert runner.returncode == 130, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["completed"]
    assert not any(_alive(p["pid"]) for p in summary["processes"].values())
    assert len(list(read_tlog(out / "mission.tlog"))) > 100
    read_recording(out / "mission.rrd")  # readable after the interrupted mission


def test_a_dead_child_is_reported_and_everything_stops(mission_file, tmp_path):
    path = mission_file(300.0)
    out = tmp_path / "run"
    runner = _runner(path, out, "--speedup", "2")
    try:
        agent_log = out / "processes" / "agent2.log"
        deadline = time.monotonic() + 60
        pid = None
        while time.monotonic() < deadline and pid is None:
            time.sleep(0.5)
            if agent_log.exists() and "flying" in agent_log.read_text():
                out_ps = subprocess.run(["pgrep", "-f", "vehicle_agent --sysid 2 "], capture_output=True, text=True)
                pids = [int(p) for p in out_ps.stdout.split() if str(out) in Path(f"/proc/{p}/cmdline").read_text()]
                pid = pids[0] if pids else None
        assert pid is not None, "agent 2 never started flying"
        os.kill(pid, signal.SIGKILL)
        _, stderr = _reap(runner)
    finally:
        runner.kill()
        _kill_children(out / "summary.json")
    assert runner.returncode == 1
    assert "agent2 died" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [d["process"] for d in summary["died"]] == ["agent2"]
    assert not any(_alive(p["pid"]) for p in summary["processes"].values())


def test_a_bad_mission_file_is_one_line_and_nothing_starts(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: {law: klein}\nvehicles: {initial: {random: {count: 5}}}\n")
    runner = _runner(bad, tmp_path / "run")
    _, stderr = _reap(runner, 30)
    assert runner.returncode == 2
    assert len(stderr.strip().splitlines()) == 1 and "klein" in stderr
    assert not (tmp_path / "run").exists()


def test_a_signed_mission_flies_verifies_every_peer_frame_and_never_writes_the_key(mission_file, tmp_path, processes):
    """``--signing-key``: the agents sign the swarm link, take every peer frame (none refused),
    the tlog holds the frames as signed on the wire, and no file of the run holds the key."""
    from vehicle_agent.links import FrameDecoder, LinkStats
    from vehicle_agent.signing import load_signing_key, write_new_key

    key = write_new_key(tmp_path / "team.key")
    out = tmp_path / "run"
    runner = processes.start("gcs", "mission", "run", str(mission_file(10.0)), "--out", str(out), "-q",
                             "--speedup", "4", "--signing-key", str(tmp_path / "team.key"))
    stdout, stderr = runner.communicate(timeout=120)
    assert runner.returncode == 0, stderr
    assert f"signing: key id {key.key_id}" in stdout and "agents refused unsigned 0, bad_signature 0, replay 0" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["signing"] == {"key_file": key.path, "key_id": key.key_id}
    assert load_mission(out / "mission.yaml").comms.signing_key_file == key.path
    for k in (1, 2, 3):
        received = summary["processes"][f"agent{k}"]["input"]
        assert received["rejected"] == 0 and received["used"] > 0, received
    frames = [f.frame for f in read_tlog(out / "mission.tlog")
              if f.message.get_type() == "ODOMETRY" and f.message.get_srcComponent() == 191]
    assert len(frames) >= 3 * 10
    stats = LinkStats()
    decoder = FrameDecoder(signing=load_signing_key(key.path))
    assert sum(len(decoder.decode_datagram(frame, stats)) for frame in frames) == len(frames), stats.rejected_by_reason
    files = [path for path in out.rglob("*") if path.is_file()]
    assert len(files) >= 10
    for path in files:
        data = path.read_bytes()
        assert key.secret not in data and key.secret.hex().encode() not in data.lower(), path
