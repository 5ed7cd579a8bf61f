"""What a mission will cost this machine's CPU, known before anything starts.

A multi-process mission on our kinematic SITL is ``N`` agents, ``N`` SITL vehicles (or one
``sitl fleet``), the relay, the target emulator and the logger.  Each kind of process costs, in
per cent of one core, a linear function of what the mission file makes it do, at ``--speedup`` s
(mission time runs s times faster, so the work per wall second does too):

    agent     a0 + s (a1 rate_hz + a2 (N - 1) / period_s)    its control ticks, its peers' states
    vehicle   v0 + s v1 rate_hz                              its steps and telemetry, the setpoints
    fleet     f0 + s (f1 N + f2 N rate_hz)                   the same for N vehicles in one process
    relay     r0 + s r1 N (N - 1) / period_s                 the copies it delivers
    target    t0 + s t1 N                                    a sensor feed per agent
    logger    l0 + s (l1 N + l2 N rate_hz)                   every vehicle's telemetry, every agent's reports  The coefficients
are measured, not guessed: ``bench/budget_costs.py`` flies missions of several sizes and rates,
reads what each process used (``mission run`` reads every child's CPU time from ``/proc`` at
mission time 0 and at the end: the summary's ``budget.measured_cores_by_kind``), fits the model and writes ``gcs/budget_costs.json``,
which says when and where it was measured.

A team fits a machine when its predicted total is at most ``FIT_FRACTION`` (90 %) of the cores
it may run on: beyond that the processes fall behind and the recording loses data (measured here,
issue 24: 40 vehicles, one process each, started up to 17 s late and J was not the mission's).
Above ``TIGHT_FRACTION`` (60 %) it still flies, with a warning: the agents' work comes in a burst
once a broadcast period (every agent decodes the team's states at the same instant), so a team
misses control ticks before the average fills the cores (docs/performance.md, issue 13: 20
vehicles at 50 Hz missed 0.13 % of their ticks at 46 % of two cores, 40 missed 4.5 % at 79 %).

``mission run`` refuses a team that does not fit, before anything starts, in one line that says
what would (a fleet, a lower control rate, fewer vehicles, a lower speedup), unless
``--over-budget``; its summary puts the prediction beside what the processes used.  Real autopilot SITL instances are
not in the model (their cost is their own); such a mission gets the prediction without them and
is never refused.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vehicle_agent.mission import Mission

#: Where ``bench/budget_costs.py --write`` keeps the measured coefficients.
COSTS_FILE = Path(__file__).with_name("budget_costs.json")
#: A team fits when its predicted CPU is at most this fraction of the machine's cores ...
FIT_FRACTION = 0.9
#: ... and above this fraction it is tight: its agents may miss ticks in the broadcast bursts.
TIGHT_FRACTION = 0.6
#: The process kinds of a kinematic mission, and the model's features of each: ``(name, feature)``
#: with ``feature(n, rate_hz, period_s, speedup)`` the multiplier of that coefficient (per cent of
#: a core).  ``base`` is per wall second (a loop's wake-ups and timers); the rest is work per
#: mission second, so it scales with the speedup.
FEATURES: dict[str, tuple[tuple[str, object], ...]] = {
    "agent": (("base", lambda n, r, p, s: 1.0), ("per_tick_hz", lambda n, r, p, s: s * r),
              ("per_peer_state_hz", lambda n, r, p, s: s * (n - 1) / p)),
    "vehicle": (("base", lambda n, r, p, s: 1.0), ("per_setpoint_hz", lambda n, r, p, s: s * r)),
    "fleet": (("base", lambda n, r, p, s: 1.0), ("per_vehicle", lambda n, r, p, s: s * n),
              ("per_setpoint_hz", lambda n, r, p, s: s * n * r)),
    "relay": (("base", lambda n, r, p, s: 1.0), ("per_copy_hz", lambda n, r, p, s: s * n * (n - 1) / p)),
    "target": (("base", lambda n, r, p, s: 1.0), ("per_vehicle", lambda n, r, p, s: s * n)),
    "logger": (("base", lambda n, r, p, s: 1.0), ("per_vehicle", lambda n, r, p, s: s * n),
               ("per_report_hz", lambda n, r, p, s: s * n * r)),
}


def process_kind(name: str) -> str:
    """The kind of a mission child by its name (``agent3`` -> ``agent``, ``tap1`` -> ``tap``)."""
    return name.rstrip("0123456789")


def mission_rates(mission: Mission) -> tuple[int, float, float]:
    """``(N, control rate in Hz, broadcast period in s)`` as the processes run them (a rate or
    period of 0 means every integration step, ``dt_s``)."""
    rate_hz = mission.control.rate_hz or 1.0 / mission.dt_s
    period_s = mission.comms.period_s or mission.dt_s
    return mission.vehicle_count, rate_hz, period_s


def process_counts(n: int, sitl: str, autopilot: str = "kinematic") -> dict[str, int]:
    """How many processes of each modelled kind a mission of ``n`` vehicles runs."""
    counts = {"agent": n, "relay": 1, "target": 1, "logger": 1}
    if autopilot == "kinematic":
        counts.update({"fleet": 1} if sitl == "fleet" else {"vehicle": n})
    return counts


@dataclass(frozen=True)
class Prediction:
    """What a mission will use: cores per kind (all its processes of that kind), their total,
    the cores this machine lets us run on, and whether it fits (``FIT_FRACTION``)."""

    cores_by_kind: dict[str, float]
    cores: int
    complete: bool  # False: the mission has processes the model does not know (real autopilots)

    @property
    def total_cores(self) -> float:
        return sum(self.cores_by_kind.values())

    @property
    def fits(self) -> bool:
        return self.total_cores <= FIT_FRACTION * self.cores

    @property
    def tight(self) -> bool:
        return self.total_cores > TIGHT_FRACTION * self.cores

    def to_dict(self) -> dict:
        return {"predicted_cores": round(self.total_cores, 3),
                "predicted_cores_by_kind": {k: round(v, 3) for k, v in self.cores_by_kind.items()},
                "cores": self.cores, "fit_cores": round(FIT_FRACTION * self.cores, 3), "fits": self.fits,
                "tight": self.tight, "complete": self.complete}

    def text(self) -> str:
        """``"about 1.23 of 2 cores (agent 0.60, vehicle 0.40, ...)"``."""
        parts = ", ".join(f"{kind} {cores:.2f}" for kind, cores in sorted(self.cores_by_kind.items(), key=lambda kv: -kv[1]))
        return f"about {self.total_cores:.2f} of {self.cores} cores ({parts})"


class Costs:
    """The model's coefficients (per cent of one core at speedup 1), as ``budget_costs.json``
    holds them: ``{"coefficients": {kind: {name: value}}, "measured": "...", ...}``."""

    def __init__(self, coefficients: dict[str, dict[str, float]], measured: str = "") -> None:
        self.coefficients = coefficients
        self.measured = measured

    @classmethod
    def load(cls, path: Path = COSTS_FILE) -> "Costs":
        data = json.loads(path.read_text(encoding="utf-8"))
        return cls(data["coefficients"], data.get("measured", ""))

    def percent_per_process(self, kind: str, n: int, rate_hz: float, period_s: float, speedup: float = 1.0) -> float:
        """One process of ``kind``, per cent of one core."""
        coefficients = self.coefficients.get(kind, {})
        return sum(coefficients.get(name, 0.0) * feature(n, rate_hz, period_s, speedup)
                   for name, feature in FEATURES[kind])

    def predict(self, mission: Mission, sitl: str = "processes", speedup: float = 1.0,
                autopilot: str = "kinematic", cores: int | None = None, vehicles: int | None = None,
                rate_hz: float | None = None) -> Prediction:
        """The mission's CPU (``vehicles``, ``rate_hz``: the same mission with another team size
        or control rate, for what would fit)."""
        n, mission_rate_hz, period_s = mission_rates(mission)
        n = n if vehicles is None else vehicles
        rate_hz = mission_rate_hz if rate_hz is None else rate_hz
        by_kind = {kind: count * self.percent_per_process(kind, n, rate_hz, period_s, speedup) / 100.0
                   for kind, count in process_counts(n, sitl, autopilot).items()}
        return Prediction(by_kind, available_cores() if cores is None else cores, autopilot == "kinematic")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def what_would_fit(costs: Costs, mission: Mission, sitl: str, speedup: float, cores: int) -> list[str]:
    """The changes that would make a kinematic mission fit, as flags or keys to say: ``--sitl
    fleet`` (with its cores), a lower ``control.rate_hz``, the most vehicles, a lower ``--speedup``."""
    options = []
    if sitl == "processes":
        fleet = costs.predict(mission, "fleet", speedup, cores=cores)
        if fleet.fits:
            options.append(f"--sitl fleet ({fleet.total_cores:.2f} cores)")
    n, rate_hz, _ = mission_rates(mission)
    for lower_hz in (25.0, 20.0, 10.0, 5.0):
        if lower_hz < rate_hz:
            lower = costs.predict(mission, sitl, speedup, cores=cores, rate_hz=lower_hz)
            if lower.fits:
                options.append(f"control.rate_hz {lower_hz:g} ({lower.total_cores:.2f} cores)")
                break
    most = max((k for k in range(1, n) if costs.predict(mission, sitl, speedup, cores=cores, vehicles=k).fits), default=0)
    if most:
        options.append(f"at most {most} vehicles")
    if speedup > 1.0:
        fastest = max((k / 2.0 for k in range(2, int(2 * speedup))
                       if costs.predict(mission, sitl, k / 2.0, cores=cores).fits), default=None)
        if fastest is not None:
            options.append(f"--speedup {fastest:g}")
    return options


def refusal(prediction: Prediction, options: list[str]) -> str:
    """The one line ``mission run`` refuses an over-budget team with."""
    would = "; it would fit with " + ", or ".join(options) if options else ""
    return (f"this team needs {prediction.text()}, over the {FIT_FRACTION * prediction.cores:.2f} it fits in "
            f"({FIT_FRACTION:.0%}: its processes would fall behind: missed ticks, late messages, lost data){would}; "
            f"--over-budget flies it anyway")


def tight_warning(prediction: Prediction) -> str:
    """The line ``mission run`` warns with for a team that fits but is tight."""
    return (f"this team needs {prediction.text()}, over {TIGHT_FRACTION:.0%} of them: on a machine busy with other "
            f"work, or with many vehicles, its agents may miss control ticks (docs/performance.md)")


def fit(rows: list[dict], kinds: tuple[str, ...] = tuple(FEATURES)) -> dict[str, dict[str, float]]:
    """The coefficients that best explain measured runs, per kind (least squares; a coefficient
    that would come out negative is dropped and the rest refitted: a process never costs less for
    doing more).  Each row: ``{"vehicles", "rate_hz", "period_s", "speedup", "percent": {kind: per
    cent of one core per process}}``."""
    out = {}
    for kind in kinds:
        samples = [r for r in rows if kind in r["percent"] and math.isfinite(r["percent"][kind])]
        if not samples:
            continue
        names = [name for name, _ in FEATURES[kind]]
        a = np.array([[feature(r["vehicles"], r["rate_hz"], r["period_s"], r["speedup"]) for _, feature in FEATURES[kind]]
                      for r in samples])
        b = np.array([r["percent"][kind] for r in samples])
        keep = list(range(len(names)))
        while keep:
            solution, *_ = np.linalg.lstsq(a[:, keep], b, rcond=None)
            if (solution >= 0.0).all():
                break
            keep.pop(int(np.argmin(solution)))
        coefficients = dict.fromkeys(names, 0.0)
        for index, value in zip(keep, solution if keep else ()):
            coefficients[names[index]] = float(value)
        out[kind] = coefficients
    return out


def measured_cores(start: dict[str, tuple[float, float, int]],
                   end: dict[str, tuple[float, float, int]]) -> dict[str, float]:
    """Cores each kind of process used between two readings of the children, ``{name: (wall s,
    CPU s, pid)}`` at mission time 0 and at the mission's end (:func:`process_cpu_s`).  A child
    read once, or not at all, or restarted in between (another pid: its CPU time began again),
    is left out."""
    out: dict[str, float] = {}
    for name, (wall_s, cpu_s, pid) in end.items():
        if name not in start or start[name][2] != pid or not math.isfinite(cpu_s) or not math.isfinite(start[name][1]):
            continue
        span_s = wall_s - start[name][0]
        if span_s > 0.0:
            kind = process_kind(name)
            out[kind] = out.get(kind, 0.0) + (cpu_s - start[name][1]) / span_s
    return out


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux ``/proc/PID/stat``), NaN elsewhere or
    for a process that is gone."""
    try:
        return stat_cpu_seconds(Path(f"/proc/{pid}/stat").read_text())
    except (OSError, IndexError, ValueError):
        return math.nan


def stat_cpu_seconds(stat_text: str) -> float:
    """User + system CPU seconds in a ``/proc/.../stat`` line (a process's or a thread's);
    IndexError or ValueError if it is not one."""
    fields = stat_text.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
