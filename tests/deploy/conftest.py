"""Fixtures of the deployment tests, each made once per session with the guide's own commands
(docs/deploy.md): the wheel built from a copy of the tree, and the two installs of a companion
computer (the whole package with the lock, and the agent alone), in a folder that every user may
read (the unit's agent runs unprivileged), removed at the end."""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.deploy.board import board_python, copy_of_the_tree, tree_size_mb
from tests.deploy.guide import BOARD_VENV, read_environment_file, run_block, write_settings
from tests.processes import REPO


@dataclass
class Board:
    """The board's folders: ``home`` (what was copied over: the wheel, the lock), ``root`` (every
    user may read it: venvs, /etc/swarmtrack, /run), the board's Python, and what each step took."""

    root: Path
    home: Path
    python: str
    timings_s: dict[str, float] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)

    @property
    def python_dir(self) -> str:
        return str(Path(self.python).parent)


@pytest.fixture(scope="session")
def dev_tree(tmp_path_factory) -> Path:
    """A copy of the tree, where the guide's development-machine blocks run (``dist/`` and the
    rest appear there only), with this interpreter's virtualenv as its ``.venv`` (the README's)."""
    tree = copy_of_the_tree(tmp_path_factory.mktemp("dev-tree"))
    os.symlink(sys.prefix, tree / ".venv")
    return tree


@pytest.fixture(scope="session")
def wheel(dev_tree) -> Path:
    """The guide's block ``wheel``: ``pip wheel --no-deps -w dist .`` in the copy of the tree."""
    started = time.monotonic()
    run_block("wheel", dev_tree)
    built = sorted((dev_tree / "dist").glob("swarmtrack-*.whl"))
    assert len(built) == 1, f"dist/ holds {built}"
    print(f"\nwheel: {built[0].name}, {built[0].stat().st_size / 1e3:.0f} kB in {time.monotonic() - started:.1f} s")
    return built[0]


@pytest.fixture(scope="session")
def board(wheel):
    """The board, with the wheel and the lock "copied over" into its home."""
    root = Path(tempfile.mkdtemp(prefix="swarmtrack-board-"))
    try:
        root.chmod(0o755)
        home = root / "home"
        home.mkdir()
        shutil.copy2(wheel, home)
        shutil.copy2(REPO / "requirements.lock", home)
        yield Board(root=root, home=home, python=board_python())
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _install(board: Board, block: str, name: str) -> Path:
    venv = board.root / name
    started = time.monotonic()
    done = run_block(block, board.home, {BOARD_VENV: str(venv)}, path_first=board.python_dir, timeout_s=600)
    board.timings_s[block] = time.monotonic() - started
    board.outputs[block] = done.stdout + done.stderr
    print(f"\n{block}: {board.python} venv, {tree_size_mb(venv):.0f} MB in {board.timings_s[block]:.1f} s")
    return venv


@pytest.fixture(scope="session")
def _agent_install_started(board):
    """The agent-alone install, started in a thread of its own, so that it runs beside the whole
    package's (pip mostly waits on the network and the disk): ``(thread, result)``."""
    result: dict = {}

    def install() -> None:
        try:
            result["venv"] = _install(board, "install-agent", "opt-swarmtrack-agent")
        except BaseException as error:  # handed to the fixture that waits for it
            result["error"] = error

    thread = threading.Thread(target=install, name="install-agent", daemon=True)
    thread.start()
    yield thread, result
    thread.join(timeout=600)


@pytest.fixture(scope="session")
def full_install(board, _agent_install_started) -> Path:
    """The guide's block ``install``: a venv on the board's Python, the wheel with ``-c
    requirements.lock``, and ``swarmtrack agent --help``."""
    return _install(board, "install", "opt-swarmtrack")


@pytest.fixture(scope="session")
def agent_install(_agent_install_started) -> Path:
    """The guide's block ``install-agent``: the wheel without its dependencies, then the agent's
    three (numpy, pymavlink, PyYAML) from the lock."""
    thread, result = _agent_install_started
    thread.join(timeout=600)
    if "error" in result:
        raise result["error"]
    return result["venv"]


#: A one-vehicle mission for the flights of the deployment tests (the law for one vehicle).
MISSION_YAML = """\
name: deploy-test
duration_s: 600.0
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  sensor_period_s: 1.0
vehicles:
  speed_m_s: 1.0
  steering_tau_s: 0.5
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
control: {law: beacon}
comms: {period_s: 1.0, delay_s: 0.0}
"""


@pytest.fixture(scope="session")
def team_key(dev_tree) -> tuple[Path, str]:
    """The guide's block ``keygen``, on the "ground station" (the copy of the tree): the key
    file and the key id it printed."""
    done = run_block("keygen", dev_tree)
    key_id = re.search(r"key id ([0-9a-f]{8})", done.stdout)
    assert key_id, done.stdout
    return dev_tree / "team.key", key_id[1]


@dataclass
class VehicleSettings:
    """Vehicle 1's ``/etc/swarmtrack`` on the board (``etc``): the mission, the team's key
    installed as the guide says (mode 0600, owned by the agent's user), the settings file made
    from ``deploy/vehicle.env``; ``run`` plays ``/run``."""

    etc: Path
    run: Path
    env_file: Path
    key_id: str
    owner: int | None

    def write(self, **values: str) -> dict[str, str]:
        """The settings file with these values (the rest as shipped); what systemd would read."""
        write_settings(self.env_file, values)
        return read_environment_file(self.env_file)

    def write_kinematic(self, autopilot: str, swarm: str, target: str, epoch_unix_s: float) -> dict[str, str]:
        """The settings of an agent flying our SITL vehicle: this folder's mission and key, the
        kinematic profile, these links and epoch."""
        return self.write(MISSION=str(self.etc / "mission.yaml"), PROFILE="kinematic", AUTOPILOT=autopilot,
                          SWARM=swarm, TARGET=target, SIGNING_KEY=str(self.etc / "team.key"), EPOCH=str(epoch_unix_s))


@pytest.fixture
def vehicle1(board, team_key):
    """Vehicle 1's settings folder, made afresh for each test (removed after it)."""
    from tests.deploy.board import SERVICE_UID, unit_user_flags
    from tests.deploy.guide import Unit

    etc = Path(tempfile.mkdtemp(prefix="etc-", dir=board.root))
    run = Path(tempfile.mkdtemp(prefix="run-", dir=board.root))
    try:
        for folder in (etc, run):
            folder.chmod(0o755)
        (etc / "mission.yaml").write_text(MISSION_YAML)
        key = etc / "team.key"
        shutil.copy2(team_key[0], key)
        key.chmod(0o600)
        owner = SERVICE_UID if unit_user_flags(Unit.read()) is not None else None
        if owner is not None:
            os.chown(key, owner, owner)
        yield VehicleSettings(etc=etc, run=run, env_file=etc / "vehicle1.env", key_id=team_key[1], owner=owner)
    finally:
        shutil.rmtree(etc, ignore_errors=True)
        shutil.rmtree(run, ignore_errors=True)
