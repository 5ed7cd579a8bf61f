"""A process's ``--stats-file`` (``vehicle_agent.process.StatsFile``): periodic rewrites from a
background thread (the control loop never waits for the disk), the final one in the caller."""

from __future__ import annotations

import json
import logging
import threading
import time

import pytest

from vehicle_agent.mission import MissionError
from vehicle_agent.process import StatsFile


def _wait_for(path, expected: dict, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if json.loads(path.read_text()) == expected:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.005)
    raise AssertionError(f"{path} never held {expected}: {path.read_text() if path.exists() else 'missing'}")


def test_periodic_rewrites_reach_the_file_and_the_final_one_is_there_on_return(tmp_path):
    path = tmp_path / "stats.json"
    clock = [0.0]
    stats = StatsFile(str(path), period_s=1.0, timer=lambda: clock[0])
    stats.first_write({"n": 0})
    assert json.loads(path.read_text()) == {"n": 0}  # the first write is synchronous
    assert not stats.due()
    clock[0] = 1.0
    assert stats.due()
    stats.write({"n": 1})
    assert not stats.due() and stats.next_s == 2.0  # the period restarts at the request
    _wait_for(path, {"n": 1})
    for n in range(2, 200):  # faster than the disk: the newest snapshot wins, none is half written
        stats.write({"n": n})
    stats.final_write({"n": "final"})
    assert json.loads(path.read_text()) == {"n": "final"}
    assert [t for t in threading.enumerate() if t.name == "stats-file"] == []  # the writer has ended
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stats.json"]  # no tmp file left


def test_a_failing_rewrite_is_logged_not_raised_and_a_failing_first_write_is_a_usage_error(tmp_path, caplog):
    with pytest.raises(MissionError, match="--stats-file.*cannot write"):
        StatsFile(str(tmp_path / "no" / "such" / "stats.json")).first_write({})
    path = tmp_path / "gone" / "stats.json"
    path.parent.mkdir()
    stats = StatsFile(str(path), log=logging.getLogger("test-stats"))
    stats.first_write({"n": 0})
    path.unlink()
    path.parent.rmdir()  # the folder vanishes under the running process
    with caplog.at_level(logging.WARNING, logger="test-stats"):
        stats.write({"n": 1})  # returns at once; the thread meets the error
        deadline = time.monotonic() + 5.0
        while not caplog.records and time.monotonic() < deadline:
            time.sleep(0.005)
        stats.final_write({"n": 2})
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 2 and all("cannot write" in m and "No such file or directory" in m for m in messages)


def test_no_path_writes_nothing_and_starts_no_thread(tmp_path):
    stats = StatsFile(None)
    stats.first_write({"n": 0})
    assert not stats.due()
    stats.write({"n": 1})
    stats.final_write({"n": 2})
    assert list(tmp_path.iterdir()) == [] and [t for t in threading.enumerate() if t.name == "stats-file"] == []
