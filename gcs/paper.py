"""Reproduce the seed paper's simulation study: Figs. 1-8, results.md and results.json.

The study flies, with the in-process simulator:

* the ten shipped scenarios ``missions/paper/{klein,beacon}-{ideal,periodic,delay,lag,both}.yaml``
  (the ideal case and the paper's four configurations, for both spacing laws), from the
  paper-like initial state, with trajectories recorded for the figures;
* the same ten from ``seeds`` random initial states each (uniform in a 5 m disc, seeded),
  because these closed loops are close to chaotic under held, delayed information and one
  run's J is not a stable figure;
* optionally all of the above again at half the integration step (``dt_check``), to show
  which configurations are sensitive to the step;
* the paper-like runs with vehicle 1 started 1 um further east, to show which closed loops
  are sensitive to tiny perturbations (those give no stable single-run J);
* the Fig. 8 grid: 8 delays x 8 steering time constants x 2 laws, periodic communication;
* the stationary-target check of the beacon law's claimed splay state, for N = 3, 5, 8.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import yaml

from sitl.simulator import MissionResult, simulate, work_units
from vehicle_agent.mission import Mission, load_mission, with_overrides

CONFIGURATIONS = ("ideal", "periodic", "delay", "lag", "both")
LAWS = ("klein", "beacon")
TITLES = {
    "ideal": "continuous, no lag",
    "periodic": "1: periodic 1 s",
    "delay": "2: periodic + 0.5 s delay",
    "lag": "3: periodic + lag tau = 1 s",
    "both": "4: delay and lag",
}
FIG8_DELAYS_S = (0.0, 0.125, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)
FIG8_TAUS_S = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
RANDOM_WITHIN_M = 5.0
SPLAY_COUNTS = (3, 5, 8)
SPLAY_WINDOW_S = 100.0  # the stationary-target missions are measured over their last 100 s

DEFAULT_MISSIONS_DIR = Path(__file__).resolve().parent.parent / "missions"

Progress = Callable[[int], None]


def paper_missions(missions_dir: Path = DEFAULT_MISSIONS_DIR) -> dict[tuple[str, str], Mission]:
    """The ten shipped scenarios, keyed by ``(law, configuration)``."""
    return {
        (law, config): load_mission(Path(missions_dir) / "paper" / f"{law}-{config}.yaml")
        for law in LAWS
        for config in CONFIGURATIONS
    }


def random_variants(mission: Mission, seeds: Sequence[int]) -> list[Mission]:
    """``mission`` from random initial states: same team size, one per seed."""
    return [
        with_overrides(
            mission,
            {
                "seed": seed,
                "vehicles.initial": {"random": {"count": mission.vehicle_count, "within_m": RANDOM_WITHIN_M}},
                "name": f"{mission.name}-seed{seed}",
            },
        )
        for seed in seeds
    ]


PERTURBATION_M = 1e-6


def perturbed(mission: Mission, offset_m: float = PERTURBATION_M) -> Mission:
    """``mission`` with vehicle 1 started ``offset_m`` further east: a probe of sensitivity."""
    initial = mission.to_dict()["vehicles"]["initial"]
    if isinstance(initial, dict):
        raise ValueError("perturbed() needs listed initial states, not random ones")
    initial[0]["position_m"][0] += offset_m
    return with_overrides(mission, {"vehicles.initial": initial})


def fig8_missions(
    base: dict[str, Mission], delays_s: Sequence[float] = FIG8_DELAYS_S, taus_s: Sequence[float] = FIG8_TAUS_S
) -> list[Mission]:
    """The Fig. 8 grid, law-major then delay then tau: ``base[law]`` with delay and tau set."""
    return [
        with_overrides(
            base[law],
            {
                "comms.delay_s": delay,
                "vehicles.steering_tau_s": tau,
                "name": f"fig8-{law}-delay{delay:g}-tau{tau:g}",
            },
        )
        for law in LAWS
        for delay in delays_s
        for tau in taus_s
    ]


def fig8_grid(base: dict[tuple[str, str], Mission] | None = None) -> list[Mission]:
    """The study's Fig. 8 grid (128 missions): :func:`fig8_missions` about each law's
    configuration 1 (periodic, every 1 s); ``base`` as :func:`paper_missions` returns it."""
    base = paper_missions() if base is None else base
    return fig8_missions({law: base[(law, "periodic")] for law in LAWS})


def splay_missions(base: Mission, counts: Sequence[int] = SPLAY_COUNTS, seeds: Sequence[int] = range(5),
                   duration_s: float = 600.0) -> list[Mission]:
    """Beacon law, stationary target, ideal communication, N vehicles from random starts."""
    return [
        with_overrides(
            base,
            {
                "name": f"splay-n{n}-seed{seed}",
                "seed": seed,
                "duration_s": duration_s,
                "target.speed_m_s": 0.0,
                "target.turns": [],
                "vehicles.initial": {"random": {"count": n, "within_m": RANDOM_WITHIN_M}},
            },
        )
        for n in counts
        for seed in seeds
    ]


@dataclass(frozen=True)
class SplayMeasure:
    """What a team around a stationary target settled to, over the last ``window_s``."""

    vehicles: int
    centroid_error_m: float  # mean |centroid - target|
    mean_radius_m: float  # mean distance to the target
    radius_spread_m: float  # max - min of the vehicles' mean radii
    radius_wobble_m: float  # largest std of one vehicle's radius over the window
    phase_gap_error_rad: float  # largest |gap - 2 pi / N| between neighbours on the circle, at the end
    clockwise: bool  # every vehicle circles clockwise

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def measure_splay(result: MissionResult, window_s: float = SPLAY_WINDOW_S) -> SplayMeasure:
    """Centroid error, spread of radii and phase gaps of a stationary-target mission."""
    keep = result.time_s >= result.time_s[-1] - window_s
    offset = result.position_m[keep] - result.target_position_m[keep, None]
    radius = np.abs(offset)
    phase = np.sort(np.angle(offset[-1]))
    n = len(phase)
    gaps = np.diff(np.concatenate([phase, [phase[0] + 2.0 * np.pi]]))
    spin = np.imag(np.conj(offset) * np.exp(1j * result.heading_rad[keep]))
    return SplayMeasure(
        vehicles=n,
        centroid_error_m=float(np.mean(result.centroid_distance_m[keep])),
        mean_radius_m=float(radius.mean()),
        radius_spread_m=float(np.ptp(radius.mean(axis=0))),
        radius_wobble_m=float(radius.std(axis=0).max()),
        phase_gap_error_rad=float(np.max(np.abs(gaps - 2.0 * np.pi / n))),
        clockwise=bool(np.all(spin < 0.0)),
    )


def _stats(values: Sequence[float]) -> dict:
    v = np.asarray(values, dtype=float)
    return {
        "mean": float(v.mean()),
        "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
        "min": float(v.min()),
        "median": float(np.median(v)),
        "max": float(v.max()),
        "n": int(len(v)),
    }


def _terms(result: MissionResult) -> dict:
    return {"J": result.J, "J_centroid": result.J_centroid, "J_vehicles": result.J_vehicles}


def run_study(
    out_dir: Path,
    missions_dir: Path = DEFAULT_MISSIONS_DIR,
    seeds: int = 20,
    dt_check: bool = True,
    progress_factory: Callable[[int, str], Progress] | None = None,
    engine: str = "auto",
) -> dict:
    """Fly the whole study, write figures and tables to ``out_dir``, return results.json's data.

    ``progress_factory(total_steps, label)`` returns a callback for one phase's progress;
    ``engine`` is :func:`sitl.simulator.simulate`'s.
    """
    from gcs import plots  # matplotlib is imported only when figures are drawn

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "missions").mkdir(exist_ok=True)
    base = paper_missions(missions_dir)
    seed_list = list(range(1, seeds + 1))

    def run(missions: list[Mission], label: str, record: bool) -> list[MissionResult]:
        callback = progress_factory(work_units(missions), label) if progress_factory else None
        return simulate(missions, record=record, progress=callback, engine=engine)

    keys = list(base)
    paper_runs = dict(zip(keys, run([base[k] for k in keys], "paper-like runs", record=True)))
    for key, mission in base.items():
        (out_dir / "missions" / f"{mission.name}.yaml").write_text(
            yaml.safe_dump(mission.to_dict(), sort_keys=False), encoding="utf-8"
        )

    # Figures 1-7 from the paper-like runs.
    for law, first in (("klein", 2), ("beacon", 5)):
        by_config = {c: paper_runs[(law, c)] for c in CONFIGURATIONS}
        name = "Klein's spacing (28)" if law == "klein" else "beacon spacing (34)"
        plots.configurations_figure(by_config, TITLES, f"Fig. {first}: four configurations, {name}",
                                    out_dir / f"fig{first}.png")
        plots.time_series_figure(by_config, TITLES, "distance", "centroid-target distance (m)",
                                 f"Fig. {first + 1}: centroid-target distance, {name}", out_dir / f"fig{first + 1}.png")
        plots.time_series_figure(by_config, TITLES, "cost", "running cost J(t)",
                                 f"Fig. {first + 2}: cost during the mission, {name}", out_dir / f"fig{first + 2}.png",
                                 rho_t0_m=base[(law, "periodic")].cost.rho_t0_m)
    plots.trajectories_figure(paper_runs[("klein", "ideal")],
                              "Fig. 1: continuous communication, no steering dynamics (Klein's spacing)",
                              out_dir / "fig1.png")

    random_missions = [m for k in keys for m in random_variants(base[k], seed_list)]
    random_runs = run(random_missions, f"{seeds} random starts x 10", record=False)
    random_by_key = {k: random_runs[i * seeds:(i + 1) * seeds] for i, k in enumerate(keys)}

    perturbed_runs = dict(zip(keys, run([perturbed(base[k]) for k in keys], "1 um perturbation", record=False)))

    half_by_key: dict = {}
    if dt_check:
        halved = [with_overrides(m, {"dt_s": m.dt_s / 2}) for m in [base[k] for k in keys] + random_missions]
        half_runs = run(halved, "the same at dt/2", record=False)
        for i, k in enumerate(keys):
            half_by_key[k] = (half_runs[i], half_runs[len(keys) + i * seeds:len(keys) + (i + 1) * seeds])

    grid_missions = fig8_grid(base)
    grid_runs = run(grid_missions, "Fig. 8 grid", record=False)
    shape = (len(FIG8_DELAYS_S), len(FIG8_TAUS_S))
    per_law = len(FIG8_DELAYS_S) * len(FIG8_TAUS_S)
    grid = {
        law: np.array([r.J for r in grid_runs[i * per_law:(i + 1) * per_law]]).reshape(shape)
        for i, law in enumerate(LAWS)
    }
    plots.sweep_figure(FIG8_DELAYS_S, FIG8_TAUS_S, grid, out_dir / "fig8.png")

    splay = splay_missions(base[("beacon", "ideal")])
    splay_runs = run(splay, "stationary target, N = 3, 5, 8", record=True)
    splay_results = [{"seed": m.seed, **measure_splay(r).as_dict()} for m, r in zip(splay, splay_runs)]

    flown = flown_facts(base, splay)
    results = {
        "delay_s_note": f"the paper does not state its delay; configurations 2 and 4 use {_values(flown['delays_s'])} s",
        "flown": flown,
        "seeds": seed_list,
        "random_within_m": RANDOM_WITHIN_M,
        "configurations": {},
        "fig8": {
            "delays_s": list(FIG8_DELAYS_S),
            "taus_s": list(FIG8_TAUS_S),
            "base": "periodic communication and sensing every 1 s",
            "J": {law: grid[law].tolist() for law in LAWS},
        },
        "splay": splay_results,
    }
    for (law, config) in keys:
        entry = {
            "mission": base[(law, config)].source,
            "paper_like": _terms(paper_runs[(law, config)]),
            "random": {name: _stats([getattr(r, name) for r in random_by_key[(law, config)]])
                       for name in ("J", "J_centroid", "J_vehicles")},
            "perturbed_1um": _terms(perturbed_runs[(law, config)]),
            "paper_like_late_centroid_error_m": float(
                np.mean(paper_runs[(law, config)].centroid_distance_m[paper_runs[(law, config)].time_s >= 200.0])
            ),
        }
        if dt_check:
            paper_half, random_half = half_by_key[(law, config)]
            entry["half_dt"] = {"paper_like": _terms(paper_half), "random": {"J": _stats([r.J for r in random_half])}}
        results["configurations"].setdefault(law, {})[config] = entry

    (out_dir / "results.json").write_text(json.dumps(results, indent=2), encoding="utf-8")
    (out_dir / "results.md").write_text(results_markdown(results), encoding="utf-8")
    return results


def flown_facts(base: dict[tuple[str, str], Mission], splay: Sequence[Mission],
                splay_window_s: float = SPLAY_WINDOW_S) -> dict:
    """What the study's missions are, read from them (for ``results.md``'s text): the distinct
    step, durations and control rates of the ten scenarios, the delays of configurations 2 and 4,
    and the stationary-target missions' duration, window and splay radius ``V / omega0`` (m)."""
    scenarios = list(base.values())
    return {
        "dt_s": sorted({m.dt_s for m in scenarios}),
        "duration_s": sorted({m.duration_s for m in scenarios}),
        "control_rate_hz": sorted({m.control.rate_hz for m in scenarios}),
        "delays_s": sorted({m.comms.delay_s for (_, config), m in base.items() if config in ("delay", "both")}),
        "splay_duration_s": sorted({m.duration_s for m in splay}),
        "splay_window_s": splay_window_s,
        "splay_radius_m": sorted({m.vehicles.speed_m_s / m.control.omega0 for m in splay}),
    }


def _values(values: Sequence[float]) -> str:
    """``0.5`` or ``0.5 / 1`` (the distinct values of a fact, as the missions hold it)."""
    return " / ".join(f"{v:g}" for v in values)


def results_markdown(results: dict) -> str:
    """The tables of ``results.md`` from ``results.json``'s data (its text from the missions flown)."""
    seeds = len(results["seeds"])
    flown = results["flown"]
    lines = [
        "# Paper study: results",
        "",
        f"Produced by `swarmtrack paper`.  In-process simulator, dt = {_values(flown['dt_s'])} s, "
        f"{_values(flown['duration_s'])} s missions, control at {_values(flown['control_rate_hz'])} Hz.",
        f"Configuration 2 and 4 delay: {_values(flown['delays_s'])} s ({results['delay_s_note']}).",
        f"Random starts: {seeds} seeds, uniform in a {results['random_within_m']:g} m disc, uniform headings.",
        "",
        "## J per configuration and law",
        "",
        "| law | configuration | J paper-like (centroid + vehicles) | J random: mean ± std [min, max] | ratio of means to config. 1 | J at dt/2: paper-like, random mean | J with a 1 µm perturbation | late centroid error (t ≥ 200 s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for law, configs in results["configurations"].items():
        reference = configs["periodic"]["random"]["J"]["mean"]
        for config, entry in configs.items():
            p = entry["paper_like"]
            r = entry["random"]["J"]
            half = entry.get("half_dt")
            half_text = (f"{half['paper_like']['J']:.2f}, {half['random']['J']['mean']:.2f}" if half else "not run")
            lines.append(
                f"| {law} | {TITLES[config]} | {p['J']:.2f} ({p['J_centroid']:.2f} + {p['J_vehicles']:.2f}) | "
                f"{r['mean']:.2f} ± {r['std']:.2f} [{r['min']:.2f}, {r['max']:.2f}] | {r['mean'] / reference:.2f} | "
                f"{half_text} | {entry['perturbed_1um']['J']:.2f} ({(entry['perturbed_1um']['J'] / p['J'] - 1) * 100:+.1f} %) | "
                f"{entry['paper_like_late_centroid_error_m']:.2f} m |"
            )
    fig8 = results["fig8"]
    for law, rows in fig8["J"].items():
        lines += ["", f"## Fig. 8 grid, {law}: J (rows: delay s, columns: tau s; {fig8['base']})", "",
                  "| delay \\ tau | " + " | ".join(f"{t:g}" for t in fig8["taus_s"]) + " |",
                  "|---" * (len(fig8["taus_s"]) + 1) + "|"]
        for delay, row in zip(fig8["delays_s"], rows):
            lines.append(f"| {delay:g} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    lines += [
        "",
        "## Stationary target, beacon law, ideal communication: what the team converges to",
        "",
        f"Last {flown['splay_window_s']:g} s of {_values(flown['splay_duration_s'])} s missions.  The paper claims "
        f"the splay state (one circle of radius V/omega0 = {_values(flown['splay_radius_m'])} m, "
        "equal phase gaps 2 pi / N).",
        "",
        "| N | seed | centroid error (m) | mean radius (m) | spread of radii (m) | radius wobble (m) | worst phase-gap error (rad) | clockwise |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in results["splay"]:
        lines.append(
            f"| {s['vehicles']} | {s['seed']} | {s['centroid_error_m']:.3f} | {s['mean_radius_m']:.3f} | "
            f"{s['radius_spread_m']:.3f} | {s['radius_wobble_m']:.3f} | {s['phase_gap_error_rad']:.3f} | {s['clockwise']} |"
        )
    return "\n".join(lines) + "\n"
