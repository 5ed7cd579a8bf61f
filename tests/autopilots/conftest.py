"""Fixtures for the tests that fly real autopilot SITL (``sitl.real_autopilots``).

They read only the environment variables ``SWARMTRACK_ARDUPILOT_DIR`` and ``SWARMTRACK_PX4_DIR``
(CI's ``.ci/run`` sets them when the binaries are there); without them every test here is skipped,
with the reason saying how to get the binaries.  A variable that is set but names a folder without
the binaries fails the tests instead: a broken build must not read as "not installed"."""

from __future__ import annotations

import os

import pytest

from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE, SitlInstance, SitlNotFound, sitl_directory


def require_sitl(variable: str, needs: tuple[str, ...] = ()):
    """The folder the variable names; skip the test if the variable is not set, fail it if the
    folder lacks what the test needs (each message names the variable and how to get the build)."""
    try:
        return sitl_directory(variable, needs=needs)
    except SitlNotFound as missing:
        skip_or_fail(variable, missing)


def skip_or_fail(variable: str, missing: SitlNotFound | str):
    """Skip the test for a build that is not asked for (``variable`` unset); fail it for one
    that is asked for and broken (``missing`` says what is wrong)."""
    if os.environ.get(variable):
        pytest.fail(f"{missing} (set, so the build is expected there: unset it to skip these tests)")
    pytest.skip(str(missing))


@pytest.fixture
def ardupilot_dir():
    """``SWARMTRACK_ARDUPILOT_DIR`` (skips without it)."""
    return require_sitl(ARDUPILOT_DIR_VARIABLE, ("arducopter",))


@pytest.fixture
def px4_dir():
    """``SWARMTRACK_PX4_DIR`` (skips without it)."""
    return require_sitl(PX4_DIR_VARIABLE, ("bin/px4",))


@pytest.fixture
def sitl_instances():
    """Collects started SITL instances (``sitl_instances.append(start_...(...))``); each is
    stopped by pid (process group) at the end, even if the test failed."""
    started: list[SitlInstance] = []
    yield started
    for instance in started:
        instance.stop()
