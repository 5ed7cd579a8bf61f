"""Benchmark: how many vehicles the multi-process stack flies in real time (issue 6, item 1).

For each team size N (``--vehicles``, default 3, 10, 20, 40) one beacon mission is flown by
``gcs.mission_runner.run_mission`` at ``--speedup`` (1): the paper's configuration 4
(``missions/paper/beacon-both.yaml``: broadcasts every 1 s, 0.5 s delay, tau = 1 s) from random
initial states within 5 m (``bench/sim_scale.large_team_mission``), ``--duration-s`` (60 s) of
mission time: N SITL vehicles, N agents, the relay, the target emulator and the logger.  It
holds when

* every agent meets its control period: under 1 % of the mission's ticks missed (served more
  than one period late, or skipped: ``vehicle_agent.timing.TickAccounting``), worst agent;
* the relay's achieved delay is within 1 ms of the configured one at p99 (its own send - due
  figure, ``delay_error_ms`` in summary.json).

Per N it prints those two figures with the agents' tick lateness (p50 and p99, wall ms, worst
agent), the stack's J against the simulator's, the logger's figures (frames, datagrams the
kernel dropped on its full queue, its CPU) and, per process kind, CPU (seconds in all, and
per cent of one core during the flight) and peak RSS (VmHWM), sampled from ``/proc`` every
0.5 s while the mission runs.  Then the largest N that holds.  Before each N it waits (up to
``--max-wait-s`` in all) for the 1-minute load average to fall below ``--quiet-load``: the
machine may be shared, and every figure is printed with the load before and after.

``--sitl fleet`` flies the SITL vehicles in one ``sitl fleet`` process; the SITL line gives its CPU
per vehicle either way.  ``--profile agent1,vehicle1`` runs those processes under cProfile and prints their top functions
(own time; give a long ``--lead-s``, such as 30: imports under cProfile are slow).

    python bench/realtime_scale.py [--vehicles 3,10,20,40] [--duration-s 60] [--speedup 1] [--sitl fleet] [--profile NAMES]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import pstats
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import gcs.mission_runner as mission_runner
from gcs.mission_plan import stats_path
from arguments import comma_separated
from fidelity import fly
from machine import StealMeter
from relay_delay import cpu_seconds
from sim_scale import large_team_mission
from sitl.simulator import simulate
from vehicle_agent.mission import Mission, with_overrides

TEAM_SIZES = (3, 10, 20, 40)
MISSED_LIMIT_PERCENT = 1.0
RELAY_P99_LIMIT_MS = 1.0
SAMPLE_PERIOD_S = 0.5
QUIET_LOAD = 1.5
LOAD_POLL_S = 10.0
PROCESS_KINDS = ("agent", "vehicle", "fleet", "relay", "target", "logger")


# -- the machine ---------------------------------------------------------------------------------


def load_text(load: tuple[float, float, float]) -> str:
    return " ".join(f"{x:.2f}" for x in load)


class QuietWaiter:
    """Waits until the 1-minute load average is below ``max_load``, spending at most
    ``budget_s`` wall seconds over all calls (then it goes on regardless)."""

    def __init__(self, max_load: float = QUIET_LOAD, budget_s: float = 600.0) -> None:
        self.max_load = max_load
        self.budget_s = budget_s

    def wait(self) -> tuple[float, float, float]:
        """The load average once quiet (or once the budget is spent)."""
        while os.getloadavg()[0] >= self.max_load and self.budget_s > 0:
            step_s = min(LOAD_POLL_S, self.budget_s)
            time.sleep(step_s)
            self.budget_s -= step_s
        return os.getloadavg()


# -- the processes of a mission ------------------------------------------------------------------


def process_kind(argv: list[str]) -> str | None:
    """Which process of a mission an argv (``/proc/PID/cmdline``) is: one of PROCESS_KINDS."""
    if "-m" not in argv:
        return None
    module, rest = argv[argv.index("-m") + 1], argv[argv.index("-m") + 2:]
    if module == "sitl" and rest:
        return rest[0] if rest[0] in ("vehicle", "fleet", "target") else None
    return {"vehicle_agent": "agent", "sitl.relay_cli": "relay", "gcs.logger_process": "logger"}.get(module)


def peak_rss_mib(pid: int) -> float:
    """The process's peak resident set (VmHWM, Linux /proc) in MiB; NaN if unknown."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def child_pids(parent: int) -> list[int]:
    """Processes whose parent is ``parent`` (a scan of /proc/*/stat)."""
    pids = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                fields = Path(f"/proc/{entry.name}/stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(fields[1]) == parent:
                pids.append(int(entry.name))
    return pids


@dataclass
class ProcessTrace:
    pid: int
    kind: str
    samples: list[tuple[float, float]] = field(default_factory=list)  # (UNIX s, CPU s)
    peak_rss_mib: float = math.nan


class ProcessSampler:
    """Samples CPU seconds and peak RSS of this process's children (a mission's processes)
    every ``period_s`` in a thread, from ``/proc``, between :meth:`start` and :meth:`stop`."""

    def __init__(self, period_s: float = SAMPLE_PERIOD_S) -> None:
        self.period_s = period_s
        self.traces: dict[int, ProcessTrace] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        me = os.getpid()
        while not self._stop.wait(self.period_s):
            for pid in child_pids(me):
                trace = self.traces.get(pid)
                if trace is None:
                    try:
                        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
                    except OSError:
                        continue
                    kind = process_kind(argv)
                    if kind is None:
                        continue
                    trace = self.traces[pid] = ProcessTrace(pid, kind)
                cpu_s, rss_mib = cpu_seconds(pid), peak_rss_mib(pid)
                if not math.isnan(cpu_s):
                    trace.samples.append((time.time(), cpu_s))
                if not math.isnan(rss_mib):
                    trace.peak_rss_mib = rss_mib if math.isnan(trace.peak_rss_mib) else max(trace.peak_rss_mib, rss_mib)

    def by_kind(self, epoch_unix_s: float) -> dict[str, dict]:
        """Per process kind: count, CPU seconds (mean, max over processes; the last sample),
        flight CPU per cent of one core (from the first sample after ``epoch_unix_s`` to the last;
        mean, max) and peak RSS in MiB (mean, max)."""
        out = {}
        for kind in PROCESS_KINDS:
            traces = [t for t in self.traces.values() if t.kind == kind and t.samples]
            if not traces:
                continue
            cpu_s = [t.samples[-1][1] for t in traces]
            flight = []
            for trace in traces:
                after = [s for s in trace.samples if s[0] >= epoch_unix_s]
                if len(after) >= 2 and after[-1][0] > after[0][0]:
                    flight.append(100.0 * (after[-1][1] - after[0][1]) / (after[-1][0] - after[0][0]))
            rss = [t.peak_rss_mib for t in traces if not math.isnan(t.peak_rss_mib)]
            out[kind] = {"count": len(traces), "cpu_s_mean": _mean(cpu_s), "cpu_s_max": max(cpu_s),
                         "flight_cpu_percent_mean": _mean(flight), "flight_cpu_percent_max": max(flight, default=math.nan),
                         "peak_rss_mib_mean": _mean(rss), "peak_rss_mib_max": max(rss, default=math.nan)}
        return out


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


# -- what the run's files say --------------------------------------------------------------------


def agent_stats(out_dir: Path, vehicles: int) -> list[dict]:
    """Each agent's final stats file (``processes/agentK.json``; {} where missing)."""
    stats = []
    for k in range(1, vehicles + 1):
        try:
            stats.append(json.loads(stats_path(out_dir, f"agent{k}").read_text()))
        except (OSError, ValueError):
            stats.append({})
    return stats


def tick_figures(agents: list[dict]) -> dict:
    """Control-period figures over the agents: the worst agent's missed ticks (per cent of its
    mission ticks), the worst p50 and p99 tick lateness (wall ms), the largest lateness, and how
    many agents reported; and all agents' missed ticks by the tenth of the mission second their
    instant falls in (``vehicle_agent.timing.TickAccounting``)."""
    missed, p50, p99, late_max = [], [], [], []
    by_tenth = [0] * 10
    for stats in agents:
        due = stats.get("ticks_due")
        if not due:
            missed.append(math.inf)  # never ticked in the mission: as bad as it gets
            continue
        missed.append(100.0 * stats["ticks_missed"] / due)
        by_tenth = [a + b for a, b in zip(by_tenth, stats.get("ticks_missed_by_tenth_s", [0] * 10))]
        lateness = stats["tick_late_ms"]
        p50.append(lateness["median"])
        p99.append(lateness["p99"])
        late_max.append(lateness["max"])
    return {"missed_percent_max": max(missed, default=math.nan), "missed_percent_mean": _mean(missed),
            "late_p50_ms_max": max(p50, default=math.nan), "late_p99_ms_max": max(p99, default=math.nan),
            "late_max_ms": max(late_max, default=math.nan), "agents_reporting": len(p50),
            "missed_by_tenth_s": by_tenth}


def logger_figures(cost: dict) -> dict:
    """The logger's frames, kernel drops and recording errors, and the span of its cost samples
    (``last_sample_s`` short of the duration: J covers only part of the mission)."""
    return {key: cost.get(key) for key in ("frames", "datagrams", "kernel_drops", "recording_errors",
                                           "first_sample_s", "last_sample_s")}


def relay_p99_ms(summary: dict) -> float:
    """The relay's p99 delay error (send - due, ms) from a summary; NaN if absent."""
    value = ((summary.get("relay") or {}).get("delay_error_ms") or {}).get("p99")
    return math.nan if value is None else float(value)


def holds(figures: dict) -> bool:
    """The mission completed, every agent missed under 1 % of its ticks and the relay's p99
    delay error is within 1 ms."""
    return (figures["completed"] and figures["ticks"]["missed_percent_max"] < MISSED_LIMIT_PERCENT
            and figures["relay_p99_ms"] <= RELAY_P99_LIMIT_MS)


# -- one team size -------------------------------------------------------------------------------


def scale_mission(vehicles: int, duration_s: float) -> Mission:
    """The benchmark's beacon mission for ``vehicles`` vehicles, ``duration_s`` long."""
    return with_overrides(large_team_mission(vehicles), {"duration_s": duration_s,
                                                          "name": f"realtime-beacon-{vehicles}"})


def profiled(plan_mission, names: tuple[str, ...]):
    """``plan_mission`` with the children ``names`` (e.g. ``agent1``) run under
    ``python -m cProfile -o OUT/NAME.prof``."""

    def plan(*args, **kwargs):
        plan = plan_mission(*args, **kwargs)
        for child in plan.children:
            if child.name in names:
                at = child.argv.index("-m")
                child.argv[at:at] = ["-m", "cProfile", "-o", str(plan.out_dir / f"{child.name}.prof")]
        return plan

    return plan


def profile_top(path: Path, lines: int = 15) -> str:
    out = io.StringIO()
    pstats.Stats(str(path), stream=out).sort_stats("tottime").print_stats(lines)
    return out.getvalue()


def run_one(vehicles: int, duration_s: float, speedup: float, out_dir: Path, profile: tuple[str, ...] = (),
            lead_s: float | None = None, sitl: str = "processes") -> dict:
    """Fly one team size and collect its figures."""
    mission = scale_mission(vehicles, duration_s)
    (sim,) = simulate([mission], record=False)
    load_before = os.getloadavg()
    sampler = ProcessSampler()
    steal = StealMeter().start()
    original_plan = mission_runner.plan_mission  # (patched where run_mission looks it up)
    if profile:
        mission_runner.plan_mission = profiled(original_plan, profile)
    sampler.start()
    try:
        summary, status = fly(mission, speedup, out_dir, sitl=sitl,
                              **({} if lead_s is None else {"startup_wall_s": lead_s}))
    finally:
        sampler.stop()
        mission_runner.plan_mission = original_plan
    cost = summary.get("cost") or {}
    epoch = cost.get("epoch_unix_s", math.nan)
    agents = agent_stats(out_dir, vehicles)
    inputs = [entry.get("input") or {} for entry in summary["processes"].values()]
    figures = {
        "vehicles": vehicles, "duration_s": duration_s, "speedup": speedup, "status": status, "sitl": sitl,
        "completed": bool(summary.get("completed")), "wall_s": summary.get("wall_time_s"),
        "J_stack": summary.get("J"), "J_sim": sim.J,
        "ticks": tick_figures(agents), "relay_p99_ms": relay_p99_ms(summary),
        "relay_totals": (summary.get("relay") or {}).get("totals", {}),
        "kernel_drops_other_processes": sum(i.get("kernel_drops", 0) for i in inputs),
        "logger": logger_figures(cost),
        "processes": sampler.by_kind(epoch), "load_before": load_before, "load_after": os.getloadavg(),
        "steal_percent": steal.percent(),
    }
    figures["holds"] = holds(figures)
    figures["profiles"] = {name: profile_top(out_dir / f"{name}.prof") for name in profile
                           if (out_dir / f"{name}.prof").exists()}
    return figures


# -- the report ----------------------------------------------------------------------------------


def _f(value, spec: str = ".2f") -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def print_figures(f: dict) -> None:
    t, logger = f["ticks"], f["logger"]
    ratio = f["J_stack"] / f["J_sim"] if f["J_stack"] else None
    print(f"N = {f['vehicles']}: {'HOLDS' if f['holds'] else 'does not hold'}  "
          f"(load {load_text(f['load_before'])} -> {load_text(f['load_after'])}, host steal {_f(f['steal_percent'], '.1f')} %; wall {_f(f['wall_s'], '.1f')} s, "
          f"exit {f['status']})")
    print(f"  agents: missed ticks max {_f(t['missed_percent_max'], '.3f')} % (mean {_f(t['missed_percent_mean'], '.3f')} %), "
          f"tick lateness p50 {_f(t['late_p50_ms_max'], '.3f')} ms, p99 {_f(t['late_p99_ms_max'], '.3f')} ms, "
          f"max {_f(t['late_max_ms'], '.1f')} ms (worst agent; {t['agents_reporting']} of {f['vehicles']} reporting)")
    if sum(t["missed_by_tenth_s"]):
        print("  agents: missed ticks by tenth of the mission second (all agents, 0.0-0.1 s ... 0.9-1.0 s): "
              + " ".join(str(count) for count in t["missed_by_tenth_s"]))
    print(f"  relay: p99 delay error {_f(f['relay_p99_ms'], '.3f')} ms; received {f['relay_totals'].get('received')}, "
          f"delivered {f['relay_totals'].get('delivered')}")
    print(f"  logger: {logger['frames']} frames, kernel drops {logger['kernel_drops']}, recording errors "
          f"{logger['recording_errors']}, cost samples t = {_f(logger['first_sample_s'], 'g')} .. "
          f"{_f(logger['last_sample_s'], 'g')} s; kernel drops at all other processes: {f['kernel_drops_other_processes']}")
    print(f"  J stack {_f(f['J_stack'], '.4f')} vs simulator {_f(f['J_sim'], '.4f')} (ratio {_f(ratio, '.4f')})")
    print("  process   count   CPU s mean/max   flight CPU % of a core mean/max   peak RSS MiB mean/max")
    for kind, p in f["processes"].items():
        print(f"  {kind:8s} {p['count']:6d}   {_f(p['cpu_s_mean'], '6.1f')} /{_f(p['cpu_s_max'], '6.1f')}"
              f"   {_f(p['flight_cpu_percent_mean'], '13.1f')} /{_f(p['flight_cpu_percent_max'], '6.1f')}"
              f"                  {_f(p['peak_rss_mib_mean'], '6.1f')} /{_f(p['peak_rss_mib_max'], '6.1f')}")
    total_flight = sum(p["flight_cpu_percent_mean"] * p["count"] for p in f["processes"].values()
                       if not math.isnan(p["flight_cpu_percent_mean"]))
    total_rss = sum(p["peak_rss_mib_mean"] * p["count"] for p in f["processes"].values()
                    if not math.isnan(p["peak_rss_mib_mean"]))
    sitl = f["processes"].get("fleet") or f["processes"].get("vehicle")
    if sitl is not None:
        share = sitl["flight_cpu_percent_mean"] * sitl["count"] / f["vehicles"]
        print(f"  SITL ({f.get('sitl', 'processes')}): {_f(share, '.2f')} % of a core per vehicle")
    print(f"  all processes: flight CPU {total_flight:.0f} % of one core ({os.cpu_count()} cores), "
          f"peak RSS {total_rss:.0f} MiB in all")
    for name, top in f["profiles"].items():
        print(f"  cProfile of {name}, top functions by own time:\n{top}")


def run(team_sizes: tuple[int, ...] = TEAM_SIZES, duration_s: float = 60.0, speedup: float = 1.0,
        quiet_load: float = QUIET_LOAD, max_wait_s: float = 600.0, profile: tuple[str, ...] = (),
        keep: Path | None = None, lead_s: float | None = None, sitl: str = "processes") -> list[dict]:
    waiter = QuietWaiter(quiet_load, max_wait_s)
    print(f"real-time scale: beacon, delay 0.5 s, period 1 s, tau 1 s, random starts in 5 m, {duration_s:g} s "
          f"of mission time at speedup {speedup:g}, SITL as {sitl}; holds = missed ticks < {MISSED_LIMIT_PERCENT:g} % (worst agent) "
          f"and relay p99 delay error <= {RELAY_P99_LIMIT_MS:g} ms", flush=True)
    rows = []
    for vehicles in team_sizes:
        waiter.wait()
        with tempfile.TemporaryDirectory(prefix=f"realtime-{vehicles}-") as tmp:
            out_dir = (keep / f"n{vehicles}") if keep else Path(tmp) / "run"
            rows.append(run_one(vehicles, duration_s, speedup, out_dir, profile, lead_s, sitl))
        print_figures(rows[-1])
        sys.stdout.flush()
    holding = [r["vehicles"] for r in rows if r["holds"]]
    below = [r["vehicles"] for r in rows if all(q["holds"] for q in rows if q["vehicles"] <= r["vehicles"])]
    print(f"largest N that holds: {max(holding) if holding else 'none'}"
          f" (largest N up to which every N measured holds: {max(below) if below else 'none'})")
    return rows


#: The ``--vehicles`` type of this benchmark and of ``startup.py``: ``"3,10,20"`` -> (3, 10, 20), each >= 2.
parse_team_sizes = comma_separated(int, "team sizes", lambda n: n >= 2, ">= 2")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=parse_team_sizes, default=TEAM_SIZES, help="team sizes (default: 3,10,20,40)")
    parser.add_argument("--duration-s", type=float, default=60.0, help="mission time per team (default: %(default)s)")
    parser.add_argument("--speedup", type=float, default=1.0, help="mission clock speed-up (default: %(default)s)")
    parser.add_argument("--quiet-load", type=float, default=QUIET_LOAD,
                        help="wait for a 1-minute load average below this before each run (default: %(default)s)")
    parser.add_argument("--max-wait-s", type=float, default=600.0, help="total waiting for quiet (default: %(default)s)")
    parser.add_argument("--profile", type=lambda text: tuple(text.split(",")), default=(), metavar="NAMES",
                        help="run these processes under cProfile and print their top, e.g. agent1,vehicle1,logger")
    parser.add_argument("--keep", type=Path, default=None, help="keep each run's folder under this one")
    parser.add_argument("--lead-s", type=float, default=None,
                        help="wall seconds from launch to mission time 0 (default: the runner's)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--sitl", choices=("processes", "fleet"), default="processes",
                        help="one SITL vehicle process each, or one fleet process (default: %(default)s)")
    args = parser.parse_args()
    if not args.duration_s > 0 or not args.speedup > 0:
        parser.error("need --duration-s > 0 and --speedup > 0")
    figures = run(args.vehicles, args.duration_s, args.speedup, args.quiet_load, args.max_wait_s, args.profile,
                  args.keep, args.lead_s, args.sitl)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=str))
