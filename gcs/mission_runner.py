"""``swarmtrack mission run``: a whole multi-process SITL mission, from the plan
(``gcs.mission_plan``) to the summary (``gcs.mission_summary``); and ``swarmtrack mission stop``.

Every process gets the same epoch and ``--speedup``.  The epoch comes through a file
(``--epoch @OUT/epoch``, ``vehicle_agent.clock.wait_for_epoch``): each child says when its code is
loaded, and once all have (start-up grows with the team: 2 N + 3 Python processes load numpy and
pymavlink on the same cores), the runner sets mission time 0 ``PREFLIGHT_WALL_S`` (plus
``PREFLIGHT_PER_VEHICLE_WALL_S`` per vehicle) ahead, for the pre-flight (connect, set rates, arm,
stream, switch mode), and never sooner than ``STARTUP_WALL_S`` after launch.

``OUT/processes.json`` lists every child with its pid, command line, log and stats file
(rewritten on every death and restart), so that a user or a test can find, signal or restart any
of them.

Children die with the runner: each asks Linux for SIGTERM when its parent dies
(``PR_SET_PDEATHSIG``), so a ``kill -9`` of the runner stops them all cleanly (the logger closes
its files); elsewhere each still stops by itself ``ORPHAN_SLACK_S`` after the mission's end.

The runner shows a progress bar in mission time, and stops everything at the end, on Ctrl-C, or
when a child dies: the agents first (each puts its vehicle in the safe mode of ``--on-stop`` and
waits for its HEARTBEAT: the team stop), then the world, the logger last (SIGTERM, then SIGKILL
after a grace period, by pid).  With ``keep_going`` (``--keep-going``) a dead child is recorded
(mission time, exit status) and the others fly on; with ``restart_after_s``
(``--restart-after-s S``) it is also started again S mission seconds after its death, with its own
command line (at most ``MAX_RESTARTS`` times; its log goes on in the same file, its old stats file
is kept as ``NAME.LIFE.json``; a SITL vehicle restarts where it last reported itself, ``--start``
from its stats file, as an autopilot rebooting in the air would).  The logger is never restarted
(it would start its files again): its death always stops the mission.  The exit status is 130
after Ctrl-C, 1 if the mission was stopped by a death or a child was down at the end, 3 if J is
not the mission's, else 0.  It then writes ``summary.json`` and the resolved mission, and prints a
summary.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from gcs.hosts import host_layout
from gcs.progress import Progress
from sitl.netns import NetnsError, remove_orphans
from vehicle_agent.clock import ready_marker, release_epoch
from vehicle_agent.mission import Mission, MissionError
from vehicle_agent.process import die_with_parent, write_stats_file
from vehicle_agent.profiles import get_profile
from vehicle_agent.safe_stop import DEFAULT_STOP_ACTION, DEFAULT_STOP_TIMEOUT_WALL_S
from vehicle_agent.conventions import EXIT_CHILD_DOWN, EXIT_INTERRUPTED, EXIT_J_INCOMPLETE
from gcs.mission_plan import AUTOPILOTS, REAL_PREFLIGHT_WALL_S, SITL_LAYOUTS, STARTUP_WALL_S, Child, \
    MissionPlan, check_runnable, plan_mission, stats_path
from gcs.budget import Costs, Prediction, process_cpu_s, refusal, tight_warning, what_would_fit
from gcs.mission_summary import build_summary, read_json, team_stop

#: Mission time 0 at least ``STARTUP_WALL_S`` (``gcs.mission_plan``) after launch, and this long after every
#: child is loaded (a lost first HEARTBEAT, 1 s of setpoints, acks) ...
PREFLIGHT_WALL_S = 2.5
PREFLIGHT_PER_VEHICLE_WALL_S = 0.05  # plus this per vehicle: 2 N + 3 processes then open their links at once
READY_TIMEOUT_S = 90.0  # children not loaded by then: the mission starts without waiting for them
STOP_GRACE_S = 5.0
#: After the agents' team stop, the world runs on this long (wall s) before it is stopped.
STOP_SETTLE_S = 1.5
LOGGER_STOP_GRACE_S = 65.0  # the logger first logs what is queued for it (up to 60 s: gcs.logger_process)
#: How often the runner looks at its children (wall seconds).
POLL_S = 0.1
#: How often the progress line reads the agents' phases (wall s).
STATUS_POLL_S = 1.0
#: A child is restarted at most this many times.
MAX_RESTARTS = 3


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
        #: Every child's ``(wall s, CPU s, pid)`` at mission time 0 and at the mission's end (gcs.budget).
        self.cpu_at_start: dict[str, tuple[float, float, int]] | None = None
        self.cpu_at_end: dict[str, tuple[float, float, int]] | None = None

    def start(self) -> None:
        for stale in self.plan.out_dir.glob(f"{self.plan.epoch_file.name}*"):
            stale.unlink()  # an earlier run's epoch and ready markers in the same folder
        for child in self.plan.children:
            child.log_path = self.plan.out_dir / "processes" / f"{child.name}.log"
            self._spawn(child, child.argv, "w")
            if child.ready_path is not None:
                self._wait_ready(child)
        self.write_processes()

    def _wait_ready(self, child: Child, timeout_s: float = 20.0, poll_s: float = 0.02) -> None:
        """Wait for ``child.ready_path`` (e.g. the serial radio's ports, which the agents open
        as they start); a child that dies or is not ready in time is left to :meth:`watch`."""
        deadline = time.monotonic() + timeout_s
        while not os.path.lexists(child.ready_path) and child.process.poll() is None and time.monotonic() < deadline:
            time.sleep(poll_s)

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
            last = read_json(Path(death.stats)) if death.stats else {}
            if "position_m" in last and "heading_rad" in last:
                x, y = last["position_m"]
                argv.append(f"--start={x!r},{y!r},{last['heading_rad']!r}")
        child.restarts += 1
        self._spawn(child, argv, "a", f"--- swarmtrack mission run: restarted at mission time {now_s:.3f} s "
                                      f"(restart {child.restarts}) ---\n")
        death.restarted_mission_s, death.new_pid = now_s, child.process.pid

    def read_cpu(self) -> dict[str, tuple[float, float, int]]:
        """Every live child's ``(monotonic wall s, CPU s so far, pid)`` (``gcs.budget.process_cpu_s``)."""
        return {c.name: (time.monotonic(), process_cpu_s(c.process.pid), c.process.pid) for c in self.plan.children
                if c.process is not None and c.process.poll() is None}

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
    listing = read_json(out_dir / "processes.json")
    if not listing:
        raise MissionError(str(out_dir), "", "no processes.json here: not the folder of a `mission run`")
    deadline = time.monotonic() + timeout_s
    runner = listing.get("runner_pid")
    if _running(runner, "mission"):
        os.kill(runner, signal.SIGTERM)
        if _wait_gone([(runner, "mission")], deadline):
            raise MissionError(str(out_dir), "", f"the runner (pid {runner}) is still running after {timeout_s:g} s")
        return read_json(out_dir / "summary.json")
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
    return {"team_stop": team_stop({name: read_json(Path(entry["stats"])).get("stop")
                                    for name, entry in children.items() if name.startswith("agent")})}


def run_mission(mission: Mission, mission_path: Path, out_dir: Path, speedup: float = 1.0,
                progress: bool = True, startup_wall_s: float | None = None, keep_going: bool = False,
                restart_after_s: float | None = None, autopilot: str = "kinematic",
                sitl: str = "processes", on_stop: str = DEFAULT_STOP_ACTION,
                stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_WALL_S, over_budget: bool = False,
                hosts: str = "one", swarm_link: str = "relay", clock: str | None = None,
                clock_offsets_s: tuple[float, ...] = ()) -> tuple[dict, int]:
    """Fly the mission; returns ``(summary, exit_status)``.  ``keep_going`` and
    ``restart_after_s``: see :class:`MissionRun`.  ``sitl``: ``processes`` (one ``sitl vehicle``
    per vehicle) or ``fleet`` (one ``sitl fleet`` for all).  ``on_stop``, ``stop_timeout_s``:
    the team stop (:meth:`MissionRun.stop`, ``vehicle_agent.safe_stop``).  A mission it cannot run
    raises :class:`MissionError` before any child starts; so does a team this machine's cores
    cannot hold (``gcs.budget``), unless ``over_budget``.  ``hosts``, ``swarm_link``: where the
    processes run and how the agents reach each other (``gcs.hosts``); a ``netns`` layout's
    namespaces are made before the first child starts and removed after the last has stopped.
    ``clock``, ``clock_offsets_s``: the agents' mission clocks (``plan_mission``)."""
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
    layout = host_layout(mission, hosts, swarm_link, sitl)
    budget = check_budget(mission, sitl, speedup, autopilot, over_budget)
    if startup_wall_s is None:
        startup_wall_s = REAL_PREFLIGHT_WALL_S.get(autopilot, STARTUP_WALL_S)
    resolved = out_dir / "mission.yaml"
    resolved.write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False), encoding="utf-8")
    plan = plan_mission(mission, resolved, out_dir, speedup, startup_wall_s, autopilot=autopilot, sitl=sitl,
                        on_stop=on_stop, stop_timeout_s=stop_timeout_s, layout=layout, clock=clock,
                        clock_offsets_s=clock_offsets_s)
    run = MissionRun(plan, keep_going=keep_going, restart_after_s=restart_after_s)
    if layout.network is not None and (orphans := remove_orphans()):
        print(f"swarmtrack: removed {len(orphans)} network namespaces of runs that were killed: "
              f"{', '.join(orphans)}", file=sys.stderr)
    try:
        layout.create()  # (removed again by itself if it fails half-way)
    except NetnsError as error:
        raise MissionError("--hosts", "", str(error)) from None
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
                bar.set_status(startup_status([read_json(stats_path(out_dir, c.name)).get("phase")
                                               for c in plan.children if c.name.startswith("agent")]))
                next_status_s = time.monotonic() + STATUS_POLL_S
            if now >= 0.0 and run.cpu_at_start is None:
                run.cpu_at_start = run.read_cpu()
            if run.watch(now) or now >= mission.duration_s:
                break
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
        if run.cpu_at_start is not None:
            run.cpu_at_end = run.read_cpu()
        try:
            run.stop()
        finally:
            layout.remove()
        signal.signal(signal.SIGTERM, previous_handler)
    summary = build_summary(mission, plan, out_dir, time.time() - started, interrupted, run, budget)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    if interrupted:
        status = EXIT_INTERRUPTED
    elif run.fatal is not None or summary["down_at_end"]:
        status = EXIT_CHILD_DOWN
    else:
        status = EXIT_J_INCOMPLETE if not summary["J_complete"] else 0
    return summary, status


def check_budget(mission: Mission, sitl: str, speedup: float, autopilot: str, over_budget: bool) -> Prediction | None:
    """The mission's predicted CPU on this machine (``gcs.budget``; None, with a warning, if the
    measured costs cannot be read); a kinematic team that does not fit is refused
    (:class:`MissionError`, one line saying what would fit) unless ``over_budget``, which warns."""
    try:
        costs = Costs.load()
    except (OSError, ValueError, KeyError) as error:
        print(f"swarmtrack: warning: no CPU budget: cannot read the measured costs ({error})", file=sys.stderr)
        return None
    prediction = costs.predict(mission, sitl, speedup, autopilot)
    if prediction.complete and not prediction.fits:
        line = refusal(prediction, what_would_fit(costs, mission, sitl, speedup, prediction.cores))
        if not over_budget:
            raise MissionError(mission.source, "vehicles", line)
        print(f"swarmtrack: warning: --over-budget: {line.split('; --over-budget')[0]}", file=sys.stderr)
    elif prediction.complete and prediction.tight:
        print(f"swarmtrack: warning: {tight_warning(prediction)}", file=sys.stderr)
    return prediction


def startup_status(phases: list[str | None]) -> str:
    """Where the team's agents are, for the progress line: "start-up: 2 flying, 1 climbing" (most
    first; an agent that has written no stats yet is "starting"), or "" once every one flies."""
    counts: dict[str, int] = {}
    for phase in phases:
        counts[phase or "starting"] = counts.get(phase or "starting", 0) + 1
    if not counts or set(counts) == {"flying"}:
        return ""
    return "start-up: " + ", ".join(f"{n} {phase}" for phase, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
