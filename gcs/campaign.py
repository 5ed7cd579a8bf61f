"""Campaigns: many multi-process missions as Dask tasks, beside the simulator's distribution.

``swarmtrack campaign SPEC.yaml`` reads a spec (every problem a one-line
:class:`~vehicle_agent.mission.MissionError` naming the spec file and the key, before anything
runs), and flies each run of each entry as one Dask task: a ``swarmtrack mission run ... --json
-q`` child process in its own folder ``OUT/runs/<entry>-<k>/``, at most one at a time on each
worker (the worker resource ``mission=1``), in a slot of its own on its machine (its UDP ports
and real autopilots' instance numbers: ``gcs.ports.claim_slot``).  Each run is a row of
``results.csv`` / ``results.parquet``, a failed one too (its exit status and the last line of its
stderr); then the in-process simulator flies each entry's mission from start states moved by
the measured (or the spec's) perturbation (``gcs.fidelity.simulated_js``), and
``campaign.png`` sets the stack's J beside that distribution, entry by entry.

Spec file (YAML; paths relative to it)::

    name: kinematic-fidelity          # free text (default: the spec file's name)
    missions:
      - mission: ../missions/default.yaml
        name: default                 # the runs' folder names (default: the mission file's name)
        runs: 20                      # repeats (default 1)
        speedup: 3                    # mission run --speedup (default 1; real autopilots: 1)
        autopilot: kinematic          # or ardupilot-copter, ardupilot-plane, px4-copter, px4-plane
        args: ["--sitl", "fleet"]     # more `mission run` flags (not --out, --json, -q, --speedup, --autopilot)
        perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
                                      # run k from the file's starts moved by Gaussian noise of seed k
    simulator_samples: 64             # the simulator's draws per entry (default 64)
    simulator_seed: 0                 # their seed (default 0)

A run whose folder holds a ``row.json`` of the same run (same mission, autopilot, speedup and
flags) is not flown again: a campaign run again with the same ``--out`` flies only what is
missing.  Ctrl-C stops the running missions (each runner's own stop: the team first), keeps the
rows that finished and writes the table from them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from gcs.fidelity import moved_starts, simulated_js
from gcs.mission_plan import AUTOPILOTS
from gcs.mission_summary import FITTED_TAU_S, read_json
from gcs.ports import claim_slot, slot_environment
from gcs.sweep import _key_mapping, _quiet_dask_logs, _quiet_interrupted_logs, open_client, write_csv, write_parquet
from vehicle_agent.conventions import EXIT_INTERRUPTED
from vehicle_agent.mission import MissionError, Mission, describe, integer, list_of, load_mission, number, \
    optional_section, read_yaml, mission_from_dict, with_overrides, section, spec, text, choice
from vehicle_agent.process import die_with_parent, replace_file

#: Flags of ``mission run`` that the campaign sets itself (an entry's ``args`` may not).
RESERVED_FLAGS = ("--out", "--json", "-q", "--quiet", "--speedup", "--autopilot")
#: The columns of results.csv, in order.
COLUMNS = ("run", "entry", "run_index", "mission", "autopilot", "speedup", "status", "exit_code", "J", "J_complete",
           "J_centroid", "J_vehicles", "warnings", "wall_s", "worker", "host", "slot", "start_position_sigma_m",
           "start_heading_sigma_rad", "J_sim", "J_ratio", "fidelity_position_sigma_m", "fidelity_heading_sigma_rad",
           "fidelity_start_offset_m", "fidelity_early_residual_m", "fidelity_samples", "fidelity_J_sim_flown_starts",
           "fidelity_J_sim_p5", "fidelity_J_sim_median", "fidelity_J_sim_p95", "fidelity_J_within",
           "fidelity_dynamics_mismatch", "reason")
#: How long the runners have to stop after Ctrl-C (their team stop included), wall seconds.
STOP_WAIT_S = 120.0

CAMPAIGN_DESCRIPTION = textwrap.fill(
    "Fly every run of SPEC.yaml (mission entries, each with repeats, an autopilot, a speed-up, `mission run` flags "
    "and perturbed starts; the format is the docstring of gcs/campaign.py and missions/campaigns/ has examples) as a "
    "multi-process `swarmtrack mission run` on a Dask cluster, one mission at a time per worker, each in its own "
    "folder OUT/runs/<entry>-<k>/ and its own port range; then fly each entry in the in-process simulator from "
    "perturbed starts, and write results.csv and results.parquet (one row per run, a failed run too, with its "
    "reason), campaign.png (the stack's J beside the simulator's distribution) and campaign.json (the resolved "
    "spec and per entry: J percentiles, the runs inside the simulator's 5-95 % range, a Kolmogorov-Smirnov "
    "statistic). Run again with the same --out to fly only the runs that have no row yet. Ctrl-C stops the "
    "missions, writes what finished and exits 130; exit 1 when a run failed.", width=88)
CAMPAIGN_EXAMPLE = """example spec (paths relative to it):
  name: kinematic-fidelity
  missions:
    - mission: ../missions/default.yaml
      runs: 20
      speedup: 3
      autopilot: kinematic                       # or ardupilot-copter, px4-copter, ...
      args: ["--sitl", "fleet"]                  # more `mission run` flags
      perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
  simulator_samples: 64
workers elsewhere: dask scheduler; dask worker tcp://HOST:8786 --nworkers 1 --nthreads 1 --resources mission=1
(docs/campaigns.md); OUT must then be a folder every worker sees at the same path.
"""

# --------------------------------------------------------------------------------------------
# The spec file.


def _flags(value: Any, source: str, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise MissionError(source, key, f"must be a list of `mission run` flags (strings), got {describe(value)}")
    for i, flag in enumerate(value):
        if flag.split("=")[0] in RESERVED_FLAGS:
            raise MissionError(source, f"{key}[{i}]", f"{flag} is the campaign's to set (the entry's keys, or its "
                               "own run folder and output)")
    return tuple(value)


@dataclass(frozen=True)
class Perturbation:
    """Gaussian noise on the start states: on each position axis (m) and on the heading (rad)."""

    position_sigma_m: float = spec(number(0.0), 0.0, "standard deviation on each axis")
    heading_sigma_rad: float = spec(number(0.0), 0.0, "standard deviation of the heading")

    def to_plain(self) -> dict[str, float]:
        return {"position_sigma_m": self.position_sigma_m, "heading_sigma_rad": self.heading_sigma_rad}


def _overrides(value: Any, source: str, key: str) -> dict[str, Any] | None:
    return None if value is None else _key_mapping(value, source, key)


@dataclass(frozen=True)
class _EntryFile:
    mission: str = spec(text, doc="mission file, relative to the spec file")
    name: str = spec(text, "", "the runs' folder names (default: the mission file's name)")
    runs: int = spec(integer(1), 1, "repeats")
    speedup: float = spec(number(0.0, exclusive_minimum=True), 1.0, "mission run --speedup")
    autopilot: str = spec(choice(*AUTOPILOTS), "kinematic", "mission run --autopilot")
    args: tuple = spec(_flags, (), "more mission run flags")
    perturb_starts: Perturbation | None = spec(optional_section(Perturbation), None, "run k's starts moved (seed k)")
    overrides: dict = spec(_overrides, None, "dotted mission keys set in every run (duration_s: 60 ...)")


@dataclass(frozen=True)
class _SpecFile:
    missions: tuple = spec(list_of(_EntryFile), doc="the mission entries")
    name: str = spec(text, "", "free text, names the output folder")
    simulator_samples: int = spec(integer(2), 64, "the simulator's draws per entry")
    simulator_seed: int = spec(integer(0), 0, "their seed")


@dataclass(frozen=True)
class Entry:
    """One mission entry of the spec, validated."""

    name: str
    mission_file: Path  # absolute
    mission: Mission
    runs: int
    speedup: float
    autopilot: str
    args: tuple[str, ...]
    perturb_starts: Perturbation | None
    overrides: dict | None = None

    def to_plain(self) -> dict[str, Any]:
        plain: dict[str, Any] = {"mission": str(self.mission_file), "name": self.name, "runs": self.runs,
                                 "speedup": self.speedup, "autopilot": self.autopilot}
        if self.args:
            plain["args"] = list(self.args)
        if self.perturb_starts:
            plain["perturb_starts"] = self.perturb_starts.to_plain()
        if self.overrides:
            plain["overrides"] = dict(self.overrides)
        return plain


@dataclass(frozen=True)
class CampaignSpec:
    source: str
    name: str
    entries: tuple[Entry, ...]
    simulator_samples: int
    simulator_seed: int

    def to_plain(self) -> dict[str, Any]:
        return {"name": self.name, "missions": [e.to_plain() for e in self.entries],
                "simulator_samples": self.simulator_samples, "simulator_seed": self.simulator_seed}


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign spec, every entry's mission file loaded."""
    path = Path(path)
    source = str(path)
    raw: _SpecFile = section(_SpecFile)(read_yaml(path), source, "")
    if not raw.missions:
        raise MissionError(source, "missions", "must list at least one mission entry")
    entries, names = [], set()
    for i, item in enumerate(raw.missions):
        where = f"missions[{i}]"
        mission_path = (path.parent / item.mission).resolve()
        if not mission_path.is_file():
            raise MissionError(source, f"{where}.mission", f"no such file {str(path.parent / item.mission)!r}")
        try:
            mission = load_mission(mission_path)
        except MissionError as error:
            raise MissionError(source, f"{where}.mission", str(error)) from None
        if item.overrides:
            try:
                mission = with_overrides(mission, item.overrides)
            except MissionError as error:
                raise MissionError(source, f"{where}.overrides", str(error)) from None
        if AUTOPILOTS[item.autopilot] is not None and item.speedup != 1.0:
            raise MissionError(source, f"{where}.speedup", f"real autopilots fly in real time: 1 with {item.autopilot}")
        name = item.name or mission_path.stem
        if not all(c.isalnum() or c in "-_." for c in name):
            raise MissionError(source, f"{where}.name", f"must be letters, digits, - _ . (a folder name), got {name!r}")
        if name in names:
            if item.name:
                raise MissionError(source, f"{where}.name", f"{name!r} names an earlier entry too")
            name = f"{name}-{i + 1}"
        names.add(name)
        entries.append(Entry(name, mission_path, mission, item.runs, item.speedup, item.autopilot, item.args,
                             item.perturb_starts, item.overrides))
    return CampaignSpec(source, raw.name or path.stem, tuple(entries), raw.simulator_samples, raw.simulator_seed)


# --------------------------------------------------------------------------------------------
# Runs: what a task gets, and the task.


@dataclass(frozen=True)
class RunTask:
    """Run ``index`` of ``entry``: everything the worker needs (plain data: it crosses the wire)."""

    run: str  # "<entry>-<k>": its folder's name
    entry: str
    index: int
    mission_file: str
    mission_yaml: str  # the mission it flies (the file's, starts moved when perturbed)
    vehicles: int
    autopilot: str
    speedup: float
    args: tuple[str, ...]
    folder: str
    start_sigma: tuple[float, float] | None

    @property
    def key(self) -> str:
        """What the run is: a row.json of another key is not this run's."""
        flown = json.dumps([self.mission_yaml, self.autopilot, self.speedup, list(self.args)])
        return hashlib.sha256(flown.encode()).hexdigest()[:16]


def plan_runs(campaign: CampaignSpec, out_dir: Path) -> list[RunTask]:
    """Every run of the campaign, in spec order (entry by entry, run 0 first)."""
    runs = []
    for entry in campaign.entries:
        for k in range(entry.runs):
            mission, sigma = entry.mission, None
            if entry.perturb_starts:
                sigma = (entry.perturb_starts.position_sigma_m, entry.perturb_starts.heading_sigma_rad)
                (mission,) = moved_starts(mission, position_sigma_m=sigma[0], heading_sigma_rad=sigma[1], samples=1,
                                          seed=k)
            run = f"{entry.name}-{k}"
            runs.append(RunTask(run, entry.name, k, str(entry.mission_file),
                                yaml.safe_dump(mission.to_dict(), sort_keys=False), mission.vehicle_count,
                                entry.autopilot, entry.speedup, entry.args, str((out_dir / "runs" / run).resolve()),
                                sigma))
    return runs


_running: set[subprocess.Popen] = set()  # this worker's mission runners (one, with mission=1)
_running_lock = threading.Lock()
_stopping = threading.Event()


def stop_missions() -> int:
    """On a worker (``client.run``): SIGTERM every mission runner (each then does its own stop:
    the team, then its processes, then summary.json) and fly no more; returns how many."""
    _stopping.set()
    with _running_lock:
        children = list(_running)
    for child in children:
        if child.poll() is None:
            try:
                child.send_signal(signal.SIGTERM)
            except OSError:
                pass
    return len(children)


def resume_missions() -> None:
    """On a worker (``client.run``): fly again after a :func:`stop_missions` (a later campaign
    on the same cluster)."""
    _stopping.clear()


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return "local"


def _last_line(path: Path) -> str:
    try:
        lines = [line.strip() for line in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [line for line in lines if line]
    return lines[-1] if lines else ""


def _row(task: RunTask, **values: Any) -> dict[str, Any]:
    row = dict.fromkeys(COLUMNS)
    row.update(run=task.run, entry=task.entry, run_index=task.index, mission=task.mission_file,
               autopilot=task.autopilot, speedup=task.speedup,
               start_position_sigma_m=task.start_sigma[0] if task.start_sigma else 0.0,
               start_heading_sigma_rad=task.start_sigma[1] if task.start_sigma else 0.0)
    row.update(values)
    return row


def _summary_fields(summary: dict) -> dict[str, Any]:
    """The row's figures from a run's summary.json (its ``fidelity`` block when it has one)."""
    values = {"J": summary.get("J"), "J_complete": summary.get("J_complete"), "J_centroid": summary.get("J_centroid"),
              "J_vehicles": summary.get("J_vehicles"), "warnings": len(summary.get("warnings") or ())}
    fidelity = summary.get("fidelity") or {}
    perturbation = fidelity.get("perturbation") or {}
    values.update(fidelity_position_sigma_m=perturbation.get("position_sigma_m"),
                  fidelity_heading_sigma_rad=perturbation.get("heading_sigma_rad"),
                  fidelity_start_offset_m=perturbation.get("start_offset_m"),
                  fidelity_early_residual_m=perturbation.get("early_residual_m"),
                  **{f"fidelity_{key}": fidelity.get(key) for key in (
                      "samples", "J_sim_flown_starts", "J_sim_p5", "J_sim_median", "J_sim_p95", "J_within",
                      "dynamics_mismatch")})
    return values


def fly_run(task: RunTask, python: str | None = None) -> dict[str, Any]:
    """A Dask task: fly ``task`` as a ``mission run`` child in its folder (emptied first), in a
    slot of this machine; write ``row.json`` (atomically) once it is flown and return the row.
    Never raises: a mission that could not run is a row with its reason.  A run stopped by
    :func:`stop_missions` gets no ``row.json`` (a later campaign flies it again)."""
    import shutil

    worker, host = _worker_name(), socket.gethostname()
    folder = Path(task.folder)
    started = time.monotonic()
    if _stopping.is_set():
        return _row(task, status="interrupted", worker=worker, host=host, reason="campaign interrupted")
    try:
        with claim_slot() as slot:
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
            mission_file = folder / "input.yaml"
            mission_file.write_text(task.mission_yaml, encoding="utf-8")
            argv = [python or sys.executable, "-m", "gcs", "mission", "run", str(mission_file), "--out", str(folder),
                    "--speedup", repr(task.speedup), "--autopilot", task.autopilot, "--json", "-q", *task.args]
            environment = {**os.environ, **slot_environment(slot, task.vehicles)}
            with open(folder / "stdout.json", "wb") as stdout, open(folder / "stderr.log", "wb") as stderr:
                # A session of its own: a terminal's Ctrl-C reaches the campaign, which stops the
                # runner by SIGTERM (its own clean stop); and SIGTERM if this worker dies.
                child = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, env=environment,
                                         start_new_session=True,
                                         preexec_fn=die_with_parent(signal.SIGTERM, os.getpid()))
                with _running_lock:
                    _running.add(child)
                try:
                    code = child.wait()
                finally:
                    with _running_lock:
                        _running.discard(child)
    except Exception as error:  # (a slot, a folder, the child's start: still a row)
        return _row(task, status="failed", worker=worker, host=host, wall_s=time.monotonic() - started,
                    reason=f"{type(error).__name__}: {error}")
    wall_s = time.monotonic() - started
    values: dict[str, Any] = {"exit_code": code, "wall_s": wall_s, "worker": worker, "host": host, "slot": slot}
    try:
        values.update(_summary_fields(json.loads((folder / "summary.json").read_text(encoding="utf-8"))))
    except (OSError, ValueError):
        pass
    if code == 0:
        values["status"] = "ok"
    else:
        values["status"] = "incomplete" if code == 3 else "interrupted" if code == EXIT_INTERRUPTED else "failed"
        values["reason"] = f"exit {code}: {_last_line(folder / 'stderr.log') or 'no message'}"
    row = _row(task, **values)
    if values["status"] != "interrupted" and not _stopping.is_set():
        replace_file(folder / "row.json", json.dumps({"key": task.key, "row": row}, indent=2))
    return row


def finished_row(task: RunTask) -> dict[str, Any] | None:
    """The row of ``task`` already flown (its ``row.json``, of this very run), or None."""
    try:
        saved = json.loads((Path(task.folder) / "row.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict) or saved.get("key") != task.key or not isinstance(saved.get("row"), dict):
        return None
    return {**dict.fromkeys(COLUMNS), **saved["row"]}


# --------------------------------------------------------------------------------------------
# Running on Dask.


@dataclass
class CampaignRun:
    rows: dict[str, dict] = field(default_factory=dict)  # by run name
    flown: list[str] = field(default_factory=list)  # runs flown by this invocation
    reused: list[str] = field(default_factory=list)  # runs whose row.json was already there
    workers: int = 0
    startup_s: float = 0.0
    run_s: float = 0.0
    interrupted: bool = False


def _progress_line(done: int, total: int, row: dict) -> str:
    j = row.get("J")
    figure = f"J {j:.4f}" if isinstance(j, (int, float)) and row["status"] == "ok" else row.get("reason") or row["status"]
    wall = row.get("wall_s")
    return (f"campaign: {done}/{total} {row['run']} on worker {row.get('worker')}: {row['status']}, {figure}"
            + (f" ({wall:.1f} s)" if isinstance(wall, (int, float)) else ""))


def _mission_slots(client: Any) -> int:
    """How many missions the cluster flies at once: its workers' ``mission`` resources."""
    return int(sum(w.get("resources", {}).get("mission", 0) for w in client.scheduler_info()["workers"].values()))


def run_campaign(tasks: Sequence[RunTask], *, scheduler: str | None = None, workers: int | None = None,
                 progress: bool = True) -> CampaignRun:
    """Fly the ``tasks`` that have no row yet as Dask tasks (on ``Client(scheduler)``, whose
    workers offer the resource ``mission``, or on a local cluster of ``workers`` processes, one
    thread and ``mission=1`` each); a progress line per finished run on stderr.  Ctrl-C stops
    the running missions (:func:`stop_missions` on every worker) and returns what finished."""
    run = CampaignRun()
    pending = []
    for task in tasks:
        row = finished_row(task)
        if row is None:
            pending.append(task)
        else:
            run.rows[task.run] = row
            run.reused.append(task.run)
    if not pending:
        return run
    from distributed import as_completed, wait

    dask_log = logging.getLogger("distributed")
    started = time.perf_counter()
    with ExitStack() as stack:
        stack.callback(dask_log.setLevel, dask_log.level)
        client = open_client(stack, scheduler, workers, resources={"mission": 1})
        if scheduler and not _mission_slots(client):
            raise MissionError("--scheduler", "", f"no worker of {scheduler} offers the resource mission: start "
                               "them with `dask worker ... --nthreads 1 --resources mission=1`")
        run.workers = len(client.scheduler_info()["workers"])
        if scheduler:
            client.run(resume_missions)
        run.startup_s = time.perf_counter() - started
        submitted = time.perf_counter()
        # At most as many runs submitted as the cluster has mission slots, the next one as one
        # finishes: Dask places resource-bound tasks on a worker when they are submitted and
        # does not move them, so submitting all at once left one worker idle while the other
        # flew the rest (measured: 59 s instead of 37 s for the CI campaign).
        queue = list(pending)
        futures: dict[Any, RunTask] = {}
        completed = as_completed()

        def submit_more() -> None:
            capacity = max(1, _mission_slots(client))
            while queue and sum(not f.done() for f in futures) < capacity:
                task = queue.pop(0)
                future = client.submit(fly_run, task, resources={"mission": 1}, pure=False,
                                       key=f"campaign-{task.run}-{time.time_ns()}")
                futures[future] = task
                completed.add(future)

        total, done = len(tasks), len(run.rows)
        try:
            submit_more()
            for future in completed:
                task = futures[future]
                if future.status == "finished":
                    row = future.result()
                else:  # (the worker died under it, or the task itself failed)
                    error = future.exception() if future.status == "error" else future.status
                    row = _row(task, status="failed", reason=f"lost on the cluster: {type(error).__name__}: {error}")
                run.rows[task.run] = row
                run.flown.append(task.run)
                done += 1
                if progress:
                    print(_progress_line(done, total, row), file=sys.stderr, flush=True)
                submit_more()
        except KeyboardInterrupt:
            run.interrupted = True
            _quiet_interrupted_logs()
            if not scheduler:
                client.run(_quiet_interrupted_logs)
            try:
                client.run(stop_missions)
                wait([f for f in futures if not f.done()], timeout=STOP_WAIT_S)
            except Exception:  # (a worker gone meanwhile: it took its runner with it)
                pass
            client.cancel(list(futures))
            if not scheduler:
                client.run(_quiet_dask_logs)
        run.run_s = time.perf_counter() - submitted
    return run


# --------------------------------------------------------------------------------------------
# The simulator beside the stack, and the outputs.


def ks_statistic(a: Sequence[float], b: Sequence[float]) -> float:
    """The two-sample Kolmogorov-Smirnov statistic: the largest gap between the two empirical
    distribution functions (0: the same sample, 1: apart)."""
    a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
    if not len(a) or not len(b):
        return float("nan")
    points = np.concatenate([a, b])
    gap = np.searchsorted(a, points, side="right") / len(a) - np.searchsorted(b, points, side="right") / len(b)
    return float(np.max(np.abs(gap)))


def _median(values: Sequence[Any]) -> float | None:
    values = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return float(np.median(values)) if values else None


def simulator_perturbation(entry: Entry, rows: Sequence[dict]) -> dict[str, Any]:
    """The perturbation of the entry's simulator distribution, each sigma the root sum of squares
    of two independent noises: the spec's ``perturb_starts`` (what the campaign did to the runs'
    starts, run by run) and the median over the entry's runs of what each run's own summary
    measured (``fidelity.perturbation``: what the stack did to the starts it was given).  Not the
    larger of the two: each run's measurement is taken against its own, already moved, starts,
    so the two add.  Returns both parts and the sum; without either, zero."""
    spec_sigma = entry.perturb_starts or Perturbation()
    measured = {"position_sigma_m": _median([r.get("fidelity_position_sigma_m") for r in rows]),
                "heading_sigma_rad": _median([r.get("fidelity_heading_sigma_rad") for r in rows])}
    used: dict[str, Any] = {}
    for key in ("position_sigma_m", "heading_sigma_rad"):
        used[key] = math.hypot(getattr(spec_sigma, key), measured[key] or 0.0)
    used["from_spec"] = spec_sigma.to_plain() if entry.perturb_starts else None
    used["measured_median"] = measured if any(v is not None for v in measured.values()) else None
    used["measured_runs"] = sum(r.get("fidelity_position_sigma_m") is not None for r in rows)
    return used


def as_simulated(mission: Mission, autopilot: str) -> Mission:
    """``mission`` as the simulator judges a run of it on ``autopilot`` when the run says nothing
    of its own dynamics: with the airframe's fitted steering lag
    (``gcs.mission_summary.FITTED_TAU_S``), else as it is."""
    tau_s = FITTED_TAU_S.get(autopilot)
    return mission if tau_s is None else with_overrides(mission, {"vehicles.steering_tau_s": tau_s})


def as_flown_reference(task: RunTask) -> Mission | None:
    """The mission a real-autopilot run is judged by, as its own summary built it: its starts as
    flown and its dynamics calibrated from its own flight log (``as_flown.mission_overrides``);
    None for our SITL or a run without one."""
    if task.autopilot == "kinematic":
        return None
    flown = read_json(Path(task.folder) / "summary.json").get("as_flown") or {}
    overrides = flown.get("mission_overrides")
    if not overrides:
        return None
    return with_overrides(mission_from_dict(yaml.safe_load(task.mission_yaml), task.run), overrides)


def same_starts_js(tasks: Sequence[RunTask]) -> list[float]:
    """The simulator's J on each run's own mission: its starts moved as the run's were, and on a
    real autopilot the run's as-flown reference (:func:`as_flown_reference`) where it has one."""
    from sitl.simulator import simulate

    missions = [as_flown_reference(t) or as_simulated(mission_from_dict(yaml.safe_load(t.mission_yaml), t.run),
                                                      t.autopilot) for t in tasks]
    return [float(r.J) for r in simulate(missions, record=False)] if missions else []


def pooled_as_flown_js(tasks: Sequence[RunTask], rows: Sequence[dict], samples: int, seed: int) -> np.ndarray | None:
    """A real-autopilot entry's simulator distribution: for each ok run, draws about its as-flown
    reference with the perturbation it measured (``samples`` in all, split evenly), pooled: each
    team starts where it hovered or loitered, and flies its own calibrated dynamics.  None when
    no run has a reference."""
    references = []
    for task, row in zip(tasks, rows):
        reference = as_flown_reference(task) if row["status"] == "ok" else None
        if reference is not None and row.get("fidelity_position_sigma_m") is not None:
            references.append((reference, row["fidelity_position_sigma_m"], row["fidelity_heading_sigma_rad"]))
    if not references:
        return None
    each = max(1, math.ceil(samples / len(references)))
    return np.concatenate([simulated_js(reference, position_sigma_m=position_m, heading_sigma_rad=heading_rad,
                                        samples=each, seed=seed + i)
                           for i, (reference, position_m, heading_rad) in enumerate(references)])


def entry_summary(entry: Entry, rows: Sequence[dict], sim_js: np.ndarray, perturbation: dict) -> dict[str, Any]:
    """The entry's figures: runs, completed, failed, the stack's and the simulator's J, overlap."""
    stack = np.array([r["J"] for r in rows if r["status"] == "ok" and isinstance(r.get("J"), (int, float))])
    sim_p5, sim_median, sim_p95 = (float(v) for v in np.percentile(sim_js, [5, 50, 95]))
    inside = int(np.sum((stack >= sim_p5) & (stack <= sim_p95))) if len(stack) else 0
    return {
        "entry": entry.name, "mission": str(entry.mission_file), "autopilot": entry.autopilot, "runs": entry.runs,
        "rows": len(rows), "completed": len(stack), "failed": sum(r["status"] in ("failed", "interrupted") for r in rows),
        "incomplete": sum(r["status"] == "incomplete" for r in rows),
        "stack_J": ({"p5": float(np.percentile(stack, 5)), "median": float(np.median(stack)),
                     "p95": float(np.percentile(stack, 95))} if len(stack) else None),
        "simulator_J": {"samples": len(sim_js), "p5": sim_p5, "median": sim_median, "p95": sim_p95},
        "simulator_perturbation": perturbation,
        "J_ratio_median": _median([r.get("J_ratio") for r in rows]),
        "inside_simulator_p5_p95": inside,
        "fraction_inside": inside / len(stack) if len(stack) else None,
        # each run against its own distribution (its summary's fidelity.J_within)
        "inside_own_spread": sum(r.get("fidelity_J_within") is True for r in rows if r["status"] == "ok"),
        "judged_by_own_spread": sum(r.get("fidelity_J_within") is not None for r in rows if r["status"] == "ok"),
        "ks_statistic": ks_statistic(stack, sim_js) if len(stack) else None,
    }


def draw_campaign(entries: Sequence[Entry], rows_of: dict[str, list[dict]], sims: dict[str, np.ndarray], title: str,
                  path: Path) -> None:
    """``campaign.png``: per entry, the simulator's J (violin and box) and the stack's runs
    (points, and a box when there are enough) side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 2.2 * len(entries) + 2), 5.5))
    rng = np.random.default_rng(0)
    labels = []
    for i, entry in enumerate(entries):
        sim = sims[entry.name]
        stack = [r["J"] for r in rows_of[entry.name] if r["status"] == "ok" and isinstance(r.get("J"), (int, float))]
        left, right = i - 0.2, i + 0.2
        if np.ptp(sim) > 0:
            body = ax.violinplot([sim], positions=[left], widths=0.35, showextrema=False)
            for part in body["bodies"]:
                part.set_facecolor("tab:blue")
                part.set_alpha(0.35)
        ax.boxplot([sim], positions=[left], widths=0.12, showfliers=False, manage_ticks=False)
        ax.plot(left + rng.uniform(-0.05, 0.05, len(sim)), sim, ".", color="tab:blue", alpha=0.3, ms=3,
                label="simulator, perturbed starts" if i == 0 else None)
        if len(stack) >= 5:
            ax.boxplot([stack], positions=[right], widths=0.12, showfliers=False, manage_ticks=False)
        ax.plot(right + rng.uniform(-0.05, 0.05, len(stack)), stack, "o", color="tab:red", alpha=0.8, ms=5,
                label="stack runs" if i == 0 else None)
        failed = len(rows_of[entry.name]) - len(stack)
        labels.append(f"{entry.name}\n{entry.autopilot}, {len(stack)} runs" + (f", {failed} not ok" if failed else ""))
    ax.set_xticks(range(len(entries)), labels, fontsize=8)
    ax.set_xlim(-0.7, len(entries) - 0.3)
    ax.set_ylabel("overall cost J (eq. 29)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(campaign: CampaignSpec, tasks: Sequence[RunTask], run: CampaignRun, out_dir: Path,
                  wall_s: float) -> dict[str, Any]:
    """results.csv (and .parquet), the simulator's distributions, campaign.png and
    campaign.json; returns campaign.json's content."""
    out_dir.mkdir(parents=True, exist_ok=True)
    flown = [t for t in tasks if t.run in run.rows]
    rows = [run.rows[t.run] for t in flown]
    for row, sim in zip(rows, same_starts_js(flown)):  # (the simulator on each run's own starts)
        j = row.get("J") if row["status"] == "ok" else None
        row.update(J_sim=sim, J_ratio=j / sim if isinstance(j, (int, float)) and sim else None)
    files = ["results.csv"]
    write_csv(rows, COLUMNS, out_dir / "results.csv")
    if rows and write_parquet(rows, COLUMNS, out_dir / "results.parquet"):
        files.append("results.parquet")
    rows_of = {e.name: [r for r in rows if r["entry"] == e.name] for e in campaign.entries}
    sims, entries = {}, []
    for entry in campaign.entries:
        perturbation = simulator_perturbation(entry, rows_of[entry.name])
        entry_tasks = [t for t in flown if t.entry == entry.name]
        pooled = None if entry.autopilot == "kinematic" else pooled_as_flown_js(
            entry_tasks, rows_of[entry.name], campaign.simulator_samples, campaign.simulator_seed)
        if pooled is not None:
            perturbation["reference"] = "each run's mission as flown (its starts, its calibrated dynamics), its own perturbation"
            sims[entry.name] = pooled
        else:
            perturbation["reference"] = "the mission file"
            perturbation["steering_tau_s"] = as_simulated(entry.mission, entry.autopilot).vehicles.steering_tau_s
            sims[entry.name] = simulated_js(as_simulated(entry.mission, entry.autopilot),
                                            position_sigma_m=perturbation["position_sigma_m"],
                                            heading_sigma_rad=perturbation["heading_sigma_rad"],
                                            samples=campaign.simulator_samples, seed=campaign.simulator_seed)
        entries.append(entry_summary(entry, rows_of[entry.name], sims[entry.name], perturbation))
    done = "" if len(rows) == len(tasks) else f" ({len(rows)} of {len(tasks)} runs)"
    draw_campaign(campaign.entries, rows_of, sims, f"campaign {campaign.name}: the stack beside the simulator{done}",
                  out_dir / "campaign.png")
    files += ["campaign.png", "campaign.json"]
    summary = {
        "name": campaign.name, "spec": campaign.source, "resolved_spec": campaign.to_plain(),
        "runs": len(tasks), "rows": len(rows), "flown_now": len(run.flown), "reused": len(run.reused),
        "flown_runs": run.flown, "ok": sum(r["status"] == "ok" for r in rows),
        "not_ok": sum(r["status"] != "ok" for r in rows), "interrupted": run.interrupted,
        "completed": len(rows) == len(tasks) and not run.interrupted,
        "workers": run.workers, "workers_used": sorted({f"{r['host']}/{r['worker']}" for r in rows
                                                        if r["run"] in run.flown and r.get("worker") is not None}),
        "startup_s": run.startup_s, "run_s": run.run_s, "wall_s": wall_s,
        "overlap": "fraction_inside: the share of the stack's ok runs whose J is within the simulator's 5-95 % "
                   "range; ks_statistic: the two-sample Kolmogorov-Smirnov statistic between the two samples of J",
        "entries": entries, "files": files,
    }
    (out_dir / "campaign.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary


def _number(value: Any, fmt: str = "{:.3f}") -> str:
    return fmt.format(value) if isinstance(value, (int, float)) else "-"


def format_summary(summary: dict, out_dir: Path) -> str:
    """The table printed at the end."""
    lines = [f"campaign {summary['name']}: {summary['rows']} of {summary['runs']} runs ({summary['flown_now']} flown "
             f"now, {summary['reused']} kept from before), {summary['ok']} ok, {summary['not_ok']} not, in "
             f"{summary['wall_s']:.1f} s on {summary['workers'] or 'no'} workers"
             + (" (interrupted)" if summary["interrupted"] else "")]
    header = f"  {'entry':<20} {'autopilot':<16} {'ok':>5} {'stack J median':>14} {'simulator p5..p95':>20} " \
             f"{'inside':>7} {'own':>7} {'KS':>5} {'stack/sim':>9}"
    lines.append(header)
    for e in summary["entries"]:
        stack, sim = e["stack_J"] or {}, e["simulator_J"]
        lines.append(f"  {e['entry']:<20} {e['autopilot']:<16} {e['completed']:>2}/{e['runs']:<2} "
                     f"{_number(stack.get('median')):>14} {_number(sim['p5']) + '..' + _number(sim['p95']):>20} "
                     f"{e['inside_simulator_p5_p95']:>3}/{e['completed']:<3} "
                     f"{e.get('inside_own_spread', 0):>3}/{e.get('judged_by_own_spread', 0):<3} "
                     f"{_number(e['ks_statistic'], '{:.2f}'):>5} "
                     f"{_number(e['J_ratio_median'], '{:.4f}'):>9}")
    lines.append("  (inside: ok runs within the simulator's 5-95 % range; own: runs within their own summary's range "
                 "(fidelity.J_within: each judged by its own measured perturbation, a real autopilot by its calibrated "
                 "simulator as flown); KS: Kolmogorov-Smirnov statistic of the two samples; stack/sim: median of each "
                 "run's J over the simulator's on that run's starts)")
    lines.append(f"  written to {out_dir}/: {', '.join(summary['files'])} and runs/")
    return "\n".join(lines)


def campaign_command(spec_path: str, *, out: str | None = None, scheduler: str | None = None,
                     workers: int | None = None, dry_run: bool = False, progress: bool = True) -> int:
    """``swarmtrack campaign``: validate, fly what is missing, write, print; the exit status (0
    every run ok, 1 some not; Ctrl-C writes what finished and re-raises ``KeyboardInterrupt``)."""
    started = time.perf_counter()
    campaign = load_campaign(spec_path)
    out_dir = Path(out) if out else Path("logs") / f"campaign-{campaign.name}"
    tasks = plan_runs(campaign, out_dir)
    if dry_run:
        kept = sum(finished_row(t) is not None for t in tasks)
        print(f"campaign {campaign.name}: {len(tasks)} runs in {len(campaign.entries)} entries, {kept} already "
              f"in {out_dir}/runs/; {', '.join(f'{e.name} x{e.runs} ({e.autopilot})' for e in campaign.entries)}")
        return 0
    run = run_campaign(tasks, scheduler=scheduler, workers=workers, progress=progress)
    summary = write_outputs(campaign, tasks, run, out_dir, time.perf_counter() - started)
    print(format_summary(summary, out_dir), flush=True)
    if run.interrupted:
        raise KeyboardInterrupt
    if summary["not_ok"]:
        for row in (run.rows[t.run] for t in tasks if t.run in run.rows):
            if row["status"] != "ok":
                print(f"swarmtrack: {row['run']}: {row['status']}: {row['reason']} (see {row_folder(out_dir, row)})",
                      file=sys.stderr)
        return 1
    return 0


def row_folder(out_dir: Path, row: dict) -> Path:
    return out_dir / "runs" / row["run"]

