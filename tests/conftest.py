"""Fixtures shared by every test package."""

from __future__ import annotations

import pytest

from tests.processes import ChildProcesses, MissionRunner


@pytest.fixture
def processes():
    """Start real child processes; each is stopped by pid at the end, even if the test fails."""
    children = ChildProcesses()
    yield children
    children.stop_all()


@pytest.fixture
def mission_runs():
    """Start ``swarmtrack mission run`` children (``mission_runs(MISSION, OUT, *flags)``); at the
    end each runner and every child its ``processes.json`` lists are killed by pid, even if the
    test failed."""
    runners: list[MissionRunner] = []

    def start(mission, out, *flags: str) -> MissionRunner:
        runner = MissionRunner(mission, out, *flags)
        runners.append(runner)
        return runner

    yield start
    for runner in runners:
        runner.kill_all()
