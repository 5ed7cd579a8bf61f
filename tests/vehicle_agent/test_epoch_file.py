"""``--epoch @FILE``: a process says it is loaded, then waits for the runner's epoch
(``vehicle_agent.clock.wait_for_epoch``; ``gcs.mission_runner.MissionRun.release_epoch``)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from tests.processes import REPO
from vehicle_agent.command_line import EpochFile, OneLineParser, add_clock_flags, mission_clock
from vehicle_agent.clock import EpochTimeout, ready_marker, release_epoch, wait_for_epoch


def _clock_args(*argv: str):
    parser = OneLineParser(prog="test")
    add_clock_flags(parser)
    return parser.parse_args(list(argv))


def test_the_flag_takes_unix_seconds_or_a_file():
    assert _clock_args("--epoch", "1700000000.5").epoch == 1700000000.5
    assert _clock_args("--epoch", "@/tmp/run/epoch").epoch == EpochFile("/tmp/run/epoch")


def test_a_process_marks_itself_ready_then_takes_the_epoch_written_later(tmp_path):
    epoch_file = tmp_path / "epoch"
    got = []
    waiter = threading.Thread(target=lambda: got.append(mission_clock(_clock_args("--epoch", f"@{epoch_file}",
                                                                                  "--speedup", "2"))))
    waiter.start()
    deadline = time.monotonic() + 5.0
    while not ready_marker(epoch_file, os.getpid()).exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    assert ready_marker(epoch_file, os.getpid()).exists() and not got  # ready, still waiting
    release_epoch(epoch_file, 1700000123.25)
    waiter.join(5.0)
    assert got[0].epoch_unix_s == 1700000123.25 and got[0].speedup == 2.0


def test_no_epoch_in_time_is_a_one_line_error(tmp_path):
    with pytest.raises(EpochTimeout, match="no epoch in"):
        wait_for_epoch(tmp_path / "epoch", timeout_s=0.05)


def test_a_program_waiting_for_its_epoch_dies_on_sigterm(tmp_path):
    """The runner stops children that never got an epoch (Ctrl-C during the start-up) by SIGTERM."""
    epoch_file = tmp_path / "epoch"
    child = subprocess.Popen([sys.executable, "-m", "sitl.relay_cli", "--mission", str(REPO / "missions" / "default.yaml"),
                              "--epoch", f"@{epoch_file}"], cwd=REPO, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0
        while not ready_marker(epoch_file, child.pid).exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert child.poll() is None
        child.terminate()
        assert child.wait(10) != 0
    finally:
        child.kill()
        child.wait()
