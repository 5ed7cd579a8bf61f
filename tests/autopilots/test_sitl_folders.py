"""The real-autopilot tests skip only when their build is not asked for: a variable that names a
folder without the binaries is a broken build, and fails (issue 22: it used to skip, so a broken
build in CI read as "not installed")."""

from __future__ import annotations

import pytest

from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE
from tests.autopilots.conftest import require_sitl


@pytest.mark.parametrize("variable, needs", [(ARDUPILOT_DIR_VARIABLE, ("arducopter",)), (PX4_DIR_VARIABLE, ("bin/px4",))])
def test_an_unset_variable_skips_and_a_folder_without_the_build_fails(variable, needs, tmp_path, monkeypatch):
    monkeypatch.delenv(variable, raising=False)
    with pytest.raises(pytest.skip.Exception, match=f"{variable} is not set"):
        require_sitl(variable, needs)
    monkeypatch.setenv(variable, str(tmp_path))  # a folder, but no build in it
    with pytest.raises(pytest.fail.Exception, match=f"{variable}=.* has no {needs[0]}"):
        require_sitl(variable, needs)
    monkeypatch.setenv(variable, str(tmp_path / "no-such-folder"))
    with pytest.raises(pytest.fail.Exception, match="is not a folder"):
        require_sitl(variable, needs)
