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


# ---------------------------------------------------------------------- ProcessLoop


class _Clock:
    """Mission time that a test moves by hand (s)."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def now_s(self) -> float:
        return self.t_s


def test_a_process_loop_runs_until_its_duration_and_writes_the_final_counters_after_close(tmp_path, caplog):
    from vehicle_agent.process import ProcessLoop, StopFlag

    path, clock, timer = tmp_path / "stats.json", _Clock(), [0.0]
    state = {"ticks": 0, "closed": False}
    events: list[str] = []

    def counters() -> dict:
        return {"ticks": state["ticks"], "closed": state["closed"]}

    def close() -> None:
        events.append("close")
        state["closed"] = True

    with caplog.at_level(logging.INFO, logger="test-loop"):
        with ProcessLoop("demo 7", counters, clock=clock, stats_file=path, duration_s=1.0, close=close,
                         stop=StopFlag(), timer=lambda: timer[0], log=logging.getLogger("test-loop")) as loop:
            assert json.loads(path.read_text()) == {"ticks": 0, "closed": False}  # written on entry
            while loop.running():
                state["ticks"] += 1
                clock.t_s += 0.25  # mission time: the loop ends at duration_s = 1 s
                timer[0] += 0.6    # wall time: a rewrite is due every other tick
                loop.write_stats_if_due()
    assert state["ticks"] == 4 and events == ["close"]
    assert loop.final == {"ticks": 4, "closed": True}  # counted after close: what close settled is in
    assert json.loads(path.read_text()) == loop.final
    assert [r.getMessage() for r in caplog.records] == ['demo 7 stopped: {"ticks": 4, "closed": true}']


def test_a_process_loop_stops_on_its_flag_and_still_writes_when_the_loop_raises(tmp_path):
    from vehicle_agent.process import ProcessLoop, StopFlag

    path, stop = tmp_path / "stats.json", StopFlag()
    closed = []
    with pytest.raises(RuntimeError, match="link broke"):
        with ProcessLoop("demo", lambda: {"closed": len(closed)}, clock=_Clock(), stats_file=path, stop=stop,
                         close=lambda: closed.append(1)) as loop:
            assert loop.running()
            stop.stopped = True  # as SIGINT sets it
            assert not loop.running()
            raise RuntimeError("link broke")
    assert closed == [1] and json.loads(path.read_text()) == {"closed": 1}


def test_a_process_loop_whose_stats_file_cannot_be_written_closes_what_it_opened(tmp_path):
    from vehicle_agent.process import ProcessLoop

    closed = []
    with pytest.raises(MissionError, match="--stats-file.*cannot write"):
        with ProcessLoop("demo", dict, clock=_Clock(), stats_file=tmp_path / "no" / "such.json",
                         close=lambda: closed.append(1)):
            raise AssertionError("the loop must not start")
    assert closed == [1]
