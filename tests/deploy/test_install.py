"""The install of docs/deploy.md, run as written: the wheel built from a copy of the tree, a
fresh venv on the board's Python, the wheel with ``-c requirements.lock`` (the whole package) or
without its dependencies (the agent alone), and the installed ``swarmtrack agent`` run outside
the repository; and whether every locked package the wheel needs has a wheel for an aarch64
board (pip's resolver, asked of PyPI for another platform: nothing downloaded)."""

from __future__ import annotations

import json
import re
import subprocess
import time
from pathlib import Path

from tests.deploy.guide import run_block
from tests.processes import REPO

#: What the agent alone needs (vehicle_agent imports numpy, pymavlink and yaml only) and
#: pymavlink's own dependencies.
AGENT_DISTRIBUTIONS = {"numpy", "pymavlink", "pyyaml", "fastcrc", "lxml"}
#: The ground station's, which the agent's install leaves out.
GROUND_STATION_DISTRIBUTIONS = {"rerun-sdk", "matplotlib", "dask", "distributed", "tqdm", "pyarrow"}


def _installed(venv: Path) -> dict[str, str]:
    listed = subprocess.run([str(venv / "bin" / "pip"), "list", "--format=json"], capture_output=True, text=True,
                            check=True, timeout=120).stdout
    return {p["name"].lower().replace("_", "-"): p["version"] for p in json.loads(listed)}


def _locked() -> dict[str, str]:
    pins = re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)$", (REPO / "requirements.lock").read_text(), re.M)
    return {name.lower().replace("_", "-"): version for name, version in pins}


def _runs_from_the_venv(venv: Path, cwd: Path) -> str:
    """Where the installed package is imported from, asked the way a service would: its own
    interpreter, from a folder outside the repository, with no PYTHONPATH."""
    done = subprocess.run([str(venv / "bin" / "python"), "-c", "import vehicle_agent, gcs; print(vehicle_agent.__file__)"],
                          cwd=cwd, env={"PATH": "/usr/bin:/bin"}, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_the_wheel_installs_with_the_lock_and_its_agent_runs_outside_the_repository(board, full_install, tmp_path):
    output = board.outputs["install"]
    assert "usage: swarmtrack agent [-h] --sysid SYSID --mission FILE" in output
    installed = _installed(full_install)
    locked = _locked()
    assert installed["swarmtrack"] == "0.1.0"
    for name, version in installed.items():
        if name in locked:
            assert version == locked[name], f"{name} {version} installed, {locked[name]} locked"
    assert {"pymavlink", "numpy", "rerun-sdk", "dask"} <= set(installed)
    check = subprocess.run([str(full_install / "bin" / "pip"), "check"], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout
    origin = _runs_from_the_venv(full_install, tmp_path)
    assert origin.startswith(str(full_install)) and not origin.startswith(str(REPO)), origin
    # the installed console script, outside the repository, no PYTHONPATH: every command's flags
    done = subprocess.run([str(full_install / "bin" / "swarmtrack"), "mission", "run", "--help"], cwd=tmp_path,
                          env={"PATH": "/usr/bin:/bin"}, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "--autopilot" in done.stdout, done.stderr


def test_the_agent_alone_installs_three_distributions_and_runs(board, agent_install, full_install, tmp_path):
    output = board.outputs["install-agent"]
    assert "usage: swarmtrack agent [-h] --sysid SYSID --mission FILE" in output
    installed = set(_installed(agent_install)) - {"pip", "setuptools", "swarmtrack"}
    assert installed == AGENT_DISTRIBUTIONS, installed
    assert not installed & GROUND_STATION_DISTRIBUTIONS
    origin = _runs_from_the_venv(agent_install, tmp_path)
    assert origin.startswith(str(agent_install)), origin
    keygen = subprocess.run([str(agent_install / "bin" / "swarmtrack"), "keygen", str(tmp_path / "k.key")], cwd=tmp_path,
                            env={"PATH": "/usr/bin:/bin"}, capture_output=True, text=True, timeout=60)
    assert keygen.returncode == 0 and "key id" in keygen.stdout, keygen.stderr
    # what pip says about it, as the guide warns: the ground station's dependencies are missing
    check = subprocess.run([str(agent_install / "bin" / "pip"), "check"], capture_output=True, text=True, timeout=120)
    assert check.returncode != 0 and "rerun-sdk" in check.stdout, check.stdout


def test_every_package_the_wheel_needs_has_a_wheel_for_an_aarch64_board(dev_tree, wheel):
    started = time.monotonic()
    done = run_block("aarch64", dev_tree)
    took = time.monotonic() - started
    report = json.loads((dev_tree / "aarch64.json").read_text())
    files = {item["metadata"]["name"].lower().replace("_", "-"): item["download_info"]["url"].rsplit("/", 1)[-1]
             for item in report["install"]}
    assert sorted(done.stdout.split()) == sorted(files.values())  # the block's own listing
    assert files.pop("swarmtrack") == wheel.name
    locked = _locked()
    needs = {}
    for name, filename in files.items():
        assert filename.endswith(".whl"), f"{name}: {filename} is not a wheel (the board would build it)"
        assert f"-{locked[name]}-" in filename, f"{name}: {filename} is not the locked {locked[name]}"
        tags = filename[:-len(".whl")].split("-")[-1].split(".")
        if tags != ["any"]:
            glibcs = [(2, 17) if t == "manylinux2014_aarch64" else tuple(map(int, t.split("_")[1:3]))
                      for t in tags if t.endswith("_aarch64") and t.startswith("manylinux")]
            assert glibcs, f"{name}: {filename} is not for aarch64"
            needs[name] = min(glibcs)  # a wheel runs on the oldest glibc among its tags
    newest = max(needs.values())
    print(f"\naarch64, CPython 3.11, asked of PyPI in {took:.1f} s: {len(files)} packages, every one a wheel: "
          f"{len(files) - len(needs)} pure Python, {len(needs)} built for aarch64 ({', '.join(sorted(needs))}); "
          f"glibc {newest[0]}.{newest[1]} or newer needed, by {', '.join(sorted(n for n, g in needs.items() if g == newest))}")
    assert {"numpy", "pymavlink", "pyyaml", "rerun-sdk"} <= set(needs), "the platform options did not apply"
