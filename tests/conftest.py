"""Fixtures shared by every test package."""

from __future__ import annotations

import pytest

from tests.processes import ChildProcesses


@pytest.fixture
def processes():
    """Start real child processes; each is stopped by pid at the end, even if the test fails."""
    children = ChildProcesses()
    yield children
    children.stop_all()
