"""Progress on stderr: tqdm's bar redrawn in place on a terminal, a plain line at most every
tenth of the work or 10 s of wall time in a log (a pipe, a file), never a redraw per update.

The object is tested on a real pipe with a stepped clock; the commands (``sim``,
``mission run``) as children of the test, with stderr a pipe or a pseudo-terminal.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import struct
import subprocess
import sys
import termios

import pytest

from gcs.progress import Progress
from tests.processes import REPO, write_team_mission

MISSIONS = REPO / "missions"
#: One plain progress line of ``swarmtrack sim``.
SIM_LINE = re.compile(r"simulating: \d+ / \d+ steps \(\d+ %\), \d+ s wall")


class SteppedClock:
    """Wall seconds that move only when the test says so."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


@pytest.fixture
def pipe():
    """A real pipe: (the writing end as a text stream, a function that closes it and reads all)."""
    read_fd, write_fd = os.pipe()
    writer = os.fdopen(write_fd, "w")
    reader = os.fdopen(read_fd, "r")

    def drain() -> str:
        writer.close()
        return reader.read()

    yield writer, drain
    writer.close()
    reader.close()


def test_a_log_gets_one_line_per_tenth_of_the_work_not_one_per_update(pipe):
    """A 150 s mission at speedup 3 polled every 0.1 mission seconds: 1500 updates, 10 lines."""
    stream, drain = pipe
    clock = SteppedClock()
    progress = Progress(150.0, "mission m", "s", quantity="mission time", decimals=1, stream=stream, clock=clock)
    assert not progress.terminal  # a pipe
    for k in range(1, 1501):
        clock.now_s += 0.1 / 3
        progress.set(k * 0.1)
    progress.close()
    lines = drain().splitlines()
    assert len(lines) == 10, lines
    assert lines[2] == "mission m: mission time 45.0 / 150.0 s (30 %), 15 s wall"
    assert lines[-1] == "mission m: mission time 150.0 / 150.0 s (100 %), 50 s wall"  # close adds nothing new


def test_slow_work_gets_a_line_every_ten_seconds_and_its_last_state_at_close(pipe):
    """One step a second out of 1000: no tenth is crossed in 35 s, so the 10 s rule paces the
    lines; closing early (an interrupted run) prints where the work stopped."""
    stream, drain = pipe
    clock = SteppedClock()
    progress = Progress(1000, "sweep", "missions", stream=stream, clock=clock)
    for _ in range(35):
        clock.now_s += 1.0
        progress.update(1)
    progress.close()
    progress.update(1)  # after close: nothing
    assert drain().splitlines() == [
        "sweep: 10 / 1000 missions (1 %), 10 s wall",
        "sweep: 20 / 1000 missions (2 %), 20 s wall",
        "sweep: 30 / 1000 missions (3 %), 30 s wall",
        "sweep: 35 / 1000 missions (4 %), 35 s wall",
    ]


def test_disabled_progress_writes_nothing(pipe):
    stream, drain = pipe
    with Progress(10, "sweep", "missions", enabled=False, stream=stream) as progress:
        progress.update(10)
    with Progress(10, "sweep", "missions", enabled=False, stream=stream, terminal=True) as progress:
        progress.update(10)
    assert drain() == ""


def sim(*flags: str, stderr) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs", "sim", str(MISSIONS / "default.yaml"), *flags], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=stderr, text=True, timeout=120)


def test_sim_into_a_pipe_writes_plain_lines_ending_at_100_percent():
    done = sim(stderr=subprocess.PIPE)
    assert done.returncode == 0, done.stderr
    assert "\r" not in done.stderr
    lines = done.stderr.splitlines()
    assert 1 <= len(lines) <= 11 and all(SIM_LINE.fullmatch(line) for line in lines), lines
    assert "(100 %)" in lines[-1]
    assert sim("-q", stderr=subprocess.PIPE).stderr == ""


def read_pty(fd: int) -> bytes:
    """Everything written to the pseudo-terminal until its last writer closed it."""
    data = b""
    while True:
        try:
            chunk = os.read(fd, 4096)
        except OSError:  # EIO: the child side is closed
            return data
        if not chunk:
            return data
        data += chunk


def test_sim_on_a_terminal_redraws_the_bar_in_place():
    main_fd, child_fd = pty.openpty()
    try:
        fcntl.ioctl(child_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # tqdm sizes the bar by it
        child = subprocess.Popen([sys.executable, "-m", "gcs", "sim", str(MISSIONS / "default.yaml")], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=child_fd)
        os.close(child_fd)
        child_fd = -1
        try:
            shown = read_pty(main_fd).decode()
            child.communicate(timeout=120)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    finally:
        os.close(main_fd)
        if child_fd >= 0:
            os.close(child_fd)
    assert child.returncode == 0
    redraws = shown.split("\r")
    assert len(redraws) >= 3, shown  # the bar drawn, then redrawn over itself
    assert re.search(r"simulating: 100%\|█+\| 15000/15000 steps", shown), shown
    assert not SIM_LINE.search(shown)  # no log lines on a terminal


def test_a_captured_mission_run_writes_a_line_per_tenth(tmp_path, processes):
    """``swarmtrack mission run`` with stderr a pipe, as in CI: a dozen lines at most, the last at
    the mission's end, instead of a bar redrawn at every poll."""
    mission = write_team_mission(tmp_path / "mission.yaml", 20.0)
    runner = processes.start("gcs", "mission", "run", str(mission), "--out", str(tmp_path / "run"),
                             "--speedup", "4")
    _, stderr = runner.communicate(timeout=120)
    # 3: flown to its end, but the recording has gaps (a loaded machine): the progress is the same
    assert runner.returncode in (0, 3), stderr
    assert "\r" not in stderr
    lines = [line for line in stderr.splitlines() if line.startswith("mission ci-beacon-both: mission time")]
    status = [line for line in stderr.splitlines() if line.startswith("mission ci-beacon-both: start-up: ")]
    assert sorted(lines + status) == sorted(stderr.splitlines()), stderr  # nothing else on stderr
    assert len(status) <= 3, status  # (before mission time 0, the agents' phases: sparse)
    assert 1 <= len(lines) <= 12, lines
    assert re.fullmatch(r"mission ci-beacon-both: mission time 20\.0 / 20\.0 s \(100 %\), \d+ s wall", lines[-1])


def test_the_start_up_status_is_a_sparse_line_in_a_log(pipe):
    """``Progress.set_status`` (the runner's "start-up: ..." before mission time 0): a line when it
    changes, at most every 5 s, none for the same text again or for ""."""
    from gcs.mission_runner import startup_status

    stream, drain = pipe
    clock = SteppedClock()
    progress = Progress(150.0, "mission m", "s", quantity="mission time", decimals=1, stream=stream, clock=clock)
    assert startup_status([None, None, "configuring"]) == "start-up: 2 starting, 1 configuring"
    assert startup_status(["flying", "climbing", "flying"]) == "start-up: 2 flying, 1 climbing"
    assert startup_status(["flying", "flying"]) == ""
    for t, phases in ((1, [None, None, None]), (2, ["arming", "arming", None]), (7, ["arming", "arming", "mode"]),
                      (8, ["arming", "arming", "mode"]), (13, ["flying", "climbing", "flying"]), (20, ["flying"] * 3)):
        clock.now_s = 1000.0 + t
        progress.set_status(startup_status(phases))
    progress.close()
    assert [line for line in drain().splitlines() if "start-up" in line] == ["mission m: start-up: 3 starting, 1 s wall",
                                    "mission m: start-up: 2 arming, 1 mode, 7 s wall",
                                    "mission m: start-up: 2 flying, 1 climbing, 13 s wall"]
