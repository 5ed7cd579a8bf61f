"""A companion computer played on this machine: the wheel built from a copy of the tree, the
board's Python, its virtualenvs in a folder every user may read (the unit runs the agent as an
unprivileged user), the autopilot's serial port (a pseudo-terminal bridged to a kinematic SITL
vehicle's UDP link) and the agent started exactly as the unit's ExecStart, user and capabilities
say (:func:`start_as_the_unit`)."""

from __future__ import annotations

import functools
import grp
import json
import os
import select
import shutil
import socket
import subprocess
import sys
import termios
import threading
import time
import tty
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from tests.deploy.guide import BOARD_VENV, SERVICE_PATH, UNIT, Unit
from tests.processes import REPO, as_from_a_terminal

#: The unprivileged user the tests run the unit's agent as (the unit's User=swarmtrack does not
#: exist here): "nobody".
SERVICE_UID = 65534


@functools.lru_cache(maxsize=None)
def board_python() -> str:
    """The Python a board's ``python3 -m venv`` uses: Debian's own /usr/bin/python3 where it is
    3.11 or newer with venv (as on Debian 12 or Raspberry Pi OS 12), else this interpreter's."""
    candidate = "/usr/bin/python3"
    if os.path.exists(candidate):
        probe = subprocess.run([candidate, "-c", "import sys, ensurepip, venv; sys.exit(sys.version_info < (3, 11))"],
                               capture_output=True, timeout=30)
        if probe.returncode == 0:
            return candidate
    return sys.executable


def copy_of_the_tree(destination: Path) -> Path:
    """The repository's files as a developer has them (tracked and new, not ignored: no .venv,
    build/ or logs), copied into ``destination``, so that a build there litters nothing."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        source = REPO / name
        if source.is_file():
            target = destination / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return destination


def tree_size_mb(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink()) / 1e6


class SerialBridge:
    """The autopilot's UART on a companion computer, played by a pseudo-terminal: what the agent
    writes on the tty goes, frame by frame, to the SITL vehicle's UDP link, and the vehicle's
    datagrams come out on the tty.  Like a UART, it drops bytes when nobody reads the tty.  The
    tty belongs to root:dialout, mode 0660, as a board's serial ports do."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # raw before the agent opens it: no echo of the vehicle's bytes
        self.device = os.ttyname(self._slave)
        try:
            os.chown(self.device, 0, grp.getgrnam("dialout").gr_gid)
            os.chmod(self.device, 0o660)
        except (KeyError, PermissionError):
            pass
        os.set_blocking(self.master, False)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self._vehicle = None
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self.bytes_to_agent = 0
        self.bytes_from_agent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="serial-bridge", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.sock, self.master], [], [], 0.05)
            if self.sock in readable:
                data, self._vehicle = self.sock.recvfrom(65535)
                try:
                    self.bytes_to_agent += os.write(self.master, data)
                except (BlockingIOError, OSError):
                    pass  # nobody reads the tty: a UART's overrun
            if self.master in readable:
                try:
                    data = os.read(self.master, 65535)
                except OSError:
                    continue
                self.bytes_from_agent += len(data)
                for msg in self._parser.parse_buffer(data) or ():
                    if self._vehicle is not None and msg.get_type() != "BAD_DATA":
                        self.sock.sendto(msg.get_msgbuf(), self._vehicle)

    def port_closed(self) -> None:
        """What a UART's driver does when the last process holding the port closes it (the agent
        died): the bytes waiting to be read are gone.  (The test holds the pseudo-terminal open
        throughout, so without this a restarted agent would read the dead one's backlog.)"""
        termios.tcflush(self._slave, termios.TCIFLUSH)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.sock.close()


@functools.lru_cache(maxsize=None)
def _service_user_can_run(python: str) -> bool:
    """Whether "nobody" can run ``python`` here (root, setpriv, and a Python outside root's home)."""
    if os.geteuid() != 0 or shutil.which("setpriv") is None:
        return False
    probe = subprocess.run(["setpriv", f"--reuid={SERVICE_UID}", f"--regid={SERVICE_UID}", "--clear-groups", python,
                            "-c", "pass"], cwd="/", capture_output=True, timeout=30)
    return probe.returncode == 0


def unit_user_flags(unit: Unit) -> list[str] | None:
    """``setpriv`` flags that give a process what the unit's User=, SupplementaryGroups=,
    AmbientCapabilities=, CapabilityBoundingSet= and NoNewPrivileges= give the service, with
    "nobody" for its user; None where that cannot be done here (not root, no setpriv, or a board
    Python that nobody may run): the agent then runs as this user."""
    if not _service_user_can_run(board_python()):
        return None

    def caps(key: str) -> list[str]:
        values = " ".join(unit.sections["Service"].get(key, [])).split()
        return [c.lower().removeprefix("cap_") for c in values]

    groups = []
    for name in " ".join(unit.sections["Service"].get("SupplementaryGroups", [])).split():
        try:
            groups.append(str(grp.getgrnam(name).gr_gid))
        except KeyError:
            pass
    flags = [f"--reuid={SERVICE_UID}", f"--regid={SERVICE_UID}",
             f"--groups={','.join(groups)}" if groups else "--clear-groups"]
    ambient = caps("AmbientCapabilities")
    if ambient:
        flags += [f"--inh-caps={','.join('+' + c for c in ambient)}",
                  f"--ambient-caps={','.join('+' + c for c in ambient)}"]
    bounding = caps("CapabilityBoundingSet")
    if bounding:
        flags.append(f"--bounding-set=-all,{','.join('+' + c for c in bounding)}")
    if unit.has("Service", "NoNewPrivileges") and unit.get("Service", "NoNewPrivileges") in ("yes", "true", "1"):
        flags.append("--no-new-privs")
    return flags


def service_environment(settings: dict[str, str], runtime_directory: Path) -> dict[str, str]:
    """What systemd gives a system service with User=: its own PATH, HOME, USER, LANG, the
    RUNTIME_DIRECTORY, and the EnvironmentFile's variables; nothing of this test's (no
    PYTHONPATH, no virtualenv)."""
    return {"PATH": SERVICE_PATH, "HOME": "/", "USER": "nobody", "LOGNAME": "nobody", "LANG": "C.UTF-8",
            "RUNTIME_DIRECTORY": str(runtime_directory), **settings}


def start_as_the_unit(unit: Unit, settings: dict[str, str], instance: str, runtime_root: Path, log: Path,
                      user_flags: list[str] | None) -> subprocess.Popen:
    """The agent as systemd starts ``swarmtrack-agent@INSTANCE``: the ExecStart argv with the
    settings' variables, in ``/`` (a service's working directory), with the service's environment,
    its runtime directory made (RuntimeDirectory=), as the unit's user with its capabilities
    (``user_flags``, from :func:`unit_user_flags`; None: as this user), stdout and stderr into
    ``log`` (the journal)."""
    runtime_directory = runtime_root / "swarmtrack" / instance
    runtime_directory.mkdir(parents=True, exist_ok=True)
    if user_flags is not None:
        os.chown(runtime_directory, SERVICE_UID, SERVICE_UID)
    argv = unit.exec_start(settings, instance, str(runtime_root))
    if user_flags is not None:
        argv = ["setpriv", *user_flags, "--", *argv]
    journal = open(log, "a", encoding="utf-8")
    try:
        return subprocess.Popen(argv, cwd="/", env=service_environment(settings, runtime_directory), stdout=journal,
                                stderr=subprocess.STDOUT, text=True, preexec_fn=as_from_a_terminal)
    finally:
        journal.close()


# ------------------------------------------------------------------------------- watching it

#: The unit's instance in the tests: swarmtrack-agent@vehicle1.
INSTANCE = "vehicle1"


def unit_for(install: Path, folder: Path) -> Unit:
    """The unit as installed on the board (written into ``folder``), its ExecStart pointing at
    the venv ``install`` instead of /opt/swarmtrack."""
    (folder / UNIT.name).write_text(UNIT.read_text().replace(BOARD_VENV, str(install)))
    return Unit.read(folder / UNIT.name)


def wait_until(condition, timeout_s: float, what: str, poll_s: float = 0.05):
    """``condition()``'s first true value, or fail after ``timeout_s`` saying ``what`` never came."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        time.sleep(poll_s)


def read_stats(path: Path) -> dict | None:
    """The agent's stats file (``--stats-file``), or None before its first write."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def phase_is(path: Path, phase: str):
    """A condition for :func:`wait_until`: the stats file says ``phase`` (its whole content then)."""
    return lambda: (s := read_stats(path)) is not None and s.get("phase") == phase and s


def heartbeat_of_vehicle_1(client, custom_mode: int, timeout_s: float, armed: bool = True):
    """The next HEARTBEAT of vehicle 1's autopilot showing ``custom_mode`` (armed or not)."""
    return client.recv("HEARTBEAT", timeout_s=timeout_s, condition=lambda m: m.get_srcSystem() == 1
                       and m.get_srcComponent() == 1 and m.custom_mode == custom_mode
                       and bool(m.base_mode & 128) == armed)
