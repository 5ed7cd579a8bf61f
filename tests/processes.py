"""Helpers for tests that start real child processes: start, and always stop by pid."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STACKS_WAIT_S = 2.0  # after SIGUSR1, for a stuck child to print its stacks (vehicle_agent.process)


def as_from_a_terminal() -> None:
    """``preexec_fn`` of the children whose Ctrl-C a test plays: SIGINT as a terminal leaves it
    (the default action), whatever this test process inherited.  A shell's background job (``cmd
    &`` without job control) runs with SIGINT ignored, its children inherit that, and a Python
    program started so never turns SIGINT into KeyboardInterrupt: two fresh-clone runs of the suite
    started that way saw ``mission run`` and ``sweep`` ignore the tests' SIGINT (issue 25)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def kill_with_stacks(process: subprocess.Popen) -> tuple[str, str]:
    """SIGKILL a child that did not stop in time, having first asked it for every thread's stack
    (SIGUSR1: our programs print them to stderr), so that the test's failure says where it hung;
    its stdout and stderr."""
    try:
        os.kill(process.pid, signal.SIGUSR1)
        time.sleep(STACKS_WAIT_S)
        process.kill()
    except ProcessLookupError:
        pass
    return process.communicate()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ChildProcesses:
    """Starts ``python -m MODULE ARGS`` children; :meth:`stop_all` terminates each by pid
    (SIGTERM, then SIGKILL after a grace period) and is safe to call twice."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen] = []

    def start(self, module: str, *args: str, env: dict | None = None) -> subprocess.Popen:
        child = subprocess.Popen(
            [sys.executable, "-m", module, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, env={**os.environ, **(env or {})}, preexec_fn=as_from_a_terminal,
        )
        self.children.append(child)
        return child

    def stop(self, child: subprocess.Popen, grace_s: float = 5.0) -> tuple[str, str]:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGTERM)
        try:
            out, err = child.communicate(timeout=grace_s)
        except subprocess.TimeoutExpired:
            out, err = kill_with_stacks(child)
        return out, err

    def stop_all(self) -> None:
        for child in self.children:
            self.stop(child)
        self.children.clear()


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


#: A three-vehicle beacon mission (a configuration insensitive to perturbations), for the
#: multi-process tests: ``TEAM_MISSION.format(duration=..., comms=...)``.
TEAM_MISSION = """
name: ci-beacon-both
duration_s: {duration}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  turns: [{{start_s: 10.0, end_s: 20.0, rate_rad_s: 0.05}}]
  sensor_period_s: 1.0
vehicles:
  steering_tau_s: 1.0
  initial:
    - {{position_m: [0.0, 0.0], heading_rad: 0.0}}
    - {{position_m: [3.0, 0.0], heading_rad: 1.5708}}
    - {{position_m: [0.0, 3.0], heading_rad: 3.1416}}
control: {{law: beacon}}
comms: {comms}
"""
TEAM_COMMS = "{period_s: 1.0, delay_s: 0.5}"


def write_team_mission(path: Path, duration_s: float, comms: str = TEAM_COMMS) -> Path:
    """``TEAM_MISSION`` of ``duration_s`` mission seconds with ``comms`` (a YAML mapping) at ``path``."""
    path.write_text(TEAM_MISSION.format(duration=duration_s, comms=comms))
    return path


class MissionRunner:
    """``python -m gcs mission run MISSION --out OUT -q FLAGS`` as a child of the test, with what
    the tests need to watch it: its children from ``OUT/processes.json``, their logs, the mission
    clock.  :meth:`kill_all` kills the runner and every child it lists, by pid (every life)."""

    def __init__(self, mission: Path, out: Path, *flags: str) -> None:
        self.out = out
        self.pids: set[int] = set()
        self.process = subprocess.Popen([sys.executable, "-m", "gcs", "mission", "run", str(mission), "--out", str(out),
                                         "-q", *flags], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True, preexec_fn=as_from_a_terminal)

    def children(self, timeout_s: float = 30.0) -> dict:
        """``processes.json`` (waiting for it): ``{"epoch_unix_s", "speedup", "children": {...}}``."""
        path = self.out / "processes.json"
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                data = json.loads(path.read_text())
                self.pids.update(c["pid"] for c in data["children"].values() if c["pid"])
                return data
            except (OSError, ValueError):
                if time.monotonic() > deadline or self.process.poll() is not None:
                    raise AssertionError(f"no {path} (runner exit {self.process.poll()})") from None
                time.sleep(0.1)

    def _listed(self) -> dict:
        """The children ``processes.json`` lists now ({} without one)."""
        try:
            return json.loads((self.out / "processes.json").read_text())["children"]
        except (OSError, ValueError, KeyError):
            return {}

    def pid_of(self, name: str) -> int:
        return self.children()["children"][name]["pid"]

    def mission_time_s(self) -> float:
        """The mission clock now (-inf until the runner has set the epoch)."""
        data = self.children()
        if data["epoch_unix_s"] is None:
            return -math.inf
        return (time.time() - data["epoch_unix_s"]) * data["speedup"]

    def wait_until(self, mission_s: float, timeout_s: float = 60.0) -> float:
        """Sleep until the mission clock reads ``mission_s``; the mission time then."""
        deadline = time.monotonic() + timeout_s
        while (now := self.mission_time_s()) < mission_s:
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise AssertionError(f"mission time {mission_s} s never came (runner exit {self.process.poll()})")
            time.sleep(0.02)
        return now

    def wait_for_log(self, name: str, text: str, timeout_s: float = 60.0) -> None:
        """Wait until child ``name``'s log says ``text``."""
        path = self.out / "processes" / f"{name}.log"
        deadline = time.monotonic() + timeout_s
        while not (path.exists() and text in path.read_text(errors="replace")):
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise AssertionError(f"{name} never logged {text!r} (runner exit {self.process.poll()})")
            time.sleep(0.1)

    def reap(self, timeout_s: float = 120.0) -> tuple[str, str]:
        """Wait for the runner to end; its stdout and stderr."""
        try:
            return self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            out, err = kill_with_stacks(self.process)
            alive_children = [name for name, c in self._listed().items() if c.get("pid") and alive(c["pid"])]
            return out, f"{err}\n(runner killed after {timeout_s:g} s; children still alive: {alive_children})"

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    def kill_all(self) -> None:
        """SIGKILL the runner and every child it listed (safe to call twice)."""
        if self.process.poll() is None:
            self.process.kill()
        self.process.communicate()
        try:
            self.children(timeout_s=0.0)
        except AssertionError:
            pass
        for pid in self.pids:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        # A runner killed before its own cleanup leaves its network namespaces (--hosts netns):
        # they are named after its pid (gcs.hosts, sitl.netns).
        from sitl.netns import remove_stale

        remove_stale(f"{self.process.pid % 10**8}-")
