"""Parameter sweeps: a grid or a random sample over any mission keys, flown on a Dask cluster.

``swarmtrack sweep SPEC.yaml`` reads a spec file, expands it to a list of missions (every one
validated before anything runs), groups them into vectorised batches, flies the batches as Dask
tasks (a local cluster with one worker process per core, or a running scheduler), and writes a
table of J per mission, a figure and the resolved spec.

Spec file (YAML; every key but ``mission`` optional, at least one of grid, random, seeds)::

    name: delay-tau                    # free text (default: the spec file's name)
    mission: ../paper/beacon-periodic.yaml   # the base mission, relative to this spec file
    overrides:                         # keys set in every mission of the sweep
      duration_s: 100.0
      N: 3
    grid:                              # every combination of these values (last key fastest)
      comms.delay_s: [0.0, 0.5, 1.0]
      vehicles.steering_tau_s: [0.0, 1.0, 2.0]
    random:                            # `samples` draws, the same draws at every grid point
      control.K: {uniform: [0.1, 1.0]} # uniform in [lo, hi)
      control.estimator: {choice: [hold, predict]}
    samples: 16                        # number of random draws (required with random)
    sample_seed: 0                     # seed of the random draws (not of the missions)
    seeds: 4                           # fly every point with mission seeds s, s+1, s+2, s+3
                                       # (s: the base mission's seed), or a list: [0, 7, 42]
    batch_missions: 64                 # at most this many missions per task (default: auto)

A key is a dotted mission key (``comms.delay_s``, ``control.law``, ``target.speed_m_s`` ...; the
reference is ``vehicle_agent.mission``), or ``N``, the team size: ``N: 5`` sets
``vehicles.initial: {random: {count: 5, within_m: W}}`` (W from the base mission's random starts,
else the schema's 5 m), so each mission starts from random states drawn from its seed.  The
mission ``seed`` also draws message loss and jitter; with listed starts and a lossless network
it changes nothing.

The sweep is grid points x samples x seeds, in that order (seeds fastest); mission *i* of that
list is row *i* of ``results.csv``.  Missions with equal ``dt_s``, duration, team size and
radio (or none) share vectorised batches (:func:`sitl.simulator.batch_key`); a group is split evenly over the
workers (at most :data:`MAX_AUTO_BATCH` missions a batch) unless ``batch_missions`` says
otherwise.  The simulator's per-mission random streams make every J independent of how the
missions were batched.

Every problem with the spec is a one-line :class:`~vehicle_agent.mission.MissionError` naming
the spec file and the key (``sweep.yaml: grid.comms.dealy_s: unknown key; did you mean
'delay_s'?``), raised before anything runs.
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import os
import signal
import sys
import textwrap
import threading
import time
import zlib
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, NamedTuple, Sequence

import numpy as np
import yaml

from gcs.progress import Progress
from sitl.simulator import MissionResult, batch_key, simulate
from vehicle_agent.mission import (
    MissionError,
    Mission,
    RandomInitial,
    describe,
    integer,
    load_mission,
    number,
    read_yaml,
    section,
    spec,
    text,
    with_overrides,
)

TEAM_SIZE_KEY = "N"
MAX_AUTO_BATCH = 256  # missions; the simulator's throughput levels off about there
RESULT_COLUMNS = ("J", "J_centroid", "J_vehicles", "messages_sent", "messages_delivered", "messages_lost",
                  "messages_stale")


SWEEP_DESCRIPTION = textwrap.fill(
    "Expand SPEC.yaml (a base mission, and a grid and/or random sample over any mission keys: comms.delay_s, "
    "vehicles.steering_tau_s, comms.loss, control.K, N for the team size, seeds ...; the format is the docstring of "
    "gcs/sweep.py and missions/sweeps/ has an example), validate every mission, fly them in vectorised batches as "
    "Dask tasks and write results.csv (one row per mission: swept keys, seed, J, its terms, message counts), "
    "results.parquet when pyarrow is installed, heatmap.png (mean J over the first two keys), the resolved spec.yaml "
    "and mission.yaml, and summary.json. Ctrl-C writes what finished and exits 130.", width=88)
SPEC_EXAMPLE = """example spec (paths relative to it; every key but mission optional):
  mission: ../paper/beacon-periodic.yaml
  overrides: {duration_s: 100.0, N: 3}           # set in every mission
  grid:                                          # every combination
    comms.delay_s: [0.0, 0.5, 1.0]
    vehicles.steering_tau_s: [0.0, 1.0]
  random: {control.K: {uniform: [0.1, 1.0]}, control.estimator: {choice: [hold, predict]}}
  samples: 8                                     # random draws per grid point
  sample_seed: 0
  seeds: 4                                       # mission seeds s .. s+3, or a list [0, 7]
"""

# --------------------------------------------------------------------------------------------
# The spec file.


@dataclass(frozen=True)
class Distribution:
    """One random key: ``uniform`` over ``[lo, hi)`` (``values = (lo, hi)``) or a ``choice``."""

    kind: str
    values: tuple

    def draw(self, seed: int, key: str, count: int) -> list:
        """``count`` draws for ``key`` from ``seed``: each key has its own stream (named by the
        key's CRC-32), so adding, removing or reordering keys leaves the others' draws alone."""
        rng = np.random.default_rng([seed, zlib.crc32(key.encode())])
        if self.kind == "uniform":
            return rng.uniform(self.values[0], self.values[1], size=count).tolist()
        return [self.values[i] for i in rng.integers(len(self.values), size=count)]

    def to_plain(self) -> dict:
        return {self.kind: list(self.values)}


def _key_mapping(value: Any, source: str, key: str) -> dict[str, Any]:
    if not isinstance(value, dict) or not value:
        raise MissionError(source, key, f"must be a non-empty mapping of mission keys, got {describe(value)}")
    for name in value:
        if not isinstance(name, str) or not name:
            raise MissionError(source, key, f"keys must be dotted mission keys, got {describe(name)}")
    return dict(value)


def _grid(value: Any, source: str, key: str) -> dict[str, list]:
    grid = _key_mapping(value, source, key)
    for name, values in grid.items():
        if not isinstance(values, list) or not values:
            raise MissionError(source, f"{key}.{name}", f"must be a non-empty list of values, got {describe(values)}")
    return grid


def _random(value: Any, source: str, key: str) -> dict[str, Distribution]:
    keys = _key_mapping(value, source, key)
    return {name: _distribution(draw, source, f"{key}.{name}") for name, draw in keys.items()}


def _distribution(value: Any, source: str, key: str) -> Distribution:
    if not (isinstance(value, dict) and len(value) == 1 and next(iter(value)) in ("uniform", "choice")):
        raise MissionError(source, key,
                           f"must be {{uniform: [lo, hi]}} or {{choice: [a, b, ...]}}, got {describe(value)}")
    kind, values = next(iter(value.items()))
    if kind == "choice":
        if not isinstance(values, list) or not values:
            raise MissionError(source, f"{key}.choice", f"must be a non-empty list, got {describe(values)}")
        return Distribution("choice", tuple(values))
    if not isinstance(values, list) or len(values) != 2:
        raise MissionError(source, f"{key}.uniform", f"must be [lo, hi], got {describe(values)}")
    lo, hi = (number()(v, source, f"{key}.uniform[{i}]") for i, v in enumerate(values))
    if not lo < hi:
        raise MissionError(source, f"{key}.uniform", f"needs lo < hi, got [{lo:g}, {hi:g}]")
    return Distribution("uniform", (lo, hi))


def _seeds(value: Any, source: str, key: str) -> int | tuple[int, ...]:
    """``K`` (repeats, resolved against the base seed) or an explicit list of seeds."""
    if isinstance(value, list):
        if not value:
            raise MissionError(source, key, "must list at least one seed")
        return tuple(integer(0)(v, source, f"{key}[{i}]") for i, v in enumerate(value))
    return integer(1)(value, source, key)


@dataclass(frozen=True)
class _SpecFile:
    """The spec file's keys, as written (see the module docstring)."""

    mission: str = spec(text, doc="base mission file, relative to the spec file")
    name: str = spec(text, "", "free text, names the output folder")
    overrides: dict | None = spec(_key_mapping, None, "keys set in every mission")
    grid: dict | None = spec(_grid, None, "key: [values], every combination")
    random: dict | None = spec(_random, None, "key: {uniform: [lo, hi]} | {choice: [...]}")
    samples: int = spec(integer(1), 0, "number of random draws")
    sample_seed: int = spec(integer(0), 0, "seed of the random draws")
    seeds: int | tuple | None = spec(_seeds, None, "repeats with successive mission seeds, or a list")
    batch_missions: int = spec(integer(1), 0, "at most this many missions per task; 0 = auto")


@dataclass(frozen=True)
class SweepSpec:
    """A validated spec: the base mission (overrides applied) and what varies."""

    source: str  # the spec file
    name: str
    base: Mission  # the base mission file with ``overrides`` applied
    overrides: dict[str, Any]
    grid: dict[str, list]
    random: dict[str, Distribution]
    samples: int
    sample_seed: int
    seeds: tuple[int, ...] | None  # None: each mission keeps its own seed
    batch_missions: int  # 0 = auto
    within_m: float | None = field(default=None, repr=False)  # random-start disc of the base file

    @property
    def keys(self) -> list[str]:
        """The swept keys: grid keys, then random keys."""
        return [*self.grid, *self.random]

    def shape(self) -> str:
        """``"6 x 5 grid x 16 samples x 4 seeds"``."""
        parts = []
        if self.grid:
            parts.append(" x ".join(str(len(v)) for v in self.grid.values()) + " grid")
        if self.random:
            parts.append(f"{self.samples} samples")
        if self.seeds:
            parts.append(f"{len(self.seeds)} seeds")
        return " x ".join(parts)

    def to_plain(self, mission_file: str) -> dict[str, Any]:
        """The resolved spec (seeds listed), loadable again with ``mission_file`` as its base."""
        plain: dict[str, Any] = {"name": self.name, "mission": mission_file}
        if self.overrides:
            plain["overrides"] = self.overrides
        if self.grid:
            plain["grid"] = self.grid
        if self.random:
            plain["random"] = {k: d.to_plain() for k, d in self.random.items()}
            plain.update(samples=self.samples, sample_seed=self.sample_seed)
        if self.seeds:
            plain["seeds"] = list(self.seeds)
        if self.batch_missions:
            plain["batch_missions"] = self.batch_missions
        return plain


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file (the base mission and overrides included)."""
    path = Path(path)
    source = str(path)
    raw: _SpecFile = section(_SpecFile)(read_yaml(path), source, "")
    grid, random = raw.grid or {}, raw.random or {}
    overrides = raw.overrides or {}
    if random and not raw.samples:
        raise MissionError(source, "samples", "is required with random: how many draws?")
    if raw.samples and not random:
        raise MissionError(source, "samples", "needs random: keys to draw")
    if not (grid or random or raw.seeds):
        raise MissionError(source, "", "nothing to sweep: give grid, random or seeds")
    _check_keys_distinct(source, overrides, grid, random, raw.seeds)

    mission_path = path.parent / raw.mission
    if not mission_path.is_file():
        raise MissionError(source, "mission", f"no such file {str(mission_path)!r}")
    base_file = load_mission(mission_path)
    within_m = base_file.vehicles.initial.within_m if isinstance(base_file.vehicles.initial, RandomInitial) else None
    assignments = [Assignment(key, value, f"overrides.{key}", f"overrides.{key}") for key, value in overrides.items()]
    base = _mission(source, base_file, assignments, within_m, "the overrides")
    seeds = raw.seeds
    if isinstance(seeds, int):
        seeds = tuple(range(base.seed, base.seed + seeds))
    return SweepSpec(source=source, name=raw.name or path.stem, base=base, overrides=overrides, grid=grid,
                     random=random, samples=raw.samples, sample_seed=raw.sample_seed, seeds=seeds,
                     batch_missions=raw.batch_missions, within_m=within_m)


def _check_keys_distinct(source: str, overrides: dict, grid: dict, random: dict, seeds: Any) -> None:
    """No key set twice, and none inside another (``comms`` would replace ``comms.delay_s``)."""
    placed: dict[str, str] = {}  # mission key -> where the spec sets it
    for section_name, keys in (("overrides", overrides), ("grid", grid), ("random", random)):
        for key in keys:
            where = f"{section_name}.{key}"
            target = _target_key(key)
            for other_target, other_where in placed.items():
                if target == other_target or target.startswith(other_target + ".") \
                        or other_target.startswith(target + "."):
                    raise MissionError(source, where, f"overlaps {other_where}: set each mission key in one place")
            placed[target] = where
    if seeds is not None and "seed" in placed:
        raise MissionError(source, "seeds", f"cannot be combined with {placed['seed']}")


def _target_key(key: str) -> str:
    """The mission key that a spec key sets (``N`` sets ``vehicles.initial``)."""
    return "vehicles.initial" if key == TEAM_SIZE_KEY else key


class Assignment(NamedTuple):
    """One key set to one value, and where the spec says so (for error messages): ``where``
    names the value (``grid.comms.delay_s[2]``), ``key_where`` the key (``grid.comms.delay_s``)."""

    key: str
    value: Any
    where: str
    key_where: str


def _mission_overrides(assignments: Sequence[Assignment], within_m: float | None) -> dict[str, Any]:
    overrides = {}
    for key, value, _, _ in assignments:
        if key == TEAM_SIZE_KEY:
            value = {"random": {"count": value} if within_m is None else {"count": value, "within_m": within_m}}
        overrides[_target_key(key)] = value
    return overrides


def _mission(source: str, base: Mission, assignments: Sequence[Assignment], within_m: float | None,
             label: str) -> Mission:
    """``base`` with ``assignments`` applied and validated.

    A problem names the spec file and the place in the spec that caused it: the key (an unknown
    key) or the value of the one assignment that is wrong by itself, or else ``label`` (a
    combination of values that the mission rules refuse).
    """
    try:
        return with_overrides(base, _mission_overrides(assignments, within_m))
    except MissionError as error:
        combined = error
    for assignment in assignments:
        target = _target_key(assignment.key)
        try:
            with_overrides(base, _mission_overrides([assignment], within_m))
        except MissionError as error:
            related = error.key == target or target.startswith(error.key + ".") \
                or error.key.startswith((target + ".", target + "["))
            if related:
                problem = error.problem if error.key == target else f"{error.key}: {error.problem}"
                where = assignment.key_where if error.problem.startswith("unknown key") else assignment.where
                raise MissionError(source, where, problem) from None
    raise MissionError(source, label, f"{combined.key}: {combined.problem}" if combined.key else combined.problem)


# --------------------------------------------------------------------------------------------
# Expansion and batches.


@dataclass(frozen=True)
class SweepPoint:
    """Mission ``index`` of the sweep: its swept values (``values[key]``, plus ``"seed"``)."""

    index: int
    values: dict[str, Any]
    mission: Mission


def expand(sweep: SweepSpec) -> list[SweepPoint]:
    """Every mission of the sweep, validated: grid points x samples x seeds (seeds fastest)."""
    grid_axes = [[Assignment(key, value, f"grid.{key}[{i}]", f"grid.{key}") for i, value in enumerate(values)]
                 for key, values in sweep.grid.items()]
    draws = [d.draw(sweep.sample_seed, key, sweep.samples) for key, d in sweep.random.items()]
    samples = [tuple(Assignment(key, column[j], f"random.{key} (sample {j})", f"random.{key}")
                     for key, column in zip(sweep.random, draws))
               for j in range(sweep.samples)] or [()]
    seeds = [(Assignment("seed", seed, "seeds", "seeds"),) for seed in sweep.seeds] if sweep.seeds else [()]
    points = []
    for index, parts in enumerate(itertools.product(itertools.product(*grid_axes), samples, seeds)):
        assignments = [a for part in parts for a in part]
        values = {a.key: a.value for a in assignments}
        label = "mission {} ({})".format(index, ", ".join(f"{k}={describe(v)}" for k, v in values.items()))
        mission = _mission(sweep.source, sweep.base, assignments, sweep.within_m, label)
        points.append(SweepPoint(index, {**values, "seed": mission.seed}, mission))
    return points


def plan_batches(missions: Sequence[Mission], workers: int, batch_missions: int = 0) -> list[list[int]]:
    """Indices of ``missions`` in batches: one vectorised group per batch, each group split
    into ``batch_missions``-sized batches, or (0) evenly over ``workers``, at most
    :data:`MAX_AUTO_BATCH` a batch."""
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, mission in enumerate(missions):
        groups[batch_key(mission)].append(i)
    batches = []
    for indices in groups.values():
        size = batch_missions or min(MAX_AUTO_BATCH, math.ceil(len(indices) / max(1, workers)))
        batches += [indices[k:k + size] for k in range(0, len(indices), size)]
    return batches


def outcome(result: MissionResult) -> dict[str, float | int]:
    """One mission's row of results: J and its terms, message counts (:data:`RESULT_COLUMNS`)."""
    row: dict[str, float | int] = {"J": result.J, "J_centroid": result.J_centroid, "J_vehicles": result.J_vehicles}
    row.update({f"messages_{name}": count for name, count in result.messages.items()})
    return row


def fly_batch(missions: Sequence[Mission]) -> list[dict[str, float | int]]:
    """A Dask task: fly one batch in-process, no trajectories; one :func:`outcome` per mission.
    One thread: the cluster already runs a worker per core."""
    return [outcome(result) for result in simulate(missions, record=False, threads=1)]


# --------------------------------------------------------------------------------------------
# Running on Dask.


def local_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@dataclass
class SweepRun:
    """What came back: ``outcomes[index]`` for each finished mission, and the timings (s)."""

    outcomes: dict[int, dict] = field(default_factory=dict)
    workers: int = 0
    batches: int = 0
    startup_s: float = 0.0  # cluster start or connection
    run_s: float = 0.0  # first submission to last result
    interrupted: bool = False
    error: str | None = None

    @property
    def missions_per_s(self) -> float:
        return len(self.outcomes) / self.run_s if self.run_s > 0 else 0.0


def _quiet_dask_logs() -> None:
    """Only Dask's errors from now on, in this process (also run on each local worker)."""
    logging.getLogger("distributed").setLevel(logging.ERROR)


def _quiet_interrupted_logs() -> None:
    """After Ctrl-C: Dask's errors only, and none of the event loops' tracebacks of callbacks
    that fail as the cluster closes under cancelled tasks (tornado's "Exception in callback",
    asyncio's): the user asked for that stop.  One fresh-clone run of the suite (issue 25) printed
    such a traceback from tornado's IOLoop._run_callback after the sweep's Ctrl-C; 27 tries since
    did not bring it back."""
    _quiet_dask_logs()
    for name in ("tornado.application", "tornado.general", "asyncio"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored meanwhile (main thread only): processes started here keep ignoring it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def open_client(stack: ExitStack, scheduler: str | None, workers: int | None, resources: dict | None = None) -> Any:
    """A Dask client, closed with ``stack``: on ``scheduler`` (a one-line error when it cannot
    be reached), or on a local cluster of ``workers`` processes (default: every core), one thread
    and ``resources`` each, that ignore SIGINT (Ctrl-C is this process's to handle)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return stack.enter_context(Client(scheduler, timeout=10))
        except (OSError, TimeoutError, ValueError) as error:
            raise MissionError("--scheduler", "", f"cannot connect to {scheduler!r}: {error}") from None
    with _sigint_ignored():  # the workers inherit it: Ctrl-C is the parent's to handle
        cluster = stack.enter_context(LocalCluster(n_workers=workers or local_cores(), threads_per_worker=1,
                                                   processes=True, dashboard_address=None, resources=resources))
    return stack.enter_context(Client(cluster))


def run_points(points: Sequence[SweepPoint], *, scheduler: str | None = None, workers: int | None = None,
               batch_missions: int = 0, progress: bool = True) -> SweepRun:
    """Fly ``points`` as Dask tasks: on ``Client(scheduler)``, or on a local cluster of
    ``workers`` processes (default: every core) with one thread each, closed at the end.

    Ctrl-C cancels what is pending and returns what finished (``interrupted``); a task that
    raises cancels the rest and returns what finished with ``error`` set.
    """
    from distributed import as_completed

    run = SweepRun()
    missions = [p.mission for p in points]
    dask_log = logging.getLogger("distributed")
    started = time.perf_counter()
    with ExitStack() as stack:
        stack.callback(dask_log.setLevel, dask_log.level)  # last out: after the cluster closed
        client = open_client(stack, scheduler, workers)
        run.workers = len(client.scheduler_info()["workers"])
        run.startup_s = time.perf_counter() - started
        batches = plan_batches(missions, run.workers, batch_missions)
        run.batches = len(batches)
        bar = stack.enter_context(Progress(len(missions), "sweep", "missions", enabled=progress))
        submitted = time.perf_counter()
        futures = {client.submit(fly_batch, [missions[i] for i in batch], pure=False): batch for batch in batches}
        try:
            for future in as_completed(futures):
                batch = futures[future]
                if future.status != "finished":
                    error = future.exception() if future.status == "error" else future.status
                    run.error = (f"a batch of {len(batch)} missions (first: {batch[0]}) failed on the cluster: "
                                 f"{type(error).__name__}: {error}")
                    break
                run.outcomes.update(zip(batch, future.result()))
                bar.update(len(batch))
        except KeyboardInterrupt:
            run.interrupted = True
        run.run_s = time.perf_counter() - submitted
        if run.interrupted or run.error:
            # Tasks cancelled and busy local workers killed at close: what was asked, not news.
            quiet = _quiet_interrupted_logs if run.interrupted else _quiet_dask_logs
            if not scheduler:
                client.run(quiet)
            quiet()
            client.cancel(list(futures))
    return run


# --------------------------------------------------------------------------------------------
# Outputs.


def _cell(value: Any) -> Any:
    """A table cell: scalars as they are, lists and mappings as JSON text."""
    return json.dumps(value) if isinstance(value, (list, tuple, dict)) else value


def table(points: Sequence[SweepPoint], run: SweepRun, keys: Sequence[str]) -> list[dict[str, Any]]:
    """One row per finished mission, in sweep order: index, swept keys, seed, results."""
    columns = ["index", *keys, *(["seed"] if "seed" not in keys else [])]
    rows = []
    for point in points:
        if point.index in run.outcomes:
            given = {"index": point.index, **point.values}
            rows.append({**{c: _cell(given[c]) for c in columns}, **run.outcomes[point.index]})
    return rows


def write_csv(rows: Sequence[dict], columns: Sequence[str], path: Path) -> None:
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=list(columns))
        writer.writeheader()
        writer.writerows(rows)


def write_parquet(rows: Sequence[dict], columns: Sequence[str], path: Path) -> bool:
    """Write the table as Parquet if pyarrow is installed (the ``parquet`` extra); say whether.
    None is a null (the CSV's empty cell)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    data = {}
    for column in columns:
        values = [row[column] for row in rows]
        given = [v for v in values if v is not None]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in given) and \
                len({type(v) for v in given}) > 1:
            values = [None if v is None else str(v) for v in values]  # a column of mixed kinds: text, as in the CSV
        data[column] = values
    pq.write_table(pa.table(data), path)
    return True


def _levels(values: Sequence[Any]) -> list[str]:
    """Distinct values as labels, in order of first appearance."""
    return list(dict.fromkeys(str(v) for v in values))


def draw_figure(rows: Sequence[dict], keys: Sequence[str], continuous: set[str], title: str, path: Path) -> None:
    """``heatmap.png``: mean J over the first two swept keys (cells: every other key and seed
    averaged), a scatter coloured by J where a key is drawn from a uniform range, or, with one
    key, J against it (mean line over the missions' points)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    J = np.array([row["J"] for row in rows])
    spread = J.min() > 0 and J.max() / J.min() > 10
    norm = matplotlib.colors.LogNorm() if spread else matplotlib.colors.Normalize()
    axes_keys = list(keys[:2]) or ["seed"]

    def position(key: str) -> tuple[np.ndarray, list[str] | None]:
        values = [row[key] for row in rows]
        if key in continuous:
            return np.array(values, dtype=float), None
        labels = _levels(values)
        return np.array([labels.index(str(v)) for v in values]), labels

    fig, ax = plt.subplots(figsize=(8, 6))
    x, x_labels = position(axes_keys[0])
    if len(axes_keys) == 1:
        ax.plot(x, J, "o", color="tab:blue", alpha=0.4, label="missions")
        if x_labels is not None:
            means = [J[x == i].mean() for i in range(len(x_labels))]
            ax.plot(range(len(x_labels)), means, "-o", color="tab:red", label="mean J")
        ax.set_ylabel("overall cost J")
        ax.set_yscale("log" if spread else "linear")
        ax.legend(fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
    else:
        y, y_labels = position(axes_keys[1])
        if x_labels is not None and y_labels is not None:
            total = np.zeros((len(y_labels), len(x_labels)))
            count = np.zeros_like(total)
            np.add.at(total, (y, x), J)
            np.add.at(count, (y, x), 1)
            mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
            image = ax.imshow(mean, origin="lower", aspect="auto", norm=norm, cmap="viridis")
            if mean.size <= 144:
                for (i, j), value in np.ndenumerate(mean):
                    ink = "k" if image.norm(value) > 0.6 else "w"
                    ax.text(j, i, f"{value:.3g}", ha="center", va="center", fontsize=7, color=ink)
            label = f"mean J ({int(count.max())} missions a cell)" if count.min() == count.max() else "mean J"
        else:
            image = ax.scatter(x, y, c=J, norm=norm, cmap="viridis", s=25)
            label = "J"
        fig.colorbar(image, ax=ax, label=label)
        if y_labels is not None:
            ax.set_yticks(range(len(y_labels)), y_labels)
        ax.set_ylabel(axes_keys[1])
    if x_labels is not None:
        ax.set_xticks(range(len(x_labels)), x_labels)
    ax.set_xlabel(axes_keys[0])
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(sweep: SweepSpec, points: Sequence[SweepPoint], run: SweepRun, out_dir: Path) -> dict[str, Any]:
    """Write results.csv (and .parquet), heatmap.png, spec.yaml, mission.yaml and summary.json
    to ``out_dir``; return the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = table(points, run, sweep.keys)
    columns = list(rows[0]) if rows else ["index", *sweep.keys, "seed", *RESULT_COLUMNS]
    files = ["results.csv"]
    write_csv(rows, columns, out_dir / "results.csv")
    if rows and write_parquet(rows, columns, out_dir / "results.parquet"):
        files.append("results.parquet")
    if rows:
        continuous = {k for k, d in sweep.random.items() if d.kind == "uniform"}
        done = "" if len(rows) == len(points) else f", {len(rows)} of {len(points)} missions"
        draw_figure(rows, sweep.keys, continuous, f"sweep {sweep.name}: {sweep.shape()}{done}", out_dir / "heatmap.png")
        files.append("heatmap.png")
    (out_dir / "mission.yaml").write_text(yaml.safe_dump(sweep.base.to_dict(), sort_keys=False), encoding="utf-8")
    (out_dir / "spec.yaml").write_text(yaml.safe_dump(sweep.to_plain("mission.yaml"), sort_keys=False),
                                       encoding="utf-8")
    J = [row["J"] for row in rows]
    summary = {
        "name": sweep.name,
        "spec": sweep.source,
        "missions": len(points),
        "finished": len(rows),
        "completed": len(rows) == len(points),
        "interrupted": run.interrupted,
        "error": run.error,
        "keys": sweep.keys,
        "shape": sweep.shape(),
        "workers": run.workers,
        "batches": run.batches,
        "startup_s": run.startup_s,
        "run_s": run.run_s,
        "missions_per_s": run.missions_per_s,
        "J": {"min": min(J), "median": float(np.median(J)), "max": max(J)} if J else None,
        "files": files + ["spec.yaml", "mission.yaml", "summary.json"],
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary


def format_summary(summary: dict, out_dir: Path) -> str:
    """The lines printed at the end of a sweep."""
    state = "" if summary["completed"] else f", {summary['finished']} finished,"
    lines = [
        f"sweep {summary['name']}: {summary['missions']} missions ({summary['shape']}){state} in "
        f"{summary['run_s']:.1f} s on {summary['workers']} workers, {summary['batches']} batches: "
        f"{summary['missions_per_s']:.1f} missions/s (start-up {summary['startup_s']:.1f} s)",
    ]
    if summary["J"]:
        lines.append("  J: min {min:.4g}, median {median:.4g}, max {max:.4g}".format(**summary["J"]))
    lines.append(f"  written to {out_dir}/: {', '.join(summary['files'])}")
    return "\n".join(lines)


def _draws_from_seed(mission: Mission) -> bool:
    """Whether the mission's seed changes anything: random starts, message loss or jitter."""
    return isinstance(mission.vehicles.initial, RandomInitial) or mission.comms.loss > 0 or mission.comms.jitter_s > 0


def sweep_command(spec_path: str, *, out: str | None = None, scheduler: str | None = None,
                  workers: int | None = None, batch_missions: int | None = None, dry_run: bool = False,
                  progress: bool = True) -> int:
    """``swarmtrack sweep``: validate, expand, run, write, print; the exit status.

    A spec error raises :class:`MissionError` before anything runs; Ctrl-C writes what finished
    and re-raises ``KeyboardInterrupt``; a failed batch writes what finished and returns 1.
    """
    sweep = load_spec(spec_path)
    points = expand(sweep)
    batch = batch_missions or sweep.batch_missions
    if dry_run:
        count = len(plan_batches([p.mission for p in points], workers or local_cores(), batch))
        print(f"sweep {sweep.name}: {len(points)} missions ({sweep.shape()}) in {count} batches "
              f"for {workers or local_cores()} workers; keys: {', '.join(sweep.keys) or 'seed'}")
        return 0
    if sweep.seeds and len(sweep.seeds) > 1 and not any(_draws_from_seed(p.mission) for p in points):
        print("swarmtrack: note: the seeds change nothing here (listed starts, no loss, no jitter); "
              "sweep or set N for random starts", file=sys.stderr)
    out_dir = Path(out) if out else Path("logs") / f"sweep-{sweep.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    run = run_points(points, scheduler=scheduler, workers=workers, batch_missions=batch, progress=progress)
    summary = write_outputs(sweep, points, run, out_dir)
    print(format_summary(summary, out_dir), flush=True)
    if run.interrupted:
        raise KeyboardInterrupt
    if run.error:
        print(f"swarmtrack: error: {run.error}", file=sys.stderr)
        return 1
    return 0
