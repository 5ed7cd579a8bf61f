"""The mission's logs survive a ``kill -9`` (issue 5, item 4), in a real multi-process mission.

The logger flushes ``mission.tlog`` at least every ``TLOG_FLUSH_PERIOD_S`` (0.5 s) and
``mission.rrd`` about every ``STATS_PERIOD_S`` (1 s) of wall time.  ``kill -9`` of the runner: its
children get SIGTERM from the kernel (``PR_SET_PDEATHSIG``) and stop cleanly, the logger closing
both files.  ``kill -9`` of the logger: the runner stops the mission; what the logger had flushed
is on disk, the tlog readable by pymavlink (``mavutil``, as ``mavlogdump.py`` reads it, and our
``gcs.tlog.read_tlog``), the footer-less recording by rerun's reader (``gcs.recording``).  Each
test asserts that the data up to about a second (of wall time) before the kill is there, and
prints what was recovered (``-s``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.logger_process import STATS_PERIOD_S, TLOG_FLUSH_PERIOD_S
from gcs.recording import SERIES_FLUSH_S
from gcs.recording_reader import read_recording
from gcs.tlog import TlogReadStats, mission_time_s, read_tlog
from tests.processes import alive, write_team_mission

SPEEDUP = 3.0
KILL_AT_S = 12.0  # mission time of the kill: the team is flying, the tlog holds thousands of frames
#: Scheduling slack on a loaded machine (wall seconds).
SLACK_WALL_S = 0.5

PYMAVLINK_READ = """
import sys
from pymavlink import mavutil
log = mavutil.mavlink_connection(sys.argv[1], dialect="common")
count, bad, last = 0, 0, None
while (msg := log.recv_msg()) is not None:
    if msg.get_type() == "BAD_DATA":
        bad += 1
    else:
        count, last = count + 1, msg._timestamp
print(count, bad, last)
"""


def read_with_pymavlink(tlog: Path) -> tuple[int, int, float]:
    """``(messages, bad data, last timestamp in UNIX s)`` of a tlog as pymavlink's ``mavutil`` reads it
    (in a child: mavutil takes MAVLink 2 from the environment when imported)."""
    done = subprocess.run([sys.executable, "-c", PYMAVLINK_READ, str(tlog)], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "MAVLINK20": "1"})
    assert done.returncode == 0, done.stderr
    count, bad, last = done.stdout.split()
    return int(count), int(bad), float(last)


def _fly_and_kill(mission_runs, tmp_path: Path, victim: str):
    """Fly the team mission; at ``KILL_AT_S`` ``kill -9`` the runner or the logger.  Returns
    ``(runner, kill mission time, processes.json)`` once every child has exited."""
    mission = write_team_mission(tmp_path / "mission.yaml", 300.0)
    runner = mission_runs(mission, tmp_path / "run", "--speedup", f"{SPEEDUP:g}")
    runner.wait_for_log("agent1", "flying")
    listed = runner.children()
    kill_s = runner.wait_until(KILL_AT_S)
    os.kill(runner.process.pid if victim == "runner" else listed["children"]["logger"]["pid"], signal.SIGKILL)
    runner.reap(60)
    deadline = time.monotonic() + 15.0
    pids = [c["pid"] for c in listed["children"].values()]
    while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [name for name, c in listed["children"].items() if alive(c["pid"])], "orphans"
    return runner, kill_s, listed


def _recovered(out: Path, epoch: float) -> dict:
    """What the tlog and the recording hold, read back by pymavlink and by rerun."""
    tlog, rrd = out / "mission.tlog", out / "mission.rrd"
    read = TlogReadStats()
    records = list(read_tlog(tlog, read))
    count, bad, last_unix_s = read_with_pymavlink(tlog)
    assert count == len(records) > 300 and bad == 0 and read.bad_regions == 0
    recording = read_recording(rrd)
    latest = max(float(np.max(e.times_s)) for e in recording.values() if len(e.times_s))
    return {"tlog_bytes": tlog.stat().st_size, "tlog_messages": count,
            "tlog_last_s": mission_time_s(records[-1].timestamp_us, epoch),
            "pymavlink_last_s": last_unix_s - epoch, "rrd_bytes": rrd.stat().st_size,
            "rrd_entities": len(recording), "rrd_rows": sum(len(e.times_s) for e in recording.values()),
            "rrd_last_s": latest, "J_rows": len(recording["/cost/J"].times_s) if "/cost/J" in recording else 0}


def test_kill_9_of_the_runner_its_children_stop_cleanly_and_the_logs_hold_everything(mission_runs, tmp_path):
    """Nobody is left running; the logger, told by the kernel, closed both files: the tlog and
    the recording reach the kill, give or take the scheduling slack."""
    runner, kill_s, listed = _fly_and_kill(mission_runs, tmp_path, "runner")
    assert runner.returncode == -signal.SIGKILL
    out = tmp_path / "run"
    for name in listed["children"]:  # each logged its exit line (the relay's is its stats, "running": false)
        last = (out / "processes" / f"{name}.log").read_text().splitlines()[-1]
        assert " stopped: " in last or '"running": false' in last, f"{name} did not stop cleanly: {last[:200]}"
    assert json.loads((out / "cost.json").read_text())["running"] is False  # the logger's final write
    got = _recovered(out, listed["epoch_unix_s"])
    assert got["tlog_last_s"] >= kill_s - SLACK_WALL_S * SPEEDUP, got
    assert got["pymavlink_last_s"] >= kill_s - SLACK_WALL_S * SPEEDUP, got
    assert got["rrd_last_s"] >= kill_s - SLACK_WALL_S * SPEEDUP - SERIES_FLUSH_S, got
    print(f"\nrunner kill -9 at {kill_s:.2f} s: {len(listed['children'])} children stopped by SIGTERM; recovered {got}")


def test_kill_9_of_the_logger_what_it_had_flushed_is_readable(mission_runs, tmp_path):
    """The mission stops (exit 1, the logger's death in summary.json); the tlog reaches the kill
    but for its flush period, the footer-less recording but for its flush period and the
    mission second of series the recording buffers."""
    runner, kill_s, listed = _fly_and_kill(mission_runs, tmp_path, "logger")
    assert runner.returncode == 1
    out = tmp_path / "run"
    summary = json.loads((out / "summary.json").read_text())
    assert [d["process"] for d in summary["died"]] == ["logger"] and summary["died"][0]["exit_code"] == -9
    last_stats = json.loads((out / "cost.json").read_text())  # the last periodic write, intact
    assert last_stats["running"] is True
    got = _recovered(out, listed["epoch_unix_s"])
    assert got["tlog_bytes"] >= last_stats["tlog_bytes"]  # everything written before the last stats, at least
    assert got["tlog_last_s"] >= kill_s - (TLOG_FLUSH_PERIOD_S + SLACK_WALL_S) * SPEEDUP, got
    assert got["pymavlink_last_s"] == pytest.approx(got["tlog_last_s"], abs=1e-5)  # (its float timestamps)
    assert got["rrd_last_s"] >= kill_s - (STATS_PERIOD_S + SLACK_WALL_S) * SPEEDUP - SERIES_FLUSH_S, got
    print(f"\nlogger kill -9 at {kill_s:.2f} s: tlog to {got['tlog_last_s']:.2f} s "
          f"({kill_s - got['tlog_last_s']:.2f} s short), recording to {got['rrd_last_s']:.2f} s "
          f"({kill_s - got['rrd_last_s']:.2f} s short); recovered {got}")
