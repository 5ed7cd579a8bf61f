"""What a ``swarmtrack mission run`` starts: the checks before anything starts, and the plan of
its processes (``plan_mission``: each child's command line, log and stats file).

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

Ports come from ``gcs.ports`` (from ``SWARMTRACK_PORT_RANGE`` when set, and real autopilots'
instances from ``SWARMTRACK_FIRST_INSTANCE``: a campaign's slot); vehicles also send to 14550 so
that a ground station (QGroundControl, MAVProxy) started there sees the whole team.

Before anything starts, the mission is checked for what only a multi-process run needs (vehicle
k is sysid k and the target 200: at most 199 vehicles; ``--out`` must be a folder it can make; a
real team's altitude stack between ``safety.floor_m`` and ``safety.ceiling_m``): a problem is one
line and exit status 2, and no child is started.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gcs.hosts import GROUND, RADIO, SERIAL_RADIO_BAUD, HostLayout, vehicle_host
from sitl.serial_radio import member_port
from vehicle_agent.cli import signing_key_of
from vehicle_agent.mission import Mission, MissionError
from sitl.real_autopilots import instance_connections
from sitl.vehicle_process import SITL_ALTITUDE_STEP_M, SITL_BASE_ALTITUDE_M
from vehicle_agent.safe_stop import DEFAULT_STOP_ACTION, DEFAULT_STOP_TIMEOUT_WALL_S
from vehicle_agent.conventions import GCS_PORT, TARGET_SYSID
from gcs.ports import FIRST_INSTANCE_VARIABLE, first_instance, free_udp_ports, port_range_from_environment

STARTUP_WALL_S = 4.0   # mission time 0 at least this long after launch (each child's --epoch wait)
#: A child still running this long after the mission's end stops by itself (its --duration-s has this slack).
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
#: Instances of one autopilot on one machine: ArduPilot's ports step by 10 from 5760, PX4's by 1 (0-9).
MAX_REAL_VEHICLES = {"ardupilot": 20, "px4": 10}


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
    port_range_from_environment()  # (a bad SWARMTRACK_PORT_RANGE: one line, before anything starts)
    real = AUTOPILOTS[autopilot]
    if real is not None:
        from sitl.real_autopilots import ARDUPILOT_DIR_VARIABLE, PX4_DIR_VARIABLE, SitlNotFound, sitl_directory

        if speedup != 1.0:
            raise MissionError("--speedup", "", f"real autopilots fly in real time: --speedup 1 with --autopilot {autopilot}")
        if n > MAX_REAL_VEHICLES[real[0]]:
            raise MissionError(mission.source, "vehicles.initial", f"{n} vehicles, but at most "
                               f"{MAX_REAL_VEHICLES[real[0]]} {real[0]} SITL instances fit their port layout")
        if (first := first_instance()) + n > MAX_REAL_VEHICLES[real[0]]:
            raise MissionError(FIRST_INSTANCE_VARIABLE, "", f"instances {first}..{first + n - 1}, but {real[0]}'s "
                               f"port layout has {MAX_REAL_VEHICLES[real[0]]} (0..{MAX_REAL_VEHICLES[real[0]] - 1})")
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
    #: The host it runs on (``gcs.hosts``: ``ground``, ``radio``, ``v1`` ...; all one machine by default).
    host: str = "ground"
    #: A path it makes once the others may start (the runner waits for it before the next child).
    ready_path: Path | None = None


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
    layout: HostLayout | None = None  # where each child runs and the swarm link (gcs.hosts)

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
                 stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_WALL_S, layout: HostLayout | None = None,
                 clock: str | None = None, clock_offsets_s: tuple[float, ...] = ()) -> MissionPlan:
    """Every child of the mission, its command line and the host it runs on (``layout``,
    ``gcs.hosts``: by default every process here, on 127.0.0.1, through the relay).  ``clock``:
    the agents' ``--clock`` (None: each profile's); ``clock_offsets_s``: agent k's host clock
    made wrong by the k-th (tests of companions whose clocks disagree)."""
    n = mission.vehicle_count
    real = AUTOPILOTS[autopilot]
    layout = layout or HostLayout("relay")
    at = layout.address  # (on one host every host's address is 127.0.0.1, and hosts only name processes)
    ground = at(GROUND)
    base_m, step_m = altitude_stack_m(mission, autopilot)
    ports = free_udp_ports(2 + 2 * n)
    log_port, relay_port = ports[0], ports[1]  # (without the relay, its port is the swarm group's)
    autopilot_ports, sensor_ports = ports[2:2 + n], ports[2 + n:]
    group = layout.swarm(relay_port)
    relay = layout.swarm_link == "relay"
    radio_dir = out_dir.resolve() / "radio"  # --swarm-link serial-radio: the members' ports
    epoch_file = out_dir / "epoch"
    # Every child also stops by itself shortly after the end, should the runner itself be killed.
    clock_flags = [] if clock is None else ["--clock", clock]
    clock = ["--epoch", f"@{epoch_file}", "--speedup", repr(speedup), "--duration-s", repr(mission.duration_s + ORPHAN_SLACK_S)]
    m = str(mission_path)
    plan = MissionPlan(mission_path, out_dir, speedup, time.time() + startup_wall_s,
                       ports={"logger": log_port, ("relay" if relay else "swarm"): relay_port},
                       signing=signing_summary(mission), epoch_file=epoch_file, autopilot=autopilot, sitl=sitl,
                       stop_timeout_s=stop_timeout_s, layout=layout)

    def add(child: Child) -> None:
        child.argv = layout.command(child.host, child.argv)
        plan.children.append(child)

    add(Child("logger", [python, "-m", "gcs.logger_process", "--listen", f"udpin:{ground}:{log_port}",
                         *([] if group is None else ["--swarm", group]),
                         "--mission", m, "--out", str(out_dir), *clock, "-v",
                         *([] if real is None else ["--vehicle-clocks", "arrival"])], host=GROUND))
    if layout.swarm_link == "serial-radio":
        add(Child("radio", [python, "-m", "sitl.serial_radio", "--members", str(n), "--links-dir", str(radio_dir),
                            "--speedup", repr(speedup)],
                  host=RADIO, epoch_aware=False,
                  ready_path=member_port(radio_dir, n)))
    if relay:
        add(Child("relay", [python, "-m", "sitl.relay_cli", "--listen", f"udpin:{at(RADIO)}:{relay_port}",
                            "--mission", m, "--tap", f"udpout:{ground}:{log_port}",
                            "--stats-file", str(stats_path(out_dir, "relay")),
                            # SCHED_FIFO keeps delivery within 1 ms on a loaded machine (falls back if not allowed).
                            "--rt-priority", str(RELAY_RT_PRIORITY), *clock, "-v"], host=RADIO))
    def stats_file(name: str) -> list[str]:
        # and SCHED_FIFO below the relay's for the light, timing-critical processes (not the logger):
        # on a loaded machine their wake-ups are otherwise late by milliseconds, which moves J.
        priority = PROCESS_RT_PRIORITY if name.startswith("vehicle") else TICK_RT_PRIORITY
        return ["--stats-file", str(stats_path(out_dir, name)), "--rt-priority", str(priority)]

    key_file = mission.comms.signing_key_file
    signing = ["--signing-key", key_file] if key_file is not None else []  # the path, never the key
    agent_links = [f"udpin:127.0.0.1:{p}" for p in autopilot_ports]  # on each vehicle's own host
    agent_flags: list[list[str]] = [[] for _ in range(n)]
    if real is not None:
        kind, vehicle, profile = real
        homes = real_homes(mission)
        for k in range(1, n + 1):
            instance = first_instance() + k - 1  # (SWARMTRACK_FIRST_INSTANCE: a campaign slot's)
            run_dir = out_dir.resolve() / "processes" / f"vehicle{k}"
            home = homes[k - 1]
            add(Child(f"vehicle{k}", [python, "-m", "sitl.real_autopilots", kind, vehicle, "--instance", str(instance),
                                      "--sysid", str(k), "--run-dir", str(run_dir),
                                      "--home", f"{home.lat_deg!r},{home.lon_deg!r},{home.alt_m!r},{home.heading_deg!r}"],
                      epoch_aware=False, host=vehicle_host(k)))
            agent_links[k - 1], (observer, *_) = instance_connections(kind, instance)
            add(Child(f"tap{k}", [python, "-m", "gcs.autopilot_tap", "--from", observer, "--to",
                                  f"udpout:{ground}:{log_port}", *clock, "--stats-file", str(stats_path(out_dir, f"tap{k}")),
                                  "-v"], host=vehicle_host(k)))
            altitude_m = base_m + step_m * (k - 1)
            agent_flags[k - 1] = ["--profile", profile, "--alt-m", f"{altitude_m:g}"]
    def swarm_of(k: int) -> str:
        if group is not None:
            return group
        if not relay:
            return f"{member_port(radio_dir, k)},{SERIAL_RADIO_BAUD}"
        return f"udpout:{at(RADIO)}:{relay_port}"

    for k in range(1, n + 1):
        add(Child(f"agent{k}", [python, "-m", "vehicle_agent", "--sysid", str(k), "--mission", m, *signing,
                                "--autopilot", agent_links[k - 1], *agent_flags[k - 1],
                                "--swarm", swarm_of(k),
                                "--target", f"udpin:{at(vehicle_host(k))}:{sensor_ports[k - 1]}",
                                "--log", f"udpout:{ground}:{log_port}", "--on-stop", on_stop,
                                "--stop-timeout-s", repr(stop_timeout_s), *clock_flags,
                                *(["--test-clock-offset-s", repr(clock_offsets_s[k - 1])]
                                  if k <= len(clock_offsets_s) and clock_offsets_s[k - 1] else []),
                                *clock, *stats_file(f"agent{k}"), "-v"],
                  host=vehicle_host(k)))
    if real is None and sitl == "fleet":
        add(Child("fleet", [python, "-m", "sitl", "fleet", "--mission", m,
                            "--agent-ports", ",".join(str(p) for p in autopilot_ports),
                            "--out", f"udpout:{ground}:{log_port}", "--out", f"udpout:{ground}:{GCS_PORT}",
                            "--alt-m", repr(base_m - step_m), "--alt-step-m", repr(step_m),
                            "--stats-dir", str(out_dir / "processes"),
                            "--rt-priority", str(PROCESS_RT_PRIORITY), *clock, "-v"], host=GROUND))
    for k in range(1, n + 1 if real is None and sitl == "processes" else 1):
        add(Child(f"vehicle{k}", [python, "-m", "sitl", "vehicle", "--mission", m, "--vehicle", str(k),
                                  "--out", f"udpout:127.0.0.1:{autopilot_ports[k - 1]}",
                                  "--out", f"udpout:{ground}:{log_port}", "--out", f"udpout:{ground}:{GCS_PORT}",
                                  "--alt-m", repr(base_m + step_m * (k - 1)), *clock, *stats_file(f"vehicle{k}"), "-v"],
                  host=vehicle_host(k)))
    target_to = [at(vehicle_host(k)) for k in range(1, n + 1)]
    add(Child("target", [python, "-m", "sitl", "target", "--mission", m, "--sysid", str(TARGET_SYSID),
                         *[a for host, p in zip(target_to, sensor_ports) for a in ("--out", f"udpout:{host}:{p}")],
                         "--out", f"udpout:{ground}:{log_port}", *clock, *stats_file("target"), "-v"], host=GROUND))
    for k, link in enumerate(agent_links, 1):
        plan.ports[f"autopilot{k}"] = int(link.rsplit(":", 1)[1])
    for k, p in enumerate(sensor_ports, 1):
        plan.ports[f"sensor{k}"] = p
    return plan


def stats_path(out_dir: Path, name: str) -> Path:
    """Where child ``name`` keeps its ``--stats-file`` (the relay: ``relay.json``)."""
    return out_dir / "relay.json" if name == "relay" else out_dir / "processes" / f"{name}.json"
