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

Ports are free loopback ports picked at start (so missions can run side by side); vehicles
also send to 14550 so that a ground station (QGroundControl, MAVProxy) started there sees the
whole team.  Every process gets the same epoch and ``--speedup``.  The epoch comes through a file
(``--epoch @OUT/epoch``, ``vehicle_agent.clock.wait_for_epoch``): each child says when its code is
loaded, and once all have (start-up grows with the team: 2 N + 3 Python processes load numpy and
pymavlink on the same cores), the runner sets mission time 0 ``PREFLIGHT_WALL_S`` (plus
``PREFLIGHT_PER_VEHICLE_WALL_S`` per vehicle) ahead, for the pre-flight (connect, set rates, arm,
stream, switch mode), and never sooner than ``STARTUP_WALL_S`` after launch.

The runner shows a progress bar in mission time, and stops everything (SIGTERM, then SIGKILL
after a grace period, by pid) at the end, on Ctrl-C, or when a child dies; a dead child is
reported and makes the exit status 1.  It then writes ``summary.json`` (J and its terms, message
counts, achieved delay, each process's exit and ``input``: what it received and dropped, from the
``--stats-file`` each child writes, ``OUT/processes/NAME.json``, the relay's ``OUT/relay.json``)
and the resolved mission, and prints a summary.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from vehicle_agent.cli import signing_key_of
from vehicle_agent.clock import ready_marker, release_epoch
from vehicle_agent.mission import Mission

TARGET_SYSID = 200
GCS_PORT = 14550
STARTUP_WALL_S = 4.0   # mission time 0 at least this long after launch ...
PREFLIGHT_WALL_S = 2.5  # ... and this long after every child is loaded (a lost first HEARTBEAT, 1 s of setpoints, acks)
PREFLIGHT_PER_VEHICLE_WALL_S = 0.05  # plus this per vehicle: 2 N + 3 processes then open their links at once
READY_TIMEOUT_S = 90.0  # children not loaded by then: the mission starts without waiting for them
STOP_GRACE_S = 5.0
LOGGER_STOP_GRACE_S = 65.0  # the logger first logs what is queued for it (up to 60 s: gcs.logger_process)
ORPHAN_SLACK_S = 30.0
#: SCHED_FIFO priorities (each falls back to normal scheduling, with a warning, where not allowed).
RELAY_RT_PRIORITY = 10
PROCESS_RT_PRIORITY = 5  # SITL vehicles
#: Agents and the target emulator preempt the vehicles: a control tick (or a target sample) then
#: waits for no vehicle's loop, and a vehicle's lateness costs nothing (it takes each setpoint at
#: its kernel receive stamp, and stamps its telemetry with the state's time).
TICK_RT_PRIORITY = 6


def free_udp_ports(count: int) -> list[int]:
    """``count`` distinct free UDP ports on 127.0.0.1 (held open together, then released)."""
    sockets = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            sockets.append(s)
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


@dataclass
class Child:
    name: str
    argv: list[str]
    process: subprocess.Popen | None = None
    log_path: Path | None = None
    exit_code: int | None = None
    died: bool = False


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


def plan_mission(mission: Mission, mission_path: Path, out_dir: Path, speedup: float,
                 startup_wall_s: float = STARTUP_WALL_S, python: str = sys.executable) -> MissionPlan:
    n = mission.vehicle_count
    ports = free_udp_ports(2 + 2 * n)
    log_port, relay_port = ports[0], ports[1]
    autopilot_ports, sensor_ports = ports[2:2 + n], ports[2 + n:]
    epoch_file = out_dir / "epoch"
    # Every child also stops by itself shortly after the end, should the runner itself be killed.
    clock = ["--epoch", f"@{epoch_file}", "--speedup", repr(speedup), "--duration-s", repr(mission.duration_s + ORPHAN_SLACK_S)]
    m = str(mission_path)
    plan = MissionPlan(mission_path, out_dir, speedup, time.time() + startup_wall_s,
                       ports={"logger": log_port, "relay": relay_port}, signing=signing_summary(mission),
                       epoch_file=epoch_file)
    add = plan.children.append
    add(Child("logger", [python, "-m", "gcs.logger_process", "--listen", f"udpin:127.0.0.1:{log_port}",
                         "--mission", m, "--out", str(out_dir), *clock, "-v"]))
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
    for k in range(1, n + 1):
        add(Child(f"agent{k}", [python, "-m", "vehicle_agent", "--sysid", str(k), "--mission", m, *signing,
                                "--autopilot", f"udpin:127.0.0.1:{autopilot_ports[k - 1]}",
                                "--swarm", f"udpout:127.0.0.1:{relay_port}",
                                "--target", f"udpin:127.0.0.1:{sensor_ports[k - 1]}",
                                "--log", f"udpout:127.0.0.1:{log_port}", *clock, *stats_file(f"agent{k}"), "-v"]))
    for k in range(1, n + 1):
        add(Child(f"vehicle{k}", [python, "-m", "sitl", "vehicle", "--mission", m, "--vehicle", str(k),
                                  "--out", f"udpout:127.0.0.1:{autopilot_ports[k - 1]}",
                                  "--out", f"udpout:127.0.0.1:{log_port}", "--out", f"udpout:127.0.0.1:{GCS_PORT}",
                                  "--alt-m", str(40.0 + 5.0 * k), *clock, *stats_file(f"vehicle{k}"), "-v"]))
    add(Child("target", [python, "-m", "sitl", "target", "--mission", m, "--sysid", str(TARGET_SYSID),
                         *[a for p in sensor_ports for a in ("--out", f"udpout:127.0.0.1:{p}")],
                         "--out", f"udpout:127.0.0.1:{log_port}", *clock, *stats_file("target"), "-v"]))
    for k, p in enumerate(autopilot_ports, 1):
        plan.ports[f"autopilot{k}"] = p
    for k, p in enumerate(sensor_ports, 1):
        plan.ports[f"sensor{k}"] = p
    return plan


class MissionRun:
    """Starts, watches and stops the children of a plan."""

    def __init__(self, plan: MissionPlan) -> None:
        self.plan = plan
        (plan.out_dir / "processes").mkdir(parents=True, exist_ok=True)

    def start(self) -> None:
        for stale in self.plan.out_dir.glob(f"{self.plan.epoch_file.name}*"):
            stale.unlink()  # an earlier run's epoch and ready markers in the same folder
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for child in self.plan.children:
            child.log_path = self.plan.out_dir / "processes" / f"{child.name}.log"
            with open(child.log_path, "w", encoding="utf-8") as log_file:
                child.process = subprocess.Popen(child.argv, stdout=log_file, stderr=subprocess.STDOUT,
                                                 stdin=subprocess.DEVNULL, env=env, start_new_session=True)

    def release_epoch(self, min_lead_s: float, poll_s: float = 0.02) -> list[Child]:
        """Wait until every child is loaded (its ready marker) or one died, then write the epoch:
        the pre-flight lead from now, and at least ``min_lead_s`` after launch (after
        ``READY_TIMEOUT_S`` without them all, at once).  Returns the children that died."""
        plan = self.plan
        launched = plan.epoch_unix_s - min_lead_s
        pending = {child.process.pid for child in plan.children if child.process is not None}
        while pending and time.time() < launched + READY_TIMEOUT_S:
            if dead := self.dead_children():
                return dead
            pending = {pid for pid in pending if not ready_marker(plan.epoch_file, pid).exists()}
            if pending:
                time.sleep(poll_s)
        ready = time.time()
        vehicles = sum(child.name.startswith("vehicle") for child in plan.children)
        plan.epoch_unix_s = max(launched + min_lead_s, ready + PREFLIGHT_WALL_S + PREFLIGHT_PER_VEHICLE_WALL_S * vehicles)
        release_epoch(plan.epoch_file, plan.epoch_unix_s)
        for child in plan.children:
            if child.process is not None:
                ready_marker(plan.epoch_file, child.process.pid).unlink(missing_ok=True)
        plan.startup = {"launch_unix_s": launched, "all_loaded_s": round(ready - launched, 3),
                        "not_loaded": len(pending), "lead_s": round(plan.epoch_unix_s - launched, 3)}
        return []

    def dead_children(self) -> list[Child]:
        dead = []
        for child in self.plan.children:
            if child.process is not None and child.exit_code is None and child.process.poll() is not None:
                child.exit_code = child.process.returncode
                child.died = True
                dead.append(child)
        return dead

    def stop(self) -> None:
        """SIGTERM everyone (agents first, then the world, the logger last), then SIGKILL stragglers."""
        order = ([c for c in self.plan.children if c.name.startswith("agent")]
                 + [c for c in self.plan.children if c.name.startswith(("vehicle", "target", "relay"))]
                 + [c for c in self.plan.children if c.name == "logger"])
        for group, grace_s in ((order[:-1], STOP_GRACE_S), (order[-1:], LOGGER_STOP_GRACE_S)):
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


def stats_path(out_dir: Path, name: str) -> Path:
    """Where child ``name`` keeps its ``--stats-file`` (the relay: ``relay.json``)."""
    return out_dir / "relay.json" if name == "relay" else out_dir / "processes" / f"{name}.json"


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def run_mission(mission: Mission, mission_path: Path, out_dir: Path, speedup: float = 1.0,
                progress: bool = True, startup_wall_s: float = STARTUP_WALL_S) -> tuple[dict, int]:
    """Fly the mission; returns ``(summary, exit_status)``."""
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    resolved = out_dir / "mission.yaml"
    resolved.write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False), encoding="utf-8")
    plan = plan_mission(mission, resolved, out_dir, speedup, startup_wall_s)
    run = MissionRun(plan)
    interrupted = False
    dead: list[Child] = []
    previous_handler = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    bar = tqdm(total=mission.duration_s, unit="s", desc=f"{mission.name} (mission time)", disable=not progress,
               file=sys.stderr, bar_format="{l_bar}{bar}| {n:.1f}/{total:.0f} s [{elapsed}<{remaining}]")
    started = time.time()
    try:
        run.start()
        dead = run.release_epoch(startup_wall_s)
        while not dead:
            now = (time.time() - plan.epoch_unix_s) * speedup
            bar.n = min(max(now, 0.0), mission.duration_s)
            bar.refresh()
            dead = run.dead_children()
            if dead or now >= mission.duration_s:
                break
            time.sleep(0.2)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
        run.stop()
        signal.signal(signal.SIGTERM, previous_handler)
    summary = build_summary(mission, plan, out_dir, time.time() - started, interrupted, dead)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    status = 130 if interrupted else (1 if dead else 0)
    return summary, status


def build_summary(mission: Mission, plan: MissionPlan, out_dir: Path, wall_s: float, interrupted: bool,
                  dead: list[Child]) -> dict:
    cost = _read_json(out_dir / "cost.json")
    relay = _read_json(out_dir / "relay.json")
    return {
        "name": mission.name,
        "mission": str(plan.mission_path),
        "vehicles": mission.vehicle_count,
        "law": mission.control.law,
        "estimator": mission.control.estimator,
        "speedup": plan.speedup,
        "wall_time_s": round(wall_s, 2),
        "completed": not interrupted and not dead,
        "interrupted": interrupted,
        "died": [{"process": c.name, "exit_code": c.exit_code, "log": str(c.log_path)} for c in dead],
        "J": cost.get("J"),
        "J_centroid": cost.get("J_centroid"),
        "J_vehicles": cost.get("J_vehicles"),
        "cost": cost,
        "relay": relay,
        "signing": plan.signing,
        "startup": plan.startup,
        "processes": {c.name: {"pid": c.process.pid if c.process else None, "exit_code": c.exit_code,
                               "input": _read_json(stats_path(out_dir, c.name)).get("input")}
                      for c in plan.children},
        "ports": plan.ports,
        "files": {name: str(out_dir / name) for name in ("mission.rrd", "mission.tlog", "summary.json", "mission.yaml")},
    }
