"""``swarmtrack mission run``: a whole multi-process SITL mission.

Processes (each its own child, its stderr in ``OUT/processes/NAME.log``), started listeners
first so that nothing is sent into the void:

    logger      gcs.logger_process   udpin  LOG        -> mission.tlog, mission.rrd, cost.json
    relay       sitl.relay_cli       udpin  RELAY      -> delivers to agents, taps to LOG
    agent k     vehicle_agent        udpin  AP_k (autopilot), udpin SENSOR_k (target); udpout RELAY
    vehicle k   sitl vehicle         udpout AP_k, udpout LOG, udpout 127.0.0.1:14550 (a GCS)
    target      sitl target          udpout SENSOR_1..N, udpout LOG

Signing (``comms.signing_key_file`` or ``--signing-key``, ``vehicle_agent.signing``): the key
file is checked before anything starts (a one-line error, exit 2) and each agent gets its path
(``--signing-key FILE``), never the key; the resolved ``mission.yaml`` holds the absolute path,
``summary.json`` the path and the key id.  The relay and the logger do not need the key: the
relay forwards signed frames byte for byte, the logger stores them as they are in the tlog.

Ports are free loopback ports picked at start (so missions can run side by side), below the
kernel's ephemeral range (so that no child's ``udpout`` link takes one before its listener binds
it: a port in use is an error, ``vehicle_agent.links``); vehicles
also send to 14550 so that a ground station (QGroundControl, MAVProxy) started there sees the
whole team.  Every process gets the same epoch and ``--speedup``.  The epoch comes through a file
(``--epoch @OUT/epoch``, ``vehicle_agent.clock.wait_for_epoch``): each child says when its code is
loaded, and once all have (start-up grows with the team: 2 N + 3 Python processes load numpy and
pymavlink on the same cores), the runner sets mission time 0 ``PREFLIGHT_WALL_S`` (plus
``PREFLIGHT_PER_VEHICLE_WALL_S`` per vehicle) ahead, for the pre-flight (connect, set rates, arm,
stream, switch mode), and never sooner than ``STARTUP_WALL_S`` after launch.

Before anything starts, the mission is checked for what only a multi-process run needs (vehicle
k is sysid k and the target 200: at most 199 vehicles; ``--out`` must be a folder it can make):
a problem is one line and exit status 2, and no child is started.  ``OUT/processes.json`` then
lists every child with its pid, command line, log and stats file (rewritten on every death and
restart), so that a user or a test can find, signal or restart any of them.

Children die with the runner: each asks Linux for SIGTERM when its parent dies
(``PR_SET_PDEATHSIG``), so a ``kill -9`` of the runner stops them all cleanly (the logger closes
its files); elsewhere each still stops by itself ``ORPHAN_SLACK_S`` after the mission's end.

The runner shows a progress bar in mission time, and stops everything (SIGTERM, then SIGKILL
after a grace period, by pid) at the end, on Ctrl-C, or when a child dies.  With ``keep_going``
(``--keep-going``) a dead child is recorded (mission time, exit status) and the others fly on;
with ``restart_after_s`` (``--restart-after-s S``) it is also started again S mission seconds
after its death, with its own command line (at most ``MAX_RESTARTS`` times; its log goes on in
the same file, its old stats file is kept as ``NAME.LIFE.json``; a SITL vehicle restarts where it
last reported itself, ``--start`` from its stats file, as an autopilot rebooting in the air
would).  The logger is never restarted (it would start its files again): its death always
stops the mission.  The exit status is 130 after Ctrl-C, 1 if the mission was stopped by a death
or a child was down at the end, else 0.

It then writes ``summary.json`` (J and its terms, message counts, achieved delay, each process's
exit, restarts and ``input``: what it received and dropped, from the ``--stats-file`` each child
writes, ``OUT/processes/NAME.json``, the relay's ``OUT/relay.json``; each death with its times;
each agent's peer drops and rejoins and autopilot link losses, and for a dead agent when the
others dropped it and took it back: the gap) and the resolved mission, and prints a summary.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from gcs.progress import Progress
from vehicle_agent.cli import signing_key_of
from vehicle_agent.clock import ready_marker, release_epoch
from vehicle_agent.mission import Mission, MissionError
from sitl.real_autopilots import instance_connections
from sitl.radio import frames_airtime_s
from sitl.vehicle_process import SITL_ALTITUDE_STEP_M, SITL_BASE_ALTITUDE_M
from vehicle_agent.process import die_with_parent, write_stats_file
from vehicle_agent.profiles import get_profile
from vehicle_agent.safe_stop import DEFAULT_STOP_ACTION, DEFAULT_STOP_TIMEOUT_WALL_S
from vehicle_agent.conventions import GCS_PORT, EXIT_CHILD_DOWN, EXIT_INTERRUPTED, EXIT_J_INCOMPLETE, TARGET_SYSID

STARTUP_WALL_S = 4.0   # mission time 0 at least this long after launch ...
PREFLIGHT_WALL_S = 2.5  # ... and this long after every child is loaded (a lost first HEARTBEAT, 1 s of setpoints, acks)
PREFLIGHT_PER_VEHICLE_WALL_S = 0.05  # plus this per vehicle: 2 N + 3 processes then open their links at once
READY_TIMEOUT_S = 90.0  # children not loaded by then: the mission starts without waiting for them
STOP_GRACE_S = 5.0
#: After the agents' team stop, the world runs on this long (wall s) before it is stopped.
STOP_SETTLE_S = 1.5
LOGGER_STOP_GRACE_S = 65.0  # the logger first logs what is queued for it (up to 60 s: gcs.logger_process)
ORPHAN_SLACK_S = 30.0
#: SCHED_FIFO priorities (each falls back to normal scheduling, with a warning, where not allowed).
RELAY_RT_PRIORITY = 10
#: How our SITL vehicles run: one ``sitl vehicle`` process each, or all in one ``sitl fleet``.
SITL_LAYOUTS = ("processes", "fleet")
PROCESS_RT_PRIORITY = 5  # SITL vehicles
#: Agents and the target emulator preempt the vehicles: a control tick (or a target sample) then
#: waits for no vehicle's loop, and a vehicle's lateness costs nothing (it takes each setpoint at
#: its kernel receive stamp, and stamps its telemetry with the state's time).
TICK_RT_PRIORITY = 6
#: Exit statuses of ``mission run`` besides 0 (and 2, a mission it cannot run).
#: How often the runner looks at its children (wall seconds).
POLL_S = 0.1
#: How often the progress line reads the agents' phases (wall s).
STATUS_POLL_S = 1.0
#: A child is restarted at most this many times.
MAX_RESTARTS = 3
#: ``--autopilot``: what flies each vehicle.  ``kinematic`` is our SITL (``swarmtrack sitl
#: vehicle``); the others are real autopilot SITL instances (``sitl.real_autopilots``), each with
#: the agent profile of the same name: ``(autopilot, vehicle or SIH model, agent profile)``.
AUTOPILOTS: dict[str, tuple[str, str, str] | None] = {
    "kinematic": None,
    "ardupilot-copter": ("ardupilot", "copter", "ardupilot-copter"),
    "ardupilot-plane": ("ardupilot", "plane", "ardupilot-plane"),
    "px4-copter": ("px4", "quadx", "px4-copter"),
    "px4-plane": ("px4", "airplane", "px4-plane"),
}
#: Mission time 0 this long (wall s) after launch with real autopilots: their own start-up (EKF and
#: GPS, arming, take-off) measured here, with margin for 2 cores shared by N instances (ArduCopter
#: flew 52 s after launch, its EKF using GPS at ~43 s; ArduPlane's take-off ends at ~40 s; PX4 SIH
#: flew in 12 s).  Agents that fly sooner wait where they are until t = 0 (the summary says when
#: each one flew, and where every vehicle really was at t = 0).
REAL_PREFLIGHT_WALL_S = {"ardupilot-copter": 95.0, "ardupilot-plane": 95.0, "px4-copter": 40.0, "px4-plane": 50.0}
#: Flight altitude of vehicle k above home: apart, so that the team never collides (the paper's
#: vehicles fly at different altitudes; collision avoidance is not part of the laws).
REAL_BASE_ALTITUDE_M = {"ardupilot-copter": 10.0, "px4-copter": 10.0, "ardupilot-plane": 60.0, "px4-plane": 60.0}
REAL_ALTITUDE_STEP_M = {"ardupilot-copter": 3.0, "px4-copter": 3.0, "ardupilot-plane": 15.0, "px4-plane": 15.0}
#: The first-order steering lag tau (eq. (31)) fitted to each airframe's turn-rate step response
#: (``bench/autopilot_turn_response.py``), for the simulation of a real-autopilot mission as
#: flown; an airframe not measured yet keeps the mission file's tau (the summary says which).
#: The course rate's fit with no dead time (eq. (31) as written: the direction of motion is what
#: the laws' heading is), 2026-12-18, ``docs/performance.md``: ArduCopter 0.81 +- 0.16 s, ArduPlane
#: 0.28 +- 0.09 s (not first-order: it overshoots and rings), PX4 quad 1.45 +- 0.25 s (its course
#: wanders about its yaw), PX4 plane 0.39 +- 0.04 s.
FITTED_TAU_S: dict[str, float] = {"ardupilot-copter": 0.81, "ardupilot-plane": 0.28, "px4-copter": 1.45,
                                  "px4-plane": 0.39}
#: Instances of one autopilot on one machine: ArduPilot's ports step by 10 from 5760, PX4's by 1 (0-9).
MAX_REAL_VEHICLES = {"ardupilot": 20, "px4": 10}
AGENT_COUNTERS = ("phase", "flying_since_s", "pilot_takeovers", "peers_dropped", "peers_rejoined", "peer_events", "autopilot_link_losses",
                  "autopilot_link_recoveries", "setpoints_withheld", "own_sysid_heard", "fence_turns",
                  "alone_s", "target_lost")


def altitude_stack_m(mission: Mission, autopilot: str = "kinematic") -> tuple[float, float]:
    """``(base_m, step_m)``: vehicle k (1-based) flies at ``base_m + step_m (k - 1)`` above home,
    apart so that the team never collides (the paper's vehicles fly at different altitudes;
    collision avoidance is not part of the laws).  Real autopilots: ``REAL_BASE_ALTITUDE_M`` and
    ``REAL_ALTITUDE_STEP_M``; a stack that does not fit between ``safety.floor_m`` and
    ``safety.ceiling_m`` is a one-line :class:`MissionError` that says what would fit.  Our
    kinematic SITL flies no altitude (the laws are planar; its altitude is the label the
    recording and ground stations show): its ``SITL_BASE_ALTITUDE_M + SITL_ALTITUDE_STEP_M k``
    is squeezed to fit instead."""
    n, safety = mission.vehicle_count, mission.safety
    floor_m, ceiling_m = safety.floor_m, safety.ceiling_m
    if AUTOPILOTS.get(autopilot) is None:
        base_m = max(floor_m, min(SITL_BASE_ALTITUDE_M, ceiling_m - SITL_ALTITUDE_STEP_M * n))
        step_m = min(SITL_ALTITUDE_STEP_M, (ceiling_m - base_m) / n)
        return base_m + step_m, step_m
    base_m, step_m = REAL_BASE_ALTITUDE_M[autopilot], REAL_ALTITUDE_STEP_M[autopilot]
    top_m = base_m + step_m * (n - 1)
    if base_m < floor_m:
        raise MissionError(mission.source, "safety.floor_m", f"{autopilot} vehicles fly from {base_m:g} m, below the "
                           f"floor of {floor_m:g} m")
    if top_m > ceiling_m:
        fit = int((ceiling_m - base_m) // step_m) + 1
        raise MissionError(mission.source, "safety.ceiling_m", f"{n} {autopilot} vehicles {step_m:g} m apart from "
                           f"{base_m:g} m reach {top_m:g} m, above the ceiling of {ceiling_m:g} m: at most {fit} fit")
    return base_m, step_m


def check_runnable(mission: Mission, out_dir: Path, autopilot: str = "kinematic", speedup: float = 1.0) -> None:
    """What a multi-process run needs beyond a valid mission file, checked before any child
    starts; then ``out_dir`` is created.  Raises a one-line :class:`MissionError`."""
    n = mission.vehicle_count
    if autopilot not in AUTOPILOTS:
        raise MissionError("--autopilot", "", f"unknown autopilot {autopilot!r}; expected one of {', '.join(AUTOPILOTS)}")
    altitude_stack_m(mission, autopilot)  # (the mission file's own limits first)
    real = AUTOPILOTS[autopilot]
    if real is not None:
        from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE, SitlNotFound, sitl_directory

        if speedup != 1.0:
            raise MissionError("--speedup", "", f"real autopilots fly in real time: --speedup 1 with --autopilot {autopilot}")
        if n > MAX_REAL_VEHICLES[real[0]]:
            raise MissionError(mission.source, "vehicles.initial", f"{n} vehicles, but at most "
                               f"{MAX_REAL_VEHICLES[real[0]]} {real[0]} SITL instances fit their port layout")
        try:
            if real[0] == "ardupilot":
                sitl_directory(ARDUPILOT_DIR_VARIABLE, needs=("ardu" + real[1],))
            else:
                sitl_directory(PX4_DIR_VARIABLE, needs=("bin/px4",))
        except SitlNotFound as error:
            raise MissionError("--autopilot", "", str(error)) from None
    if n >= TARGET_SYSID:
        raise MissionError(mission.source, "vehicles.initial",
                           f"{n} vehicles, but vehicle k flies as sysid k and the target as {TARGET_SYSID}: "
                           f"at most {TARGET_SYSID - 1} vehicles in a multi-process mission")
    if out_dir.exists() and not out_dir.is_dir():
        raise MissionError("--out", "", f"{out_dir} exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise MissionError("--out", "", f"cannot create {out_dir} ({error.strerror or error})") from None


#: Planned ports are drawn from below the kernel's ephemeral range, from here up.
PLANNED_PORT_MIN = 20000
EPHEMERAL_RANGE_FILE = "/proc/sys/net/ipv4/ip_local_port_range"


def ephemeral_port_min() -> int | None:
    """The lowest port the kernel hands out for ``bind(port 0)`` (Linux), or None."""
    try:
        with open(EPHEMERAL_RANGE_FILE, encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def free_udp_ports(count: int, rng: random.Random | None = None) -> list[int]:
    """``count`` distinct free UDP ports on 127.0.0.1 (held open together, then released).

    They are picked below the kernel's ephemeral range (Linux), drawn at random from
    ``PLANNED_PORT_MIN`` up (sparse, so that two missions planned at once seldom pick the same),
    then, if draws keep hitting ports in use, taken in order: every ``udpout`` link of the mission
    binds an ephemeral port as its children start, and one that took a port planned for a
    listener not yet started would make that listener fail (Address already in use).  Only
    where there is no such range, or it is too small for ``count``, does the kernel pick them.
    (This used to hand the choice to the kernel from 128 ports on, inside the ephemeral range, and
    a team of 100 did not start: an agent's planned port was taken by another's udpout link.)"""
    rng = rng or random.Random()
    top = ephemeral_port_min()
    sockets: list[socket.socket] = []

    def take(port: int) -> bool:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:  # in use (or already ours)
            s.close()
            return False
        sockets.append(s)
        return True

    try:
        if top is None or top - PLANNED_PORT_MIN < 2 * count:
            while len(sockets) < count:
                take(0)
        else:
            draws = 0
            while len(sockets) < count and draws < 20 * count:
                draws += 1
                take(rng.randrange(PLANNED_PORT_MIN, top))
            port = rng.randrange(PLANNED_PORT_MIN, top)
            for _ in range(top - PLANNED_PORT_MIN):  # (the rest in order, wrapping round)
                if len(sockets) >= count:
                    break
                take(port)
                port = PLANNED_PORT_MIN if port + 1 >= top else port + 1
            if len(sockets) < count:
                raise OSError(f"fewer than {count} free UDP ports below {top} on 127.0.0.1")
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


@dataclass
class Child:
    """One process of the mission; ``argv`` is its first command line, ``process`` its current
    life (``restarts`` lives after the first)."""

    name: str
    argv: list[str]
    process: subprocess.Popen | None = None
    log_path: Path | None = None
    exit_code: int | None = None
    died: bool = False  # dead now (and not restarted yet)
    restarts: int = 0
    current_argv: list[str] = field(default_factory=list)
    #: Says when it is loaded and waits for the epoch (``--epoch @FILE``); a real autopilot does not.
    epoch_aware: bool = True


@dataclass
class Death:
    """A child that died during the mission, and its restart (mission seconds)."""

    process: str
    pid: int
    exit_code: int | None
    died_mission_s: float
    log: str
    restart_due_mission_s: float | None = None
    restarted_mission_s: float | None = None
    new_pid: int | None = None
    stats: str | None = None  # the dead life's --stats-file, kept as NAME.LIFE.json

    def to_dict(self) -> dict:
        return {"process": self.process, "pid": self.pid, "exit_code": self.exit_code,
                "died_mission_s": round(self.died_mission_s, 3), "log": self.log,
                "restarted_mission_s": None if self.restarted_mission_s is None else round(self.restarted_mission_s, 3),
                "new_pid": self.new_pid, "stats": self.stats}


@dataclass
class MissionPlan:
    """Every process of one mission, with its command line."""

    mission_path: Path
    out_dir: Path
    speedup: float
    epoch_unix_s: float  # provisional (launch + the minimum lead) until MissionRun.release_epoch
    children: list[Child] = field(default_factory=list)
    ports: dict[str, int] = field(default_factory=dict)
    signing: dict | None = None  # {"key_file", "key_id"}: never the key
    epoch_file: Path | None = None  # where the children wait for their epoch
    startup: dict = field(default_factory=dict)  # launch, all loaded and the lead, wall s
    autopilot: str = "kinematic"  # what flies the vehicles (AUTOPILOTS)
    sitl: str = "processes"  # our SITL vehicles: one process each, or one ``sitl fleet`` (SITL_LAYOUTS)
    stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_WALL_S  # each agent's wait for its vehicle's safe mode, wall s

    def mission_time_s(self) -> float:
        """The mission clock now (as every child reads it)."""
        return (time.time() - self.epoch_unix_s) * self.speedup


def with_signing_key(mission: Mission, key_file: str | None) -> Mission:
    """``mission`` with ``--signing-key`` (if given) as its ``comms.signing_key_file`` (made
    absolute), after checking the key file that will be used (a one-line
    ``SigningKeyError`` if it cannot be)."""
    if key_file is not None:
        mission = replace(mission, comms=replace(mission.comms, signing_key_file=os.path.abspath(key_file)))
    signing_key_of(None, mission)
    return mission


def signing_summary(mission: Mission) -> dict | None:
    """The key file and its id (never the key), or None for an unsigned mission."""
    key = signing_key_of(None, mission)
    return None if key is None else {"key_file": key.path, "key_id": key.key_id}

    def mission_time_s(self) -> float:
        """The mission clock now (as every child reads it)."""
        return (time.time() - self.epoch_unix_s) * self.speedup


def real_homes(mission: Mission, alt_m: float = 0.0):
    """Each vehicle's SITL home: its initial position about the mission's home, its initial
    heading as the heading the autopilot starts with (degrees clockwise from north), at ``alt_m``
    above sea level (PX4's SIH starts facing north whatever it is given)."""
    import math as _math

    from sitl.real_autopilots import Home
    from vehicle_agent import frames

    positions, headings = mission.initial_states()
    homes = []
    for position, heading in zip(np.atleast_1d(positions), np.atleast_1d(headings)):
        lat, lon = frames.local_to_global(complex(position), mission.home.lat_deg, mission.home.lon_deg)
        yaw_deg = _math.degrees(float(frames.heading_to_yaw(float(heading)))) % 360.0
        homes.append(Home(float(lat), float(lon), alt_m, yaw_deg))
    return homes


def plan_mission(mission: Mission, mission_path: Path, out_dir: Path, speedup: float,
                 startup_wall_s: float = STARTUP_WALL_S, python: str = sys.executable,
                 autopilot: str = "kinematic", sitl: str = "processes", on_stop: str = DEFAULT_STOP_ACTION,
                 stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_WALL_S) -> MissionPlan:
    n = mission.vehicle_count
    real = AUTOPILOTS[autopilot]
    base_m, step_m = altitude_stack_m(mission, autopilot)
    ports = free_udp_ports(2 + 2 * n)
    log_port, relay_port = ports[0], ports[1]
    autopilot_ports, sensor_ports = ports[2:2 + n], ports[2 + n:]
    epoch_file = out_dir / "epoch"
    # Every child also stops by itself shortly after the end, should the runner itself be killed.
    clock = ["--epoch", f"@{epoch_file}", "--speedup", repr(speedup), "--duration-s", repr(mission.duration_s + ORPHAN_SLACK_S)]
    m = str(mission_path)
    plan = MissionPlan(mission_path, out_dir, speedup, time.time() + startup_wall_s,
                       ports={"logger": log_port, "relay": relay_port}, signing=signing_summary(mission),
                       epoch_file=epoch_file, autopilot=autopilot, sitl=sitl, stop_timeout_s=stop_timeout_s)
    add = plan.children.append
    add(Child("logger", [python, "-m", "gcs.logger_process", "--listen", f"udpin:127.0.0.1:{log_port}",
                         "--mission", m, "--out", str(out_dir), *clock, "-v",
                         *([] if real is None else ["--vehicle-clocks", "arrival"])]))
    add(Child("relay", [python, "-m", "sitl.relay_cli", "--listen", f"udpin:127.0.0.1:{relay_port}", "--mission", m,
                        "--tap", f"udpout:127.0.0.1:{log_port}", "--stats-file", str(stats_path(out_dir, "relay")),
                        # SCHED_FIFO keeps delivery within 1 ms on a loaded machine (falls back if not allowed).
                        "--rt-priority", str(RELAY_RT_PRIORITY), *clock, "-v"]))
    def stats_file(name: str) -> list[str]:
        # and SCHED_FIFO below the relay's for the light, timing-critical processes (not the logger):
        # on a loaded machine their wake-ups are otherwise late by milliseconds, which moves J.
        priority = PROCESS_RT_PRIORITY if name.startswith("vehicle") else TICK_RT_PRIORITY
        return ["--stats-file", str(stats_path(out_dir, name)), "--rt-priority", str(priority)]

    key_file = mission.comms.signing_key_file
    signing = ["--signing-key", key_file] if key_file is not None else []  # the path, never the key
    agent_links = [f"udpin:127.0.0.1:{p}" for p in autopilot_ports]
    agent_flags: list[list[str]] = [[] for _ in range(n)]
    if real is not None:
        kind, vehicle, profile = real
        homes = real_homes(mission)
        for k in range(1, n + 1):
            instance = k - 1
            run_dir = out_dir.resolve() / "processes" / f"vehicle{k}"
            home = homes[k - 1]
            add(Child(f"vehicle{k}", [python, "-m", "sitl.real_autopilots", kind, vehicle, "--instance", str(instance),
                                      "--sysid", str(k), "--run-dir", str(run_dir),
                                      "--home", f"{home.lat_deg!r},{home.lon_deg!r},{home.alt_m!r},{home.heading_deg!r}"],
                      epoch_aware=False))
            agent_links[k - 1], (observer, *_) = instance_connections(kind, instance)
            add(Child(f"tap{k}", [python, "-m", "gcs.autopilot_tap", "--from", observer, "--to",
                                  f"udpout:127.0.0.1:{log_port}", *clock, "--stats-file", str(stats_path(out_dir, f"tap{k}")),
                                  "-v"]))
            altitude_m = base_m + step_m * (k - 1)
            agent_flags[k - 1] = ["--profile", profile, "--alt-m", f"{altitude_m:g}"]
    for k in range(1, n + 1):
        add(Child(f"agent{k}", [python, "-m", "vehicle_agent", "--sysid", str(k), "--mission", m, *signing,
                                "--autopilot", agent_links[k - 1], *agent_flags[k - 1],
                                "--swarm", f"udpout:127.0.0.1:{relay_port}",
                                "--target", f"udpin:127.0.0.1:{sensor_ports[k - 1]}",
                                "--log", f"udpout:127.0.0.1:{log_port}", "--on-stop", on_stop,
                                "--stop-timeout-s", repr(stop_timeout_s), *clock, *stats_file(f"agent{k}"), "-v"]))
    if real is None and sitl == "fleet":
        add(Child("fleet", [python, "-m", "sitl", "fleet", "--mission", m,
                            "--agent-ports", ",".join(str(p) for p in autopilot_ports),
                            "--out", f"udpout:127.0.0.1:{log_port}", "--out", f"udpout:127.0.0.1:{GCS_PORT}",
                            "--alt-m", repr(base_m - step_m), "--alt-step-m", repr(step_m),
                            "--stats-dir", str(out_dir / "processes"),
                            "--rt-priority", str(PROCESS_RT_PRIORITY), *clock, "-v"]))
    for k in range(1, n + 1 if real is None and sitl == "processes" else 1):
        add(Child(f"vehicle{k}", [python, "-m", "sitl", "vehicle", "--mission", m, "--vehicle", str(k),
                                  "--out", f"udpout:127.0.0.1:{autopilot_ports[k - 1]}",
                                  "--out", f"udpout:127.0.0.1:{log_port}", "--out", f"udpout:127.0.0.1:{GCS_PORT}",
                                  "--alt-m", repr(base_m + step_m * (k - 1)), *clock, *stats_file(f"vehicle{k}"), "-v"]))
    add(Child("target", [python, "-m", "sitl", "target", "--mission", m, "--sysid", str(TARGET_SYSID),
                         *[a for p in sensor_ports for a in ("--out", f"udpout:127.0.0.1:{p}")],
                         "--out", f"udpout:127.0.0.1:{log_port}", *clock, *stats_file("target"), "-v"]))
    for k, link in enumerate(agent_links, 1):
        plan.ports[f"autopilot{k}"] = int(link.rsplit(":", 1)[1])
    for k, p in enumerate(sensor_ports, 1):
        plan.ports[f"sensor{k}"] = p
    return plan


class MissionRun:
    """Starts, watches, restarts and stops the children of a plan.

    ``keep_going``: a dead child does not stop the mission (the logger's always does).
    ``restart_after_s``: restart a dead child this many mission seconds after its death.
    """

    def __init__(self, plan: MissionPlan, keep_going: bool = False, restart_after_s: float | None = None) -> None:
        self.plan = plan
        self.keep_going = keep_going or restart_after_s is not None
        self.restart_after_s = restart_after_s
        self.deaths: list[Death] = []
        self.fatal: Death | None = None
        (plan.out_dir / "processes").mkdir(parents=True, exist_ok=True)
        self._env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self._preexec = die_with_parent(signal.SIGTERM, os.getpid())
        self.epoch_released = False

    def start(self) -> None:
        for stale in self.plan.out_dir.glob(f"{self.plan.epoch_file.name}*"):
            stale.unlink()  # an earlier run's epoch and ready markers in the same folder
        for child in self.plan.children:
            child.log_path = self.plan.out_dir / "processes" / f"{child.name}.log"
            self._spawn(child, child.argv, "w")
        self.write_processes()

    def _spawn(self, child: Child, argv: list[str], log_mode: str, header: str = "") -> None:
        with open(child.log_path, log_mode, encoding="utf-8") as log_file:
            log_file.write(header)
            log_file.flush()
            child.process = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                             stdin=subprocess.DEVNULL, env=self._env, start_new_session=True,
                                             preexec_fn=self._preexec)
        child.current_argv = list(argv)
        child.exit_code, child.died = None, False

    def write_processes(self) -> None:
        """``OUT/processes.json``: every child's pid, command line, log and stats file, and the
        mission's epoch (None until :meth:`release_epoch` has set it)."""
        plan = self.plan
        write_stats_file(str(plan.out_dir / "processes.json"), {
            "runner_pid": os.getpid(), "epoch_unix_s": plan.epoch_unix_s if self.epoch_released else None,
            "speedup": plan.speedup,
            "children": {c.name: {"pid": c.process.pid if c.process else None, "running": not c.died,
                                  "exit_code": c.exit_code, "restarts": c.restarts, "argv": c.current_argv,
                                  "log": str(c.log_path), "stats": str(stats_path(plan.out_dir, c.name))}
                         for c in plan.children}})

    def release_epoch(self, min_lead_s: float, poll_s: float = 0.02) -> None:
        """Wait until every live child is loaded (its ready marker), then write the epoch: the
        pre-flight lead from now, and at least ``min_lead_s`` after launch (after
        ``READY_TIMEOUT_S`` without them all, at once).  A child that dies meanwhile is not waited
        for, and without ``keep_going`` ends the wait; :meth:`watch` then records it."""
        plan = self.plan
        launched = plan.epoch_unix_s - min_lead_s
        processes = {child.process.pid: child.process for child in plan.children
                     if child.process is not None and child.epoch_aware}
        pending = set(processes)
        while pending and time.time() < launched + READY_TIMEOUT_S:
            exited = {pid for pid in pending if processes[pid].poll() is not None}
            if exited and not self.keep_going:
                break
            pending = {pid for pid in pending - exited if not ready_marker(plan.epoch_file, pid).exists()}
            if pending:
                time.sleep(poll_s)
        ready = time.time()
        vehicles = sum(child.name.startswith("agent") for child in plan.children)  # one agent per vehicle
        plan.epoch_unix_s = max(launched + min_lead_s, ready + PREFLIGHT_WALL_S + PREFLIGHT_PER_VEHICLE_WALL_S * vehicles)
        release_epoch(plan.epoch_file, plan.epoch_unix_s)
        self.epoch_released = True
        for child in plan.children:
            if child.process is not None:
                ready_marker(plan.epoch_file, child.process.pid).unlink(missing_ok=True)
        plan.startup = {"launch_unix_s": launched, "all_loaded_s": round(ready - launched, 3),
                        "not_loaded": len(pending), "lead_s": round(plan.epoch_unix_s - launched, 3)}

    def dead_children(self) -> list[Child]:
        dead = []
        for child in self.plan.children:
            if child.process is not None and child.exit_code is None and child.process.poll() is not None:
                child.exit_code = child.process.returncode
                child.died = True
                dead.append(child)
        return dead

    def watch(self, now_s: float) -> bool:
        """Record the children that died, restart those due; True if the mission must stop."""
        changed = False
        for child in self.dead_children():
            changed = True
            death = Death(child.name, child.process.pid, child.exit_code, now_s, str(child.log_path))
            self.deaths.append(death)
            if not self.keep_going or child.name == "logger":
                self.fatal = death
            elif self.restart_after_s is not None and child.restarts < MAX_RESTARTS:
                death.restart_due_mission_s = now_s + self.restart_after_s
        for death in self.deaths:
            if death.restart_due_mission_s is not None and death.restarted_mission_s is None \
                    and now_s >= death.restart_due_mission_s and self.fatal is None:
                self.restart(death, now_s)
                changed = True
        if changed:
            self.write_processes()
        return self.fatal is not None

    def restart(self, death: Death, now_s: float) -> None:
        """Start a dead child again with its command line (a vehicle from where it last was)."""
        child = next(c for c in self.plan.children if c.name == death.process)
        stats = stats_path(self.plan.out_dir, child.name)
        if stats.exists():
            kept = stats.with_name(f"{stats.stem}.{child.restarts + 1}.json")
            os.replace(stats, kept)
            death.stats = str(kept)
        argv = list(child.argv)
        if child.name.startswith("vehicle") and child.epoch_aware:  # (a real autopilot reboots at its home)
            last = _read_json(Path(death.stats)) if death.stats else {}
            if "position_m" in last and "heading_rad" in last:
                x, y = last["position_m"]
                argv.append(f"--start={x!r},{y!r},{last['heading_rad']!r}")
        child.restarts += 1
        self._spawn(child, argv, "a", f"--- swarmtrack mission run: restarted at mission time {now_s:.3f} s "
                                      f"(restart {child.restarts}) ---\n")
        death.restarted_mission_s, death.new_pid = now_s, child.process.pid

    def down(self) -> list[str]:
        """Children dead now (not restarted)."""
        return [c.name for c in self.plan.children if c.died]

    def stop(self) -> None:
        """The team stop, then the processes: SIGTERM the agents first, each of which puts its
        vehicle in its ``--on-stop`` mode and waits (``stop_timeout_s``) for the autopilot's
        HEARTBEAT to confirm it (``vehicle_agent.safe_stop``), while the world and the logger go on
        (the vehicles fly, the logger records the confirming HEARTBEATs); then the world (SITL
        vehicles, taps, target, relay); the logger last.  A group's stragglers get SIGKILL after
        its grace period."""
        children = self.plan.children
        agents = [c for c in children if c.name.startswith("agent")]
        world = [c for c in children if c.name.startswith(("vehicle", "fleet", "target", "relay", "tap"))]
        logger = [c for c in children if c.name == "logger"]
        for group, grace_s in ((agents, self.plan.stop_timeout_s + STOP_GRACE_S), (world, STOP_GRACE_S),
                               (logger, LOGGER_STOP_GRACE_S)):
            if group is world and agents:
                # A HEARTBEAT more (1 Hz) from every vehicle after its agent's stop, to the logger:
                # the tlog then shows each vehicle's mode after the stop, not only the agent's report.
                time.sleep(STOP_SETTLE_S)
            for child in group:
                if child.process is not None and child.process.poll() is None:
                    try:
                        os.kill(child.process.pid, signal.SIGTERM)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + grace_s
            for child in group:
                if child.process is None:
                    continue
                try:
                    child.process.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    os.kill(child.process.pid, signal.SIGKILL)
                    child.process.wait()
                if child.exit_code is None:
                    child.exit_code = child.process.returncode
        self.write_processes()


def _running(pid: int | None, argv_part: str) -> bool:
    """Whether ``pid`` is alive and still the process we started (its command line holds
    ``argv_part``: a pid can be reused)."""
    if not pid:
        return False
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return any(argv_part.encode() in arg for arg in argv)


def _wait_gone(pids: list[tuple[int, str]], deadline: float) -> list[int]:
    """Wait until none of ``(pid, argv part)`` runs, or the deadline (monotonic s); the pids left."""
    left = [(pid, part) for pid, part in pids if _running(pid, part)]
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = [(pid, part) for pid, part in left if _running(pid, part)]
    return [pid for pid, _ in left]


def stop_run(out_dir: Path, timeout_s: float = 90.0) -> dict:
    """``swarmtrack mission stop RUN_DIR``: stop a mission started elsewhere, its team first.

    SIGTERM to the runner of ``OUT/processes.json``, which stops as on Ctrl-C (:meth:`MissionRun.stop`:
    every agent puts its vehicle in its ``--on-stop`` mode and waits for its HEARTBEAT first) and
    writes ``summary.json``, which is returned.  With the runner gone, the agents still running are
    sent SIGTERM first (each does its own vehicle's stop), then the rest; the returned mapping then
    has only ``team_stop``, from the agents' stats files.  A folder without ``processes.json`` is a
    :class:`MissionError`."""
    listing = _read_json(out_dir / "processes.json")
    if not listing:
        raise MissionError(str(out_dir), "", "no processes.json here: not the folder of a `mission run`")
    deadline = time.monotonic() + timeout_s
    runner = listing.get("runner_pid")
    if _running(runner, "mission"):
        os.kill(runner, signal.SIGTERM)
        if _wait_gone([(runner, "mission")], deadline):
            raise MissionError(str(out_dir), "", f"the runner (pid {runner}) is still running after {timeout_s:g} s")
        return _read_json(out_dir / "summary.json")
    children = listing.get("children", {})
    parts = {"agent": "vehicle_agent", "logger": "gcs.logger_process", "relay": "sitl.relay_cli", "tap": "gcs.autopilot_tap",
             "vehicle": "sitl", "fleet": "sitl", "target": "sitl"}
    groups = [[name for name in children if name.startswith("agent")],
              [name for name in children if not name.startswith("agent") and name != "logger"], ["logger"]]
    for names in groups:
        pids = [(children[name]["pid"], next(v for k, v in parts.items() if name.startswith(k)))
                for name in names if name in children]
        for pid, part in pids:
            if _running(pid, part):
                os.kill(pid, signal.SIGTERM)
        _wait_gone(pids, deadline)
    return {"team_stop": team_stop({name: _read_json(Path(entry["stats"])).get("stop")
                                    for name, entry in children.items() if name.startswith("agent")})}


def stats_path(out_dir: Path, name: str) -> Path:
    """Where child ``name`` keeps its ``--stats-file`` (the relay: ``relay.json``)."""
    return out_dir / "relay.json" if name == "relay" else out_dir / "processes" / f"{name}.json"


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def run_mission(mission: Mission, mission_path: Path, out_dir: Path, speedup: float = 1.0,
                progress: bool = True, startup_wall_s: float | None = None, keep_going: bool = False,
                restart_after_s: float | None = None, autopilot: str = "kinematic",
                sitl: str = "processes", on_stop: str = DEFAULT_STOP_ACTION,
                stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_WALL_S) -> tuple[dict, int]:
    """Fly the mission; returns ``(summary, exit_status)``.  ``keep_going`` and
    ``restart_after_s``: see :class:`MissionRun`.  ``sitl``: ``processes`` (one ``sitl vehicle``
    per vehicle) or ``fleet`` (one ``sitl fleet`` for all).  ``on_stop``, ``stop_timeout_s``:
    the team stop (:meth:`MissionRun.stop`, ``vehicle_agent.safe_stop``).  A mission it cannot run
    raises :class:`MissionError` before any child starts."""
    if autopilot in AUTOPILOTS:
        profile = get_profile("kinematic" if AUTOPILOTS[autopilot] is None else AUTOPILOTS[autopilot][2])
        if on_stop != "none" and on_stop not in profile.stop_modes:
            raise MissionError("--on-stop", "", f"{profile.name} has no {on_stop} mode; choose one of "
                               f"{', '.join([*profile.stop_modes, 'none'])}")
    check_runnable(mission, out_dir, autopilot, speedup)
    if sitl not in SITL_LAYOUTS:
        raise MissionError("--sitl", "", f"expected one of {', '.join(SITL_LAYOUTS)}, got {sitl!r}")
    if sitl == "fleet" and autopilot != "kinematic":
        raise MissionError("--sitl", "", f"a fleet flies our kinematic SITL; --autopilot {autopilot} starts its own")
    if sitl == "fleet" and restart_after_s is not None:
        raise MissionError("--restart-after-s", "", "restarts one vehicle's process: not with --sitl fleet")
    if startup_wall_s is None:
        startup_wall_s = REAL_PREFLIGHT_WALL_S.get(autopilot, STARTUP_WALL_S)
    resolved = out_dir / "mission.yaml"
    resolved.write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False), encoding="utf-8")
    plan = plan_mission(mission, resolved, out_dir, speedup, startup_wall_s, autopilot=autopilot, sitl=sitl,
                        on_stop=on_stop, stop_timeout_s=stop_timeout_s)
    run = MissionRun(plan, keep_going=keep_going, restart_after_s=restart_after_s)
    interrupted = False
    previous_handler = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    bar = None
    started = time.time()
    try:
        run.start()
        run.release_epoch(startup_wall_s)
        run.write_processes()  # with the epoch now set
        bar = Progress(mission.duration_s, f"mission {mission.name}", "s", quantity="mission time", decimals=1,
                       enabled=progress)
        next_status_s = -math.inf
        while True:
            now = plan.mission_time_s()
            bar.set(min(max(now, 0.0), mission.duration_s))
            if time.monotonic() >= next_status_s:  # (the agents' stats files: about once a second)
                bar.set_status(startup_status([_read_json(stats_path(out_dir, c.name)).get("phase")
                                               for c in plan.children if c.name.startswith("agent")]))
                next_status_s = time.monotonic() + STATUS_POLL_S
            if run.watch(now) or now >= mission.duration_s:
                break
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
        run.stop()
        signal.signal(signal.SIGTERM, previous_handler)
    summary = build_summary(mission, plan, out_dir, time.time() - started, interrupted, run)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    if interrupted:
        status = EXIT_INTERRUPTED
    elif run.fatal is not None or summary["down_at_end"]:
        status = EXIT_CHILD_DOWN
    else:
        status = EXIT_J_INCOMPLETE if not summary["J_complete"] else 0
    return summary, status


def startup_status(phases: list[str | None]) -> str:
    """Where the team's agents are, for the progress line: "start-up: 2 flying, 1 climbing" (most
    first; an agent that has written no stats yet is "starting"), or "" once every one flies."""
    counts: dict[str, int] = {}
    for phase in phases:
        counts[phase or "starting"] = counts.get(phase or "starting", 0) + 1
    if not counts or set(counts) == {"flying"}:
        return ""
    return "start-up: " + ", ".join(f"{n} {phase}" for phase, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def peer_gap(agents: dict[str, dict], sysid: int, after_s: float) -> dict:
    """When the other agents dropped peer ``sysid`` from their centroid after mission time
    ``after_s`` and when they took it back (first events; mission seconds, per observer)."""
    dropped, rejoined = {}, {}
    for name, counters in agents.items():
        for event in counters.get("peer_events") or ():
            if event["peer"] != sysid or event["mission_s"] < after_s:
                continue
            if event["event"] == "dropped" and name not in dropped:
                dropped[name] = event["mission_s"]
            elif event["event"] == "rejoined" and name in dropped and name not in rejoined:
                rejoined[name] = event["mission_s"]
    return {"dropped_by_peers_mission_s": dropped, "rejoined_peers_mission_s": rejoined}


def j_complete(cost: dict) -> bool:
    """Whether J is the mission's (the logger's ``cost.json``): the recording holds all of it
    (``gcs.cost_sampler.CostSummary``), and the logger recorded every message it logged to the tlog."""
    return bool(cost.get("complete")) and not cost.get("recording_errors")


def data_warnings(cost: dict) -> list[str]:
    """What is missing from the recording that J and the plots come from (the logger's
    ``cost.json``): cost samples not taken or taken across gaps, datagrams lost in the kernel, and
    messages the recording failed on."""
    if not cost:
        return ["the logger wrote no cost.json: no J"]
    warnings = list(cost.get("gaps") or [])
    if cost.get("samples") == 0:
        warnings.append("no cost sample: not every vehicle and the target were heard by the logger")
    drops = cost.get("kernel_drops") or 0
    if drops:
        warnings.append(f"the logger lost {drops} datagrams in the kernel (it fell behind): the recording has gaps")
    errors = cost.get("recording_errors") or 0
    if errors:
        warnings.append(f"the recording failed on {errors} messages (the logger's log says on what; they are in "
                        "the tlog, which `swarmtrack replay` reads): J and the plots may miss them")
    return warnings


#: The scatter of the start states a real-autopilot team flies from (the simulator's ensemble on
#: the mission as flown): three PX4 SIH quadcopters hovering over their take-off points started
#: 0.1-0.9 m and 0.02-0.04 rad from the file's in two runs, and the law's J on the copter team moved
#: from 3.9 to 10.3 between those two sets of starts.
START_SPREAD_POSITION_SIGMA_M = 0.5
START_SPREAD_HEADING_SIGMA_RAD = 0.05
START_SPREAD_SAMPLES = 64


def start_spread(flown: Mission, seed: int = 0, samples: int = START_SPREAD_SAMPLES,
                 position_sigma_m: float = START_SPREAD_POSITION_SIGMA_M,
                 heading_sigma_rad: float = START_SPREAD_HEADING_SIGMA_RAD) -> dict:
    """The simulator's J over ``samples`` missions like ``flown`` whose start states are moved by
    Gaussian noise (``position_sigma_m`` on each axis, ``heading_sigma_rad`` on the heading;
    seeded): how much J depends on where exactly a team starts.  Returns the 5th, 50th and 95th
    percentiles with the noise used."""
    from sitl.simulator import simulate
    from vehicle_agent.mission import with_overrides

    rng = np.random.default_rng(seed)
    positions, headings = flown.initial_states()
    missions = []
    for _ in range(samples):
        moved = positions + position_sigma_m * (rng.standard_normal(positions.shape)
                                                + 1j * rng.standard_normal(positions.shape))
        turned = headings + heading_sigma_rad * rng.standard_normal(headings.shape)
        missions.append(with_overrides(flown, {"vehicles.initial": [
            {"position_m": [float(p.real), float(p.imag)], "heading_rad": float(h)} for p, h in zip(moved, turned)]}))
    js = np.array([r.summary()["J"] for r in simulate(missions, record=False)])
    p5, p50, p95 = (float(v) for v in np.percentile(js, [5, 50, 95]))
    return {"samples": samples, "position_sigma_m": position_sigma_m,
            "heading_sigma_rad": heading_sigma_rad, "J_p5": p5, "J_median": p50, "J_p95": p95}


def as_flown(mission: Mission, cost: dict, autopilot: str) -> dict | None:
    """The in-process simulator on the mission as a real-autopilot team flew it: from where every
    vehicle really was at the first cost sample (position, heading), with the airframe's fitted
    steering lag, at the mission's speed; its J beside the stack's, and the mission file's; and the
    spread of its J over starts scattered about those (:func:`start_spread`), with whether the
    stack's J falls within its 5-95 % range.  None without every vehicle's start state."""
    from sitl.simulator import simulate
    from vehicle_agent.mission import with_overrides

    starts = cost.get("start_states") or {}
    if len(starts) != mission.vehicle_count:
        return None
    _, headings = mission.initial_states()
    initial = []
    for k in range(1, mission.vehicle_count + 1):
        start = starts[f"vehicle_{k}"]
        heading = start["heading_rad"] if start["heading_rad"] is not None else float(np.atleast_1d(headings)[k - 1])
        initial.append({"position_m": list(start["position_m"]), "heading_rad": heading})
    tau_s = FITTED_TAU_S.get(autopilot, mission.vehicles.steering_tau_s)
    flown = with_overrides(mission, {"vehicles.initial": initial, "vehicles.steering_tau_s": tau_s})
    flown_file_tau = with_overrides(mission, {"vehicles.initial": initial})
    sim_flown, sim_flown_file_tau, sim_file = (r.summary() for r in simulate([flown, flown_file_tau, mission],
                                                                                record=False))
    j_stack = cost.get("J")
    spread = start_spread(flown)
    return {"start_states": starts, "first_sample_s": cost.get("first_sample_s"), "steering_tau_s": tau_s,
            "steering_tau_from": "fitted" if autopilot in FITTED_TAU_S else "the mission file (not fitted yet)",
            "J_sim": sim_flown["J"], "J_sim_mission_file": sim_file["J"],
            "J_sim_file_tau": sim_flown_file_tau["J"], "file_steering_tau_s": mission.vehicles.steering_tau_s,
            "J_ratio": None if not j_stack or not sim_flown["J"] else j_stack / sim_flown["J"],
            "J_sim_start_spread": spread,
            "J_within_start_spread": None if j_stack is None else bool(spread["J_p5"] <= j_stack <= spread["J_p95"])}


def late_flyers(agents: dict[str, dict]) -> list[str]:
    """The agents that were not flying their guided mode by mission time 0 (their vehicles then
    did not start the mission where the simulator's mission file says)."""
    late = []
    for name, counters in sorted(agents.items()):
        flying_s = counters.get("flying_since_s")
        if flying_s is None:
            late.append(f"{name} never flew (phase {counters.get('phase')!r} at the end)")
        elif flying_s > 0.0:
            late.append(f"{name} flew only from mission time {flying_s:.1f} s, not from 0")
    return late


def swarm_link_figures(mission: Mission, relay: dict) -> dict:
    """What went on the swarm link from mission time 0 (the relay's counts; start-up traffic left
    out, as the simulator counts), over the mission's duration: bytes/s each vehicle handed to it
    (``offered_bytes_per_s``, by sysid, and their mean), the state message, and with
    ``comms.radio`` the channel's share of airtime those frames asked for (over 1: saturated), the
    frames its full buffers dropped and the copies lost to range (start-up included: the channel
    is idle then), and the longest wait for the channel."""
    by_sysid = {key: value for key, value in (relay.get("by_sysid") or {}).items() if key.isdigit()}
    offered = {key: round(value.get("bytes_from_t0", 0) / mission.duration_s, 1) for key, value in by_sysid.items()}
    figures = {"state_message": mission.comms.state_message, "offered_bytes_per_s": offered,
               "mean_offered_bytes_per_s": round(sum(offered.values()) / len(offered), 1) if offered else None,
               "radio": None}
    channel = relay.get("radio")
    if channel:
        offered_airtime_s = frames_airtime_s(mission.comms.radio,
                                             sum(value.get("received_from_t0", 0) for value in by_sysid.values()),
                                             sum(value.get("bytes_from_t0", 0) for value in by_sysid.values()))
        figures["radio"] = {"offered_airtime_share": round(offered_airtime_s / mission.duration_s, 4),
                            "frames": channel["frames"], "dropped_queue": channel["dropped_queue"],
                            "dropped_range": (relay.get("totals") or {}).get("dropped_range", 0),
                            "max_wait_s": channel["max_wait_s"]}
    return figures


def team_stop(stops: dict[str, dict | None]) -> dict:
    """The team stop as each agent reported it (its stats' ``stop``, ``vehicle_agent.safe_stop``):
    per agent what it asked for and whether its autopilot's HEARTBEAT confirmed it, and for the
    team how many confirmed, how many were left alone (a pilot's, disarmed, ``none``) and the
    slowest confirmation (wall s).  An agent with no report died or was killed before its stop."""
    vehicles = {name: stop for name, stop in sorted(stops.items(), key=lambda kv: int(kv[0][len("agent"):]))}
    reported = [stop for stop in vehicles.values() if stop]
    confirmed = [stop for stop in reported if stop.get("confirmed")]
    return {"vehicles": vehicles, "confirmed": len(confirmed),
            "skipped": sum(1 for stop in reported if stop.get("skipped")),
            "unconfirmed": sum(1 for stop in reported if not stop.get("confirmed") and not stop.get("skipped")),
            "no_report": len(vehicles) - len(reported),
            "slowest_wall_s": max((stop["after_wall_s"] for stop in confirmed), default=None),
            "actions": sorted({stop["action"] for stop in reported})}


def build_summary(mission: Mission, plan: MissionPlan, out_dir: Path, wall_s: float, interrupted: bool,
                  run: MissionRun) -> dict:
    cost = _read_json(out_dir / "cost.json")
    relay = _read_json(out_dir / "relay.json")
    stats = {c.name: _read_json(stats_path(out_dir, c.name)) for c in plan.children}
    agents = {name: {key: s.get(key) for key in AGENT_COUNTERS} for name, s in stats.items()
              if name.startswith("agent")}
    deaths = []
    for death in run.deaths:
        entry = death.to_dict()
        if death.process.startswith("agent"):
            entry.update(peer_gap(agents, int(death.process[len("agent"):]), death.died_mission_s))
        deaths.append(entry)
    return {
        "name": mission.name,
        "mission": str(plan.mission_path),
        "vehicles": mission.vehicle_count,
        "law": mission.control.law,
        "estimator": mission.control.estimator,
        "speedup": plan.speedup,
        "wall_time_s": round(wall_s, 2),
        "completed": not interrupted and run.fatal is None,
        "interrupted": interrupted,
        "died": deaths,
        "down_at_end": run.down(),
        "J": cost.get("J"),
        "J_complete": j_complete(cost),
        "warnings": data_warnings(cost) + late_flyers(agents),
        "autopilot": plan.autopilot,
        "as_flown": None if plan.autopilot == "kinematic" or not cost.get("samples") else as_flown(mission, cost, plan.autopilot),
        "J_centroid": cost.get("J_centroid"),
        "J_vehicles": cost.get("J_vehicles"),
        "cost": cost,
        "relay": relay,
        "swarm_link": swarm_link_figures(mission, relay),
        "signing": plan.signing,
        "agents": agents,
        "separation": cost.get("separation"),
        "team_stop": team_stop({name: s.get("stop") for name, s in stats.items() if name.startswith("agent")}),
        "startup": plan.startup,
        "processes": {c.name: {"pid": c.process.pid if c.process else None, "exit_code": c.exit_code,
                               "restarts": c.restarts, "input": stats[c.name].get("input")}
                      for c in plan.children},
        "ports": plan.ports,
        "files": {name: str(out_dir / name)
                  for name in ("mission.rrd", "mission.tlog", "summary.json", "mission.yaml", "processes.json")},
    }
