"""Real autopilot SITL instances: ArduCopter, ArduPlane and PX4 (SIH), one process each, loopback only.

The binaries are not part of this project: each function takes the folder that holds them, or reads
it from an environment variable, never from a fixed path:

* ``SWARMTRACK_ARDUPILOT_DIR``: a folder holding ``arducopter`` and/or ``arduplane`` (ArduPilot's
  SITL build: ``./waf configure --board sitl && ./waf copter plane``, binaries under
  ``build/sitl/bin/``), their default parameter files ``copter.parm`` / ``plane.parm``
  (ArduPilot's ``Tools/autotest/default_params/copter.parm`` and ``Tools/autotest/models/plane.parm``)
  and ``bindlo.so``, an LD_PRELOAD shim that turns binds to the any-address into loopback;
* ``SWARMTRACK_PX4_DIR``: a folder holding PX4's ``bin/px4`` (``make px4_sitl_default``; the
  ``build/px4_sitl_default/bin`` folder with its ``etc/``), optionally ``run-px4.sh``, and
  ``bindlo.so``.

Every instance runs with ``LD_PRELOAD=<folder>/bindlo.so`` (no socket beyond 127.0.0.1), in a run
directory of its own (ArduPilot writes ``eeprom.bin``, ``logs/`` and ``terrain/`` in its working
directory; PX4 its parameters, dataman and logs), a fresh temporary one unless given, with its
output (stdout and stderr) in ``<run_dir>/sitl.log``.

Ports of instance I (the same layout as ArduPilot's and PX4's own multi-vehicle tools):

================  ======================================  ===========================================
                  ArduPilot (``-I I``)                     PX4 (``-i I``, MAV_SYS_ID = I + 1)
================  ======================================  ===========================================
agent             ``tcp:127.0.0.1:5760+10·I`` (SERIAL0)    ``udpin:127.0.0.1:14540+I`` (PX4 sends there)
observer / GCS    ``tcp:127.0.0.1:5762+10·I`` (SERIAL1),   ``udpout:127.0.0.1:18570+I`` (PX4 answers
                  ``tcp:127.0.0.1:5763+10·I`` (SERIAL2)    where it hears from: send a HEARTBEAT first)
simulator truth   SIMSTATE on any of its links             ``udpin:127.0.0.1:19410+I`` (HIL_STATE_QUATERNION)
================  ======================================  ===========================================

Two ArduPilot pitfalls this module handles or documents:

* it does not boot (no HEARTBEAT, its clock stands still) until a client connects to SERIAL0:
  :func:`start_ardupilot` returns once SERIAL0 listens; the boot starts when the agent connects;
* it exits by itself when its parent process dies (it watches its parent pid): the process that
  calls :func:`start_ardupilot` must stay alive as long as the instance should (a test, the mission
  runner), not a launcher script that exits.

API (all that a bench or a test needs)::

    from sitl.real_autopilots import Home, start_ardupilot, start_px4

    with start_ardupilot("copter", instance=0, home=Home(-35.363261, 149.165230, 584.0, 90.0)) as sitl:
        sitl.agent_connection      # 'tcp:127.0.0.1:5760'
        sitl.observer_connections  # ['tcp:127.0.0.1:5762', 'tcp:127.0.0.1:5763']
        ...                        # sitl.stop() on leaving the block (also safe to call twice)

    px4 = start_px4("quadx", instance=1, home=Home(47.397742, 8.545594, 488.0))
    px4.agent_connection           # 'udpin:127.0.0.1:14541'
    px4.stop()

:class:`SitlNotFound` (a ``ValueError``: one line, naming the variable or the missing file) is
raised when the binaries are not there; :func:`sitl_directory` only finds the folder.
:class:`SitlPortsInUse` is raised when something already holds the instance's ports (another
bench's instance of the same number: an agent would connect to it); :func:`free_instance` gives the
first free instance number.
"""

from __future__ import annotations

import os
import signal
import sys
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from vehicle_agent.conventions import OFFBOARD_BASE_PORT
from vehicle_agent.process import die_with_parent

ARDUPILOT_DIR_VARIABLE = "SWARMTRACK_ARDUPILOT_DIR"
PX4_DIR_VARIABLE = "SWARMTRACK_PX4_DIR"
SHIM = "bindlo.so"

ARDUPILOT_SERIAL0_BASE_PORT = 5760
ARDUPILOT_INSTANCE_PORT_STEP = 10
PX4_OFFBOARD_BASE_PORT = OFFBOARD_BASE_PORT  # (PX4's own convention, which our SITL vehicles follow)
PX4_GCS_BASE_PORT = 18570
PX4_SIH_TRUTH_BASE_PORT = 19410

#: ArduPilot vehicle -> (binary, its default parameter file, the ``--model`` of the default frame).
ARDUPILOT_VEHICLES = {"copter": ("arducopter", "copter.parm", "+"), "plane": ("arduplane", "plane.parm", "plane")}
#: PX4 SIH airframes this module knows (``sihsim_<model>``).
PX4_MODELS = ("quadx", "airplane", "hex", "standard_vtol", "xvert")
#: How long ArduPilot may take to listen on SERIAL0, and PX4 to start its MAVLink links (wall s).
LISTEN_TIMEOUT_S = 20.0
STOP_GRACE_S = 5.0
BUILD_HINT = {
    ARDUPILOT_DIR_VARIABLE: "a folder holding ArduPilot's SITL build (arducopter, arduplane, copter.parm, plane.parm, "
                            "bindlo.so; build: ./waf configure --board sitl && ./waf copter plane)",
    PX4_DIR_VARIABLE: "a folder holding PX4's SITL build (bin/px4 with bin/etc, bindlo.so; build: make px4_sitl_default)",
}


class SitlNotFound(ValueError):
    """The SITL binaries are not where the argument or the environment variable says (one line)."""


class SitlPortsInUse(RuntimeError):
    """Another process (another instance with the same number, someone else's) holds the instance's
    ports: starting it would hand our agent someone else's autopilot.  Pick another instance
    (:func:`free_instance`)."""


@dataclass(frozen=True)
class Home:
    """Where an instance starts: WGS-84 latitude and longitude (degrees), altitude above mean sea level
    (metres) and heading (degrees clockwise from north; ArduPilot only: PX4's SIH starts facing north)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float = 0.0

    def ardupilot_arg(self) -> str:
        """``--home LAT,LON,ALT,HEADING``."""
        return f"{self.lat_deg:.9f},{self.lon_deg:.9f},{self.alt_m:.3f},{self.heading_deg:.3f}"


#: ArduPilot's own SITL default (CMAC, Canberra), used when no home is given.
DEFAULT_HOME = Home(-35.363261, 149.165230, 584.0, 353.0)
#: PX4 SIH's default start point (SIH_LOC_LAT0, SIH_LOC_LON0, SIH_LOC_H0: Zurich).
PX4_DEFAULT_HOME = Home(47.397742, 8.545594, 489.4)


@dataclass
class SitlInstance:
    """One running autopilot SITL process (started in a process group of its own).

    ``agent_connection`` is where the vehicle's agent connects (its ``--autopilot``);
    ``observer_connections`` are further links for a ground station or a test's observer (ArduPilot:
    SERIAL1 and SERIAL2; PX4: its GCS link, one client at a time); ``truth_connection`` is PX4's SIH
    simulator-truth stream (None for ArduPilot: its links carry SIMSTATE)."""

    autopilot: str  # "ardupilot" | "px4"
    vehicle: str  # ArduPilot "copter" | "plane"; PX4 a SIH model ("quadx", "airplane", ...)
    instance: int
    sysid: int
    home: Home
    agent_connection: str
    observer_connections: list[str]
    truth_connection: str | None
    run_dir: Path
    log_path: Path
    process: subprocess.Popen = field(repr=False)
    started_monotonic_s: float = 0.0

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def observer_connection(self) -> str:
        """The first observer/GCS link."""
        return self.observer_connections[0]

    def alive(self) -> bool:
        return self.process.poll() is None

    def log_text(self) -> str:
        """What the instance printed so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGTERM its process group, SIGKILL after ``grace_s``, and wait: its exit status (safe to
        call twice)."""
        if self.process.poll() is None:
            _signal_group(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                _signal_group(self.process.pid, signal.SIGKILL)
                self.process.wait()
        else:
            _signal_group(self.process.pid, signal.SIGKILL)  # (stragglers of its group, if any)
        return self.process.returncode

    def __enter__(self) -> "SitlInstance":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)  # the instance leads its own group (start_new_session)
    except (ProcessLookupError, PermissionError):
        pass


def sitl_directory(variable: str, directory: str | os.PathLike | None = None, needs: tuple[str, ...] = ()) -> Path:
    """The SITL folder: ``directory`` if given, else the environment variable ``variable``
    (``SWARMTRACK_ARDUPILOT_DIR`` or ``SWARMTRACK_PX4_DIR``); checks that each of ``needs`` is in it.
    :class:`SitlNotFound` (one line, naming the variable and how to get the build) if not."""
    if directory is None:
        value = os.environ.get(variable)
        if not value:
            raise SitlNotFound(f"{variable} is not set: set it to {BUILD_HINT[variable]}")
        where = f"{variable}={value}"
    else:
        value, where = os.fspath(directory), f"directory {os.fspath(directory)!r}"
    path = Path(value).expanduser().resolve()
    if not path.is_dir():
        raise SitlNotFound(f"{where} is not a folder: it should be {BUILD_HINT[variable]}")
    missing = [name for name in (*needs, SHIM) if not (path / name).exists()]
    if missing:
        raise SitlNotFound(f"{where} has no {', '.join(missing)}: it should be {BUILD_HINT[variable]}")
    return path


def _run_dir(run_dir: str | os.PathLike | None, prefix: str) -> Path:
    if run_dir is None:
        return Path(tempfile.mkdtemp(prefix=prefix))
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def listening_tcp_ports() -> set[int]:
    """The TCP ports in LISTEN state on this machine (/proc/net/tcp, state 0A): e.g. whether an
    ArduPilot instance has booted far enough to listen on SERIAL1 (it does after the first client
    connected to SERIAL0)."""
    ports: set[int] = set()
    try:
        with open("/proc/net/tcp") as table:
            next(table)
            for line in table:
                fields = line.split()
                if fields[3] == "0A":
                    ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    except OSError:
        pass
    return ports


def _bound_udp_ports() -> set[int]:
    ports: set[int] = set()
    try:
        with open("/proc/net/udp") as table:
            next(table)
            for line in table:
                ports.add(int(line.split()[1].rsplit(":", 1)[1], 16))
    except OSError:
        pass
    return ports


def instance_ports(autopilot: str, instance: int) -> tuple[set[int], set[int]]:
    """The (TCP, UDP) ports that instance ``instance`` of ``autopilot`` ("ardupilot", "px4") binds."""
    if autopilot == "ardupilot":
        base = ARDUPILOT_SERIAL0_BASE_PORT + ARDUPILOT_INSTANCE_PORT_STEP * instance
        return {base, base + 2, base + 3}, {5501 + ARDUPILOT_INSTANCE_PORT_STEP * instance}
    # its own (not those its agent and a truth observer listen on: they may be waiting for it)
    return set(), {PX4_OFFBOARD_BASE_PORT + 40 + instance, PX4_GCS_BASE_PORT + instance,
                   PX4_SIH_TRUTH_BASE_PORT + 40 + instance}


def ports_in_use(autopilot: str, instance: int) -> set[int]:
    """Those of the instance's ports that something on this machine already holds."""
    tcp, udp = instance_ports(autopilot, instance)
    return (tcp & listening_tcp_ports()) | (udp & _bound_udp_ports())


def free_instance(autopilot: str, first: int = 0) -> int:
    """The first instance number from ``first`` whose ports are all free ("ardupilot": 0-99, "px4": 0-9)."""
    last = 99 if autopilot == "ardupilot" else 9
    for instance in range(first, last + 1):
        if not ports_in_use(autopilot, instance):
            return instance
    raise SitlPortsInUse(f"every {autopilot} instance from {first} to {last} has its ports in use")


def _check_free(autopilot: str, instance: int) -> None:
    busy = ports_in_use(autopilot, instance)
    if busy:
        raise SitlPortsInUse(f"{autopilot} instance {instance}: ports {', '.join(map(str, sorted(busy)))} are in use "
                             f"(another instance?); free_instance({autopilot!r}) finds a free one")


def _wait_until(ready, process: subprocess.Popen, log_path: Path, what: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        if process.poll() is not None:
            tail = log_path.read_text(errors="replace").strip().splitlines()[-5:]
            raise RuntimeError(f"{what} exited with status {process.returncode} before it was ready: {' | '.join(tail)}")
        if time.monotonic() > deadline:
            _signal_group(process.pid, signal.SIGKILL)
            process.wait()
            raise RuntimeError(f"{what} not ready after {timeout_s:.0f} s (see {log_path})")
        time.sleep(0.05)


def _spawn(argv: list[str], cwd: Path, env: dict[str, str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "wb") as log_file:
        # SIGKILL when the process that started it dies: ArduPilot exits by itself then only once
        # booted, and one still waiting for its SERIAL0 client would linger.
        return subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=log_file,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                preexec_fn=die_with_parent(signal.SIGKILL))


def _px4_command_links(bin_dir: Path, into: Path) -> Path:
    """A folder of PX4's command links in the run directory: ``px4`` -> the binary, each
    ``px4-<command>`` -> ``px4`` (PX4's start-up scripts run them from PATH; a build copied without
    its symbolic links has them as 3-byte files reading "px4", which the shell cannot run), other
    files (``px4-alias.sh``) -> the originals."""
    into.mkdir(parents=True, exist_ok=True)
    (into / "px4").unlink(missing_ok=True)
    (into / "px4").symlink_to(bin_dir / "px4")
    for original in sorted(bin_dir.glob("px4-*")):
        link = into / original.name
        link.unlink(missing_ok=True)
        is_command = original.is_symlink() or (original.stat().st_size <= 16 and original.read_bytes().strip() == b"px4")
        link.symlink_to("px4" if is_command else original)
    return into


def ardupilot_command(vehicle: str, instance: int, home: Home, run_dir: Path, *, sysid: int, speedup: float = 1.0,
                      model: str | None = None, directory: str | os.PathLike | None = None,
                      params: dict[str, float] | None = None) -> tuple[list[str], dict[str, str]]:
    """``(argv, environment)`` of ArduPilot SITL ``vehicle`` instance ``instance``, to be run in
    ``run_dir`` (where its extra parameter file, ``SYSID_THISMAV`` and ``params``, is written)."""
    if vehicle not in ARDUPILOT_VEHICLES:
        raise ValueError(f"unknown ArduPilot vehicle {vehicle!r}; expected one of {', '.join(ARDUPILOT_VEHICLES)}")
    if not 0 <= instance <= 99:
        raise ValueError(f"instance must be 0-99, got {instance}")
    if not 1 <= sysid <= 254:
        raise ValueError(f"sysid must be 1-254, got {sysid}")
    binary, defaults, default_model = ARDUPILOT_VEHICLES[vehicle]
    folder = sitl_directory(ARDUPILOT_DIR_VARIABLE, directory, needs=(binary, defaults))
    extra = Path(run_dir) / "swarmtrack.parm"
    extra.write_text("".join(f"{name} {value}\n" for name, value in {"SYSID_THISMAV": sysid, **(params or {})}.items()))
    argv = [str(folder / binary), "--model", model or default_model, "--speedup", f"{speedup:g}",
            "--defaults", f"{folder / defaults},{extra}", "--home", home.ardupilot_arg(), "-I", str(instance)]
    return argv, {**os.environ, "LD_PRELOAD": str(folder / SHIM)}


def start_ardupilot(vehicle: str, instance: int = 0, home: Home = DEFAULT_HOME, *, sysid: int | None = None,
                    speedup: float = 1.0, model: str | None = None, directory: str | os.PathLike | None = None,
                    run_dir: str | os.PathLike | None = None, params: dict[str, float] | None = None) -> SitlInstance:
    """Start ArduPilot SITL ``vehicle`` ("copter" or "plane") as instance ``instance`` (``-I``).

    ``sysid`` (default ``instance + 1``) is written as ``SYSID_THISMAV`` into an extra parameter
    file loaded after the vehicle's defaults, with ``params`` (name -> value, e.g.
    ``{"DISARM_DELAY": 0}``); ``speedup`` is ``--speedup`` (the autopilot's clock runs that many
    times wall time); ``model`` is ``--model`` (default ``+`` for the copter, ``plane``).
    Returns once SERIAL0 listens: the autopilot boots when the first client connects there.
    The caller must outlive it (it exits when its parent dies)."""
    if vehicle not in ARDUPILOT_VEHICLES:
        raise ValueError(f"unknown ArduPilot vehicle {vehicle!r}; expected one of {', '.join(ARDUPILOT_VEHICLES)}")
    binary, defaults, _ = ARDUPILOT_VEHICLES[vehicle]
    sysid = instance + 1 if sysid is None else sysid
    sitl_directory(ARDUPILOT_DIR_VARIABLE, directory, needs=(binary, defaults))  # (before looking at ports)
    _check_free("ardupilot", instance)
    where = _run_dir(run_dir, f"swarmtrack-{binary}-{instance}-")
    argv, env = ardupilot_command(vehicle, instance, home, where, sysid=sysid, speedup=speedup, model=model,
                                  directory=directory, params=params)
    log_path = where / "sitl.log"
    started = time.monotonic()
    process = _spawn(argv, where, env, log_path)
    base = ARDUPILOT_SERIAL0_BASE_PORT + ARDUPILOT_INSTANCE_PORT_STEP * instance
    _wait_until(lambda: base in listening_tcp_ports(), process, log_path, f"{binary} -I {instance}", LISTEN_TIMEOUT_S)
    return SitlInstance("ardupilot", vehicle, instance, sysid, home, *instance_connections("ardupilot", instance), None,
                        where, log_path, process, started)


def instance_connections(kind: str, instance: int) -> tuple[str, list[str]]:
    """Where instance ``instance`` of ``kind`` (``ardupilot`` or ``px4``) takes its agent, and its
    observers' links (the table at the top of this module): ``(agent, [observer, ...])``."""
    if kind == "ardupilot":
        base = ARDUPILOT_SERIAL0_BASE_PORT + ARDUPILOT_INSTANCE_PORT_STEP * instance
        return f"tcp:127.0.0.1:{base}", [f"tcp:127.0.0.1:{base + 2}", f"tcp:127.0.0.1:{base + 3}"]
    if kind == "px4":
        return f"udpin:127.0.0.1:{PX4_OFFBOARD_BASE_PORT + instance}", [f"udpout:127.0.0.1:{PX4_GCS_BASE_PORT + instance}"]
    raise ValueError(f"unknown autopilot kind {kind!r}; expected ardupilot or px4")


def px4_command(model: str, instance: int, home: Home, run_dir: Path,
                directory: str | os.PathLike | None = None) -> tuple[list[str], dict[str, str]]:
    """``(argv, environment)`` of PX4 SIH airframe ``sihsim_<model>`` instance ``instance``, to be
    run in ``run_dir`` (its command links and PX4_TMPDIR are made there)."""
    if model not in PX4_MODELS:
        raise ValueError(f"unknown PX4 SIH model {model!r}; expected one of {', '.join(PX4_MODELS)}")
    if not 0 <= instance <= 9:
        raise ValueError(f"instance must be 0-9 (PX4's port layout), got {instance}")
    folder = sitl_directory(PX4_DIR_VARIABLE, directory, needs=("bin/px4", "bin/etc"))
    where = Path(run_dir)
    (where / "tmp").mkdir(exist_ok=True)
    commands = _px4_command_links(folder / "bin", where / "bin")
    env = {**os.environ, "PX4_TMPDIR": str(where / "tmp"), "PX4_SIM_MODEL": f"sihsim_{model}",
           "LD_PRELOAD": str(folder / SHIM), "PATH": f"{commands}{os.pathsep}{os.environ.get('PATH', '')}",
           "PX4_HOME_LAT": f"{home.lat_deg:.9f}", "PX4_HOME_LON": f"{home.lon_deg:.9f}", "PX4_HOME_ALT": f"{home.alt_m:.3f}"}
    argv = [str(commands / "px4"), "-d", "-i", str(instance), "-w", str(where), str(folder / "bin" / "etc")]
    return argv, env


def start_px4(model: str, instance: int = 0, home: Home | None = None, *, directory: str | os.PathLike | None = None,
              run_dir: str | os.PathLike | None = None) -> SitlInstance:
    """Start PX4 SITL with its built-in simulator SIH, airframe ``sihsim_<model>`` (``quadx``,
    ``airplane``, ...), as instance ``instance`` (``-i``; its MAV_SYS_ID is ``instance + 1``).

    ``home`` sets PX4_HOME_LAT/LON/ALT (its heading is not used: SIH starts facing north); without
    it ``PX4_DEFAULT_HOME`` (SIH's own default, Zurich, 489.4 m), except that the airplane gets a sea-level altitude, as this
    PX4 version's fixed-wing altitude control needs (upstream issue #27344). What ``run-px4.sh``
    does, inline: PX4_TMPDIR in the run directory (lock file and daemon socket), the shim, its command
    links in ``RUN_DIR/bin`` first on PATH, ``px4 -d -i I -w RUN_DIR <dir>/bin/etc``. Returns once its
    MAVLink links are up."""
    if model not in PX4_MODELS:
        raise ValueError(f"unknown PX4 SIH model {model!r}; expected one of {', '.join(PX4_MODELS)}")
    sitl_directory(PX4_DIR_VARIABLE, directory, needs=("bin/px4", "bin/etc"))  # (before making a run directory)
    _check_free("px4", instance)
    where = _run_dir(run_dir, f"swarmtrack-px4-{model}-{instance}-")
    if home is None:
        home = Home(PX4_DEFAULT_HOME.lat_deg, PX4_DEFAULT_HOME.lon_deg, 0.0 if model == "airplane" else PX4_DEFAULT_HOME.alt_m)
    argv, env = px4_command(model, instance, home, where, directory=directory)
    log_path = where / "sitl.log"
    started = time.monotonic()
    process = _spawn(argv, where, env, log_path)
    offboard_local = PX4_OFFBOARD_BASE_PORT + 40 + instance  # the offboard link's own port (14580+I)
    _wait_until(lambda: offboard_local in _bound_udp_ports(), process, log_path, f"px4 -i {instance}", LISTEN_TIMEOUT_S)
    return SitlInstance("px4", model, instance, instance + 1, home, *instance_connections("px4", instance),
                        f"udpin:127.0.0.1:{PX4_SIH_TRUTH_BASE_PORT + instance}", where, log_path, process, started)


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.real_autopilots ardupilot VEHICLE|px4 MODEL --instance I --home LAT,LON,ALT,HDG
    --run-dir DIR [--sysid S]``: become that SITL instance (exec, in ``--run-dir``), so that a
    mission runner starts, watches and restarts it as any other child (its parent is the runner,
    which ArduPilot needs to stay alive)."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m sitl.real_autopilots", description=main.__doc__.split("\n\n")[0])
    parser.add_argument("autopilot", choices=("ardupilot", "px4"))
    parser.add_argument("vehicle", help="ArduPilot: copter | plane; PX4: a SIH model (quadx, airplane, ...)")
    parser.add_argument("--instance", type=int, required=True)
    parser.add_argument("--home", required=True, metavar="LAT,LON,ALT,HEADING")
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--sysid", type=int, default=None)
    args = parser.parse_args(argv)
    try:
        home = Home(*(float(v) for v in args.home.split(",")))
        args.run_dir = args.run_dir.resolve()  # (it runs there: every path it is given must be absolute)
        args.run_dir.mkdir(parents=True, exist_ok=True)
        _check_free(args.autopilot, args.instance)  # (else its agent may talk to someone else's instance)
        if args.autopilot == "ardupilot":
            command, env = ardupilot_command(args.vehicle, args.instance, home, args.run_dir,
                                             sysid=args.instance + 1 if args.sysid is None else args.sysid)
        else:
            command, env = px4_command(args.vehicle, args.instance, home, args.run_dir)
    except (ValueError, TypeError, OSError, SitlPortsInUse) as error:
        print(f"{parser.prog}: error: {error}", file=sys.stderr)
        return 2
    os.chdir(args.run_dir)
    os.execve(command[0], command, env)
    return 1  # (not reached)


if __name__ == "__main__":
    sys.exit(main())
