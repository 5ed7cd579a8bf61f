"""The ``swarmtrack`` command line.

    swarmtrack sim MISSION.yaml [MORE.yaml ...] [--json]   fly missions in-process, print J
    swarmtrack paper [--out DIR] [--seeds N]               reproduce the paper's study
    swarmtrack sweep SPEC.yaml [--scheduler ADDRESS]       a parameter sweep on Dask
    swarmtrack campaign SPEC.yaml [--scheduler ADDRESS]    many multi-process missions on Dask
    swarmtrack sitl vehicle|target ...                     the SITL processes (see sitl/cli.py)
    swarmtrack keygen FILE                                 a fresh MAVLink 2 signing key (mode 0600)
    swarmtrack view RUN [--headless --screenshot F.png]    open a run's recording in the rerun viewer
    swarmtrack calibrate RUN_DIR [--out FILE]              fit each vehicle's response from a run's tlog

Errors in mission files or flags print one line and exit with status 2; Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from gcs.hosts import HOST_LAYOUTS, SWARM_LINKS
from gcs.progress import Progress
from sitl.cli import add_sitl_commands
from vehicle_agent.command_line import OneLineParser
from sitl.relay_cli import add_relay_command
from vehicle_agent import arguments
from vehicle_agent.cli import add_agent_command, add_keygen_command, add_mission_clock_flag, add_on_stop_flags, \
    add_signing_key_flag
from vehicle_agent.links import ConnectionStringError
from vehicle_agent.mission import MissionError, load_mission
from vehicle_agent.process import enable_stack_dumps
from vehicle_agent.conventions import EXIT_INTERRUPTED, EXIT_USAGE

#: ``mission run --autopilot`` (gcs.mission_plan.AUTOPILOTS, without importing it here).
AUTOPILOT_CHOICES = ("kinematic", "ardupilot-copter", "ardupilot-plane", "px4-copter", "px4-plane")


class _Phases:
    """Progress of one phase after another (``progress_factory`` of :func:`gcs.paper.run_study`),
    on stderr; nothing when ``enabled`` is False."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._phase: Progress | None = None

    def __call__(self, total: int, label: str) -> Callable[[int], None]:
        self.close()
        phase = self._phase = Progress(total, label, "steps", enabled=self.enabled)

        def update(steps: int) -> None:
            phase.update(steps)
            if phase.done >= phase.total:
                phase.close()

        return update

    def close(self) -> None:
        if self._phase is not None:
            self._phase.close()
            self._phase = None


def _add_engine_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--engine", choices=("auto", "numpy", "numba"), default="auto",
                        help="the simulator's engine: numba compiles its step loop (same results, several times "
                             "faster, needs pip install 'swarmtrack[fast]'; the first run compiles it, about 20 s); "
                             "auto uses numba when installed (default: %(default)s)")


def _engine(name: str) -> str:
    """``--engine``, checked before any work: one line if the numba engine cannot run here.
    ``auto`` stays ``auto`` (the simulator then picks per group: numpy for radio missions)."""
    from sitl.simulator import resolve_engine

    try:
        resolve_engine(name)
        return name
    except RuntimeError as error:
        raise MissionError("--engine", "", str(error)) from None


def _cmd_sim(args: argparse.Namespace) -> int:
    from sitl.simulator import engine_refusal, simulate, work_units

    engine = _engine(args.engine)
    missions = [load_mission(path) for path in args.missions]
    if problem := engine_refusal(engine, missions):
        raise MissionError("--engine", "", problem)
    progress = _Phases(enabled=not args.quiet)
    results = simulate(missions, record=False, progress=progress(work_units(missions), "simulating"),
                       engine=engine)
    progress.close()
    summaries = [r.summary() for r in results]
    if args.json:
        print(json.dumps(summaries[0] if len(summaries) == 1 else summaries, indent=2))
    else:
        for s in summaries:
            print(f"{s['source']}: J = {s['J']:.4f}  (centroid {s['J_centroid']:.4f} + vehicles {s['J_vehicles']:.4f})"
                  f"  law {s['law']}, {s['vehicles']} vehicles")
            if radio := s.get("radio"):
                print(f"  radio: {radio['offered_bytes_per_s_per_vehicle']:.0f} bytes/s per vehicle, channel asked for "
                      f"{100 * radio['offered_airtime_share']:.0f} % of its airtime, {radio['dropped_queue']} of "
                      f"{radio['frames']} frames dropped by full buffers, {radio['lost_range']} copies lost to range, "
                      f"longest wait {radio['max_wait_s']:.2f} s")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import yaml

    from gcs.calibration import CalibrationError, calibrate, calibrated_mission, calibration_block, table, to_dict

    path = Path(args.run_path)
    try:
        mission, fits, problems = calibrate(path, Path(args.mission) if args.mission else None)
    except CalibrationError as error:
        print(f"swarmtrack: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    if not fits:
        print(f"swarmtrack: error: {path}: no vehicle could be fitted: {next(iter(problems.values()))}", file=sys.stderr)
        return EXIT_USAGE
    comparison = _calibrated_j(path, mission, fits)
    if args.whole_mission:
        text = yaml.safe_dump(calibrated_mission(mission, fits).to_dict(), sort_keys=False)
    else:
        text = yaml.safe_dump({"vehicles": {"calibration": calibration_block(fits)}}, sort_keys=False)
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    if args.json:
        print(json.dumps({**to_dict(fits, problems), "calibration": calibration_block(fits), "J": comparison,
                          "out": args.out}, indent=2))
    else:
        print(table(fits, problems))
        if comparison:
            print(f"simulator as flown (the run's start states): J {comparison['J_sim_file']:.3f} with the file's "
                  f"dynamics, {comparison['J_sim_calibrated']:.3f} calibrated; the run's J {comparison['J_run']:.3f}")
        print(f"wrote {args.out}" if args.out else text, end="\n" if args.out else "")
    for problem in problems.values():
        print(f"swarmtrack: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _calibrated_j(path: Path, mission, fits) -> dict | None:
    """The simulator from a run folder's own start states (``cost.json``), with the file's dynamics
    and calibrated, beside the run's J; None without them."""
    from gcs.calibration import calibrated_mission
    from gcs.fidelity import flown_starts
    from gcs.mission_summary import read_json
    from sitl.simulator import simulate
    from vehicle_agent.mission import with_overrides

    cost = read_json(path / "cost.json") if path.is_dir() else {}
    initial = flown_starts(mission, cost) if cost.get("J") is not None else None
    if initial is None:
        return None
    start = with_overrides(mission, {"vehicles.initial": initial})
    plain, calibrated = simulate([start, calibrated_mission(start, fits)], record=False)
    return {"J_run": cost["J"], "J_sim_file": plain.J, "J_sim_calibrated": calibrated.J}


def _cmd_paper(args: argparse.Namespace) -> int:
    from gcs.paper import run_study

    if args.seeds < 2:
        raise MissionError("--seeds", "", f"must be at least 2 for a spread, got {args.seeds}")
    engine = _engine(args.engine)
    started = time.monotonic()
    progress = _Phases(enabled=not args.quiet)
    results = run_study(Path(args.out), Path(args.missions), seeds=args.seeds, dt_check=not args.no_dt_check,
                        progress_factory=progress, engine=engine)
    progress.close()
    out = Path(args.out)
    print(f"paper study written to {out}/ in {time.monotonic() - started:.0f} s: fig1.png ... fig8.png, "
          "results.md, results.json")
    for law, configs in results["configurations"].items():
        row = ", ".join(f"{c} {e['paper_like']['J']:.2f} (mean {e['random']['J']['mean']:.2f})"
                        for c, e in configs.items())
        print(f"  {law}: J {row}")
    return 0


def _cmd_radio_study(args: argparse.Namespace) -> int:
    from gcs.radio_study import run_radio_study

    if args.seeds < 2:
        raise MissionError("--seeds", "", f"must be at least 2 for a spread, got {args.seeds}")
    load_mission(args.mission)  # (a bad file: one line before any work)
    started = time.monotonic()
    progress = _Phases(enabled=not args.quiet)
    results = run_radio_study(Path(args.out), Path(args.mission), seeds=args.seeds, progress_factory=progress,
                              team_sizes=args.teams, periods_s=args.periods, period_team=args.period_team)
    progress.close()
    print(f"radio study written to {args.out}/ in {time.monotonic() - started:.0f} s: radio_team.png, "
          "radio_period.png, radio.md, radio.json")
    for message, c in results["capacity"].items():
        print(f"  {message} ({c['frame_bytes']} bytes): the channel carries {c['largest_team']} vehicles at "
              f"{results['period_s']:g} s; one more asks for {100 * c['one_more']['radio']['offered_airtime_share']:.0f} % "
              f"of its airtime")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from gcs.sweep import sweep_command

    return sweep_command(args.spec, out=args.out, scheduler=args.scheduler, workers=args.workers,
                         batch_missions=args.batch_missions, dry_run=args.dry_run, progress=not args.quiet)


def _cmd_campaign(args: argparse.Namespace) -> int:
    from gcs.campaign import campaign_command

    return campaign_command(args.spec, out=args.out, scheduler=args.scheduler, workers=args.workers,
                            dry_run=args.dry_run, progress=not args.quiet)


def _at_least_one(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(text)


def _cmd_mission_run(args: argparse.Namespace) -> int:
    from gcs.mission_plan import with_signing_key
    from gcs.mission_runner import run_mission

    mission = with_signing_key(load_mission(args.mission), args.signing_key)  # a bad key stops here, exit 2
    out = Path(args.out) if args.out else Path("logs") / f"{mission.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    summary, status = run_mission(mission, Path(args.mission), out, speedup=args.speedup, progress=not args.quiet,
                                  keep_going=args.keep_going, restart_after_s=args.restart_after_s,
                                  autopilot=args.autopilot, sitl=args.sitl, on_stop=args.on_stop,
                                  stop_timeout_s=args.stop_timeout_s, over_budget=args.over_budget,
                                  hosts=args.hosts, swarm_link=args.swarm_link, clock=args.clock,
                                  clock_offsets_s=args.test_clock_offsets_s)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    for dead in summary["died"]:
        if dead["restarted_mission_s"] is not None:
            print(f"swarmtrack: warning: {dead['process']} died (exit {dead['exit_code']}) at mission time "
                  f"{dead['died_mission_s']:.1f} s and was restarted at {dead['restarted_mission_s']:.1f} s; "
                  f"see {dead['log']}", file=sys.stderr)
        else:
            print(f"swarmtrack: error: {dead['process']} died (exit {dead['exit_code']}) at mission time "
                  f"{dead['died_mission_s']:.1f} s; see {dead['log']}", file=sys.stderr)
    return status


def _cmd_mission_stop(args: argparse.Namespace) -> int:
    from gcs.mission_runner import stop_run

    summary = stop_run(Path(args.run_dir), timeout_s=args.timeout_s)
    lines = _team_stop_lines(summary) if summary else []
    print("\n".join(lines) if lines else f"stopped the processes of {args.run_dir} (no summary.json with a team stop)")
    return 0


def format_summary(summary: dict) -> str:
    def number(value, fmt="{:.3f}"):
        return fmt.format(value) if isinstance(value, (int, float)) else "n/a"

    relay = summary.get("relay") or {}
    totals = relay.get("totals", {})
    delay = relay.get("delay_error_ms", {})
    lines = [
        f"mission {summary['name']}: {'completed' if summary['completed'] else 'INCOMPLETE'} in {summary['wall_time_s']:.1f} s "
        f"wall (speedup {summary['speedup']:g}), {summary['vehicles']} vehicles"
        f"{'' if summary.get('autopilot', 'kinematic') == 'kinematic' else ' (' + summary['autopilot'] + ' SITL)'}, {summary['law']} law, "
        f"{summary['estimator']} estimator",
        f"  J = {number(summary['J'])}  (centroid {number(summary['J_centroid'])} + vehicles {number(summary['J_vehicles'])})"
        + ("" if summary.get("J_complete") else "  NOT the mission's J: the recording is incomplete"),
        *(f"  warning: {warning}" for warning in summary.get("warnings") or ()),
        *_as_flown_lines(summary),
        *_fidelity_lines(summary),
        *_message_lines(summary, totals, delay, number),
        *_swarm_link_lines(summary),
        *_clock_lines(summary),
        *_signing_lines(summary),
        *_separation_lines(summary),
        *_ladder_lines(summary),
        *_team_stop_lines(summary),
        *_budget_lines(summary),
        f"  logs: {Path(summary['files']['summary.json']).parent}/ (mission.rrd, mission.tlog, summary.json, mission.yaml)",
    ]
    return "\n".join(lines)


def _message_lines(summary: dict, totals: dict, delay: dict, number) -> list[str]:
    """The relay's delivery figures, or with no relay what the agents' group link carried."""
    group = summary.get("group_link")
    if group:
        hosts = (summary.get("hosts") or {}).get("layout", "one")
        where = "a host per vehicle (netns)" if hosts == "netns" else "one host"
        return [f"  messages: no relay, {group['link']} on {where}: {group['messages_out']} sent, "
                f"{group['messages_in']} heard from peers ({group['used']} used, {group['rejected']} rejected), "
                f"{group['echoes']} own echoes dropped"]
    return [f"  messages: received {totals.get('received', 'n/a')}, delivered {totals.get('delivered', 'n/a')}, "
            f"dropped by the radio's loss {totals.get('dropped_loss', 'n/a')}; delivery error median "
            f"{number(delay.get('median'))} ms, p99 {number(delay.get('p99'))} ms"]


def _clock_lines(summary: dict) -> list[str]:
    """The agents' mission clocks: where from, the corrections made, and the quickest a peer's
    state came (its network delay plus how far the clocks disagree), when worth saying: a
    correction over 10 ms (more than our SITL's own SYSTEM_TIME step), or a deliberate host-clock error."""
    clocks = {name: c for name, c in (summary.get("clocks") or {}).items() if c}
    if not any(abs(c.get("correction_s") or 0.0) > 0.01 or c.get("host_offset_s") for c in clocks.values()):
        return []
    parts = []
    for name, c in sorted(clocks.items()):
        delays = [v for v in (c.get("peer_delay_min_s") or {}).values()]
        seen = f", peers' states >= {min(delays):.3f} s old" if delays else ""
        fix = "as it is" if c.get("correction_s") is None else f"corrected by {c['correction_s']:+.3f} s"
        parts.append(f"{name} {fix}{seen}")
    return ["  clocks (from " + ", ".join(sorted({c['source'] for c in clocks.values()})) + "): " + "; ".join(parts)]


def _swarm_link_lines(summary: dict) -> list[str]:
    link = summary.get("swarm_link") or {}
    if link.get("mean_offered_bytes_per_s") is None:
        return []
    lines = [f"  swarm link: {link['mean_offered_bytes_per_s']:.0f} bytes/s per vehicle ({link['state_message']} state message)"]
    radio = link.get("radio")
    if radio:
        lines[0] += (f"; radio channel asked for {100 * radio['offered_airtime_share']:.0f} % of its airtime, "
                     f"{radio['dropped_queue']} of {radio['frames']} frames dropped by full buffers, "
                     f"{radio['dropped_range']} copies lost to range, longest wait {radio['max_wait_s']:.2f} s")
    return lines


def _as_flown_lines(summary: dict) -> list[str]:
    """Real autopilots: the simulator on the mission as flown (its real start states)."""
    flown = summary.get("as_flown")
    if not flown:
        return []
    ratio = flown["J_ratio"]
    if flown.get("calibration"):
        dynamics = f"dynamics {flown['dynamics_from']}, mean lag {flown['steering_tau_s']:g} s"
        table = f", with the airframe's table lag {flown['table_steering_tau_s']:g} s: {flown['J_sim_table_tau']:.3f}"
    else:
        dynamics = f"steering lag {flown['steering_tau_s']:g} s from {flown['steering_tau_from']}"
        table = ""
    return [f"  simulator on the mission as flown (start states at t = {flown['first_sample_s']:g} s, {dynamics}): "
            f"J = {flown['J_sim']:.3f}" + (f", stack/sim {ratio:.3f}" if ratio else "")
            + f" (with the file's lag {flown['file_steering_tau_s']:g} s: {flown['J_sim_file_tau']:.3f}{table});"
            f" on the mission file's starts J = {flown['J_sim_mission_file']:.3f}"]


def _fidelity_lines(summary: dict) -> list[str]:
    """The run judged by a distribution (``gcs.fidelity``): the simulator's J from starts moved as
    much as this run moved them, and whether the stack's J is inside its 5-95 % range."""
    fid = summary.get("fidelity")
    if not fid:
        return []
    moved = fid["perturbation"]
    verdict = {True: "inside it", False: "OUTSIDE it", None: "no J to judge"}[fid["J_within"]]
    return [f"  fidelity: the simulator from {fid['samples']} starts moved as this run moved them "
            f"({1000 * moved['position_sigma_m']:.1f} mm, {1000 * moved['heading_sigma_rad']:.1f} mrad: measured over "
            f"its first {moved['early_window_s']:g} s): J {fid['J_sim_p5']:.3f} .. {fid['J_sim_p95']:.3f} (5-95 %), "
            f"median {fid['J_sim_median']:.3f}; the stack's J is {verdict}"
            + ("" if not fid.get("dynamics_mismatch") else
               f" (but the stack strayed {moved['early_residual_m']:.2f} m from the simulator in {moved['early_window_s']:g} s: "
               "the simulator's dynamics are not this vehicle's, so the range is wide and says little)")]


def _ladder_lines(summary: dict) -> list[str]:
    """The target-loss ladder and the peer-loss figures, per agent that climbed it or flew alone."""
    lines = []
    for name, agent in sorted((summary.get("agents") or {}).items()):
        events = ((agent or {}).get("target_lost") or {}).get("events") or []
        alone_s = (agent or {}).get("alone_s") or 0.0
        if not events and not alone_s:
            continue
        steps = ", ".join(f"{e['step']} at {e['mission_s']:.1f} s" for e in events)
        lines.append(f"  {name}: target lost: {steps or 'never'}" + (f"; flew alone {alone_s:.1f} s" if alone_s else ""))
    return lines


def _separation_lines(summary: dict) -> list[str]:
    """How close two vehicles came (3D, at the cost samples: ``gcs.separation``)."""
    separation = summary.get("separation") or {}
    closest = separation.get("closest")
    if not closest:
        return []
    passes = separation["passes_below_min"]
    return [f"  separation: closest {closest['distance_m']:.1f} m (vehicles {closest['pair']}, {closest['horizontal_m']:.1f} m "
            f"apart horizontally, at t = {closest['time_s']:.1f} s); {passes} pass{'es' if passes != 1 else ''} below "
            f"safety.min_separation_m {separation['min_separation_m']:g} m"
            + ("" if not passes else " (collision avoidance is not part of the laws: docs/safety.md)")]


def _budget_lines(summary: dict) -> list[str]:
    """CPU: predicted before the start (``gcs.budget``) beside what the processes used in flight."""
    budget = summary.get("budget")
    if not budget:
        return []
    measured = budget.get("measured_cores")
    line = (f"  CPU: predicted {budget['predicted_cores']:.2f} of {budget['cores']} cores"
            + ("" if budget["complete"] else " (the autopilots' SITL not counted)")
            + ("" if measured is None else f", used {measured:.2f} in flight"))
    if not budget["fits"] and budget["complete"]:
        line += f" (OVER the {budget['fit_cores']:g} a team fits in: flown with --over-budget)"
    return [line]


def _team_stop_lines(summary: dict) -> list[str]:
    """The team stop: how many vehicles' autopilots confirmed the safe mode, and which did not."""
    stop = summary.get("team_stop")
    if not stop or not stop["vehicles"]:
        return []
    n = len(stop["vehicles"])
    modes = sorted({entry["mode"] for entry in stop["vehicles"].values() if entry and entry.get("mode")})
    line = (f"  team stop ({', '.join(stop['actions']) or 'none'}: {', '.join(modes) or '-'}): "
            f"{stop['confirmed']} of {n} confirmed by their HEARTBEAT")
    if stop["slowest_wall_s"] is not None:
        line += f", the slowest after {stop['slowest_wall_s']:.1f} s"
    others = [f"{name} {'left alone: ' + entry['skipped'] if entry and entry.get('skipped') else 'NOT CONFIRMED' if entry else 'no report'}"
              for name, entry in stop["vehicles"].items() if not (entry and entry.get("confirmed"))]
    return [line + (f"; {', '.join(others)}" if others else "")]


def _signing_lines(summary: dict) -> list[str]:
    """The summary's signing line: the key id and what the agents refused for its signature."""
    signing = summary.get("signing")
    if not signing:
        return []
    refused = {reason: 0 for reason in ("unsigned", "bad_signature", "replay")}
    for name, entry in summary["processes"].items():
        rejected = ((entry or {}).get("input") or {}).get("rejected_by_reason", {})
        if name.startswith("agent"):
            for reason in refused:
                refused[reason] += rejected.get(reason, 0)
    counts = ", ".join(f"{reason} {n}" for reason, n in refused.items())
    return [f"  signing: key id {signing['key_id']} ({signing['key_file']}); agents refused {counts}"]


def build_parser() -> argparse.ArgumentParser:
    from gcs.paper import DEFAULT_MISSIONS_DIR
    from gcs.radio_study import PERIOD_TEAM, PERIODS_S, TEAM_SIZES
    from gcs.campaign import CAMPAIGN_DESCRIPTION, CAMPAIGN_EXAMPLE
    from gcs.sweep import SPEC_EXAMPLE, SWEEP_DESCRIPTION

    parser = OneLineParser(
        prog="swarmtrack",
        description="Cooperative target tracking by a UAV team under limited communication: "
        "in-process simulation and the seed paper's study.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True

    sim = sub.add_parser("sim", help="fly mission files in the in-process simulator and print their cost",
                         description="Fly one or more mission files as one vectorised batch and print, for each, "
                         "the cost J of eq. (29) and its centroid and vehicle terms.")
    sim.add_argument("missions", nargs="+", metavar="MISSION.yaml", help="mission files (see missions/)")
    sim.add_argument("--json", action="store_true", help="print JSON: an object, or a list for several files")
    sim.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_engine_argument(sim)
    sim.set_defaults(run=_cmd_sim)

    paper = sub.add_parser("paper", help="reproduce the paper's study: Figs. 1-8, results.md, results.json",
                           description="Fly the paper's scenarios (missions/paper/), from the paper-like start and "
                           "from random starts, at dt and dt/2, the Fig. 8 grid and the stationary-target splay check; "
                           "write fig1.png ... fig8.png, results.md and results.json.")
    paper.add_argument("--out", default="logs/paper", help="output folder (default: %(default)s)")
    paper.add_argument("--seeds", type=int, default=20, help="random starts per configuration (default: %(default)s)")
    paper.add_argument("--missions", default=str(DEFAULT_MISSIONS_DIR),
                       help="folder holding paper/*.yaml (default: the shipped missions/)")
    paper.add_argument("--no-dt-check", action="store_true", help="skip the second pass at dt/2 (faster)")
    paper.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    _add_engine_argument(paper)
    paper.set_defaults(run=_cmd_paper)

    radio = sub.add_parser("radio-study", help="what a team's radio carries: J against team size and period",
                           description="With the radio model (comms.radio) of the base mission (a 64 kbit/s SiK-class "
                           "channel): J against team size (3 to 40) for both state messages and both estimators, J "
                           "against broadcast period at N = 20, and the largest team the channel carries at 1 Hz; "
                           "write radio_team.png, radio_period.png, radio.md and radio.json (about 7 minutes on 2 cores).")
    radio.add_argument("--out", default="logs/radio", help="output folder (default: %(default)s)")
    radio.add_argument("--mission", default=str(DEFAULT_MISSIONS_DIR / "radio" / "sik-64k.yaml"), metavar="FILE",
                       help="base mission, with comms.radio (default: the shipped missions/radio/sik-64k.yaml)")
    radio.add_argument("--seeds", type=int, default=4, help="random starts per point (default: %(default)s)")
    radio.add_argument("--teams", type=arguments.comma_separated(int, "team sizes", lambda n: n >= 2, "at least 2"),
                       default=TEAM_SIZES, metavar="N,N,...",
                       help=f"team sizes of the first curve (default: {','.join(map(str, TEAM_SIZES))})")
    radio.add_argument("--periods", type=arguments.comma_separated(float, "periods", lambda p: p > 0, "> 0 s"),
                       default=PERIODS_S, metavar="S,S,...",
                       help=f"broadcast periods of the second curve (default: {','.join(f'{p:g}' for p in PERIODS_S)})")
    radio.add_argument("--period-team", type=_at_least_one, default=PERIOD_TEAM, metavar="N",
                       help="team size of the second curve (default: %(default)s)")
    radio.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    radio.set_defaults(run=_cmd_radio_study)

    sweep = sub.add_parser("sweep", help="a grid or random sample over mission keys, on all cores or a Dask cluster",
                           description=SWEEP_DESCRIPTION, epilog=SPEC_EXAMPLE,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    sweep.add_argument("spec", metavar="SPEC.yaml", help="sweep spec file")
    sweep.add_argument("--out", metavar="DIR", help="output folder (default: logs/sweep-<name>-<date>-<time>)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on this Dask scheduler, e.g. tcp://127.0.0.1:8786 (its workers need swarmtrack "
                       "installed); default: a local cluster, one worker process per core")
    sweep.add_argument("--workers", type=_at_least_one, metavar="N", help="local cluster size (default: every core)")
    sweep.add_argument("--batch-missions", type=_at_least_one, metavar="M",
                       help="at most M missions per task (default: the spec's batch_missions, else each group of "
                       "equal dt, duration and team size split evenly over the workers, at most 256)")
    sweep.add_argument("--dry-run", action="store_true",
                       help="validate and expand the spec, print the count, run nothing")
    sweep.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(run=_cmd_sweep)

    calibrate = sub.add_parser(
        "calibrate", help="fit each vehicle's response from a run's tlog: a vehicles.calibration block",
        description="From a run folder's mission.tlog (or a .tlog with --mission), fit per vehicle how it answered its "
        "agent: the course rate against the commanded turn rate (steering lag tau of eq. (31), gain, dead time, bias) "
        "and its ground speed (mean, and the ramp from a hover start); print the table and the simulator's J on the "
        "run's starts with and without it, and write the mission file's vehicles.calibration block (docs/fidelity.md). "
        "Exit status 1 if a vehicle could not be fitted (the others are written), 2 if none could.")
    calibrate.add_argument("run_path", metavar="RUN_DIR|FILE.tlog", help="a `mission run` folder, or a tlog")
    calibrate.add_argument("--mission", metavar="FILE", help="the mission flown (default: mission.yaml beside the tlog)")
    calibrate.add_argument("--out", metavar="FILE", help="write the YAML here (default: print it)")
    calibrate.add_argument("--whole-mission", action="store_true",
                           help="write the whole resolved mission with the block added, not the block alone")
    calibrate.add_argument("--json", action="store_true", help="print the fits as JSON")
    calibrate.set_defaults(run=_cmd_calibrate)

    campaign = sub.add_parser("campaign", help="many multi-process missions (repeats, perturbed starts, real "
                              "autopilots) on a Dask cluster, beside the simulator",
                              description=CAMPAIGN_DESCRIPTION, epilog=CAMPAIGN_EXAMPLE,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    campaign.add_argument("spec", metavar="SPEC.yaml", help="campaign spec file")
    campaign.add_argument("--out", metavar="DIR", help="output folder, also where a campaign resumes "
                          "(default: logs/campaign-<name>)")
    campaign.add_argument("--scheduler", metavar="ADDRESS",
                          help="run on this Dask scheduler, e.g. tcp://HOST:8786, whose workers were started with "
                          "--nthreads 1 --resources mission=1 and see OUT at the same path; default: a local cluster")
    campaign.add_argument("--workers", type=_at_least_one, metavar="N",
                          help="local cluster size: missions flown at once (default: every core)")
    campaign.add_argument("--dry-run", action="store_true",
                          help="validate the spec, print the runs and how many are already done, fly nothing")
    campaign.add_argument("-q", "--quiet", action="store_true", help="no progress line per finished run")
    campaign.set_defaults(run=_cmd_campaign)

    add_agent_command(sub)
    add_relay_command(sub)
    add_keygen_command(sub)
    # The logger and the replay bring in rerun: they parse their own flags (see main), so that
    # no other command pays for importing it.  These entries are for the command list.
    for name, text in DELEGATED_HELP.items():
        sub.add_parser(name, help=text, add_help=False)

    mission = sub.add_parser("mission", help="multi-process SITL missions",
                             description="Run whole missions: every vehicle, agent, the target, the relay "
                             "and the logger as separate processes.")
    mission_sub = mission.add_subparsers(dest="mission_command", metavar="ACTION", parser_class=OneLineParser)
    mission_sub.required = True
    run = mission_sub.add_parser("run", help="run a mission file as a multi-process SITL mission",
                                 description="Start the target emulator, the relay, N SITL vehicles, N agents and "
                                 "the logger; show progress in mission time; stop everything at the end, on Ctrl-C or "
                                 "when a child dies (unless --keep-going); write mission.rrd, mission.tlog, summary.json and the resolved "
                                 "mission to the run folder and print a summary. OUT/processes.json lists every child "
                                 "(pid, command line, log); children die with the runner. Exit status: 0 flown and recorded whole; 1 a death "
                                 "stopped it, or a child was down at the end; 2 a mission or flag it cannot run; 3 flown to its "
                                 "end but the recording has gaps, so its J is not the mission's (summary.json: J_complete, "
                                 "warnings); 130 interrupted.")
    run.add_argument("mission", metavar="MISSION.yaml")
    run.add_argument("--speedup", type=arguments.positive, default=1.0, help="mission time / wall time (default: %(default)s)")
    run.add_argument("--out", default=None, metavar="DIR", help="run folder (default: logs/<name>-<date>-<time>)")
    run.add_argument("--keep-going", action="store_true",
                     help="a child that dies is recorded (summary.json: died, with its mission time) and the others "
                     "fly on; the exit status is 1 if one is still down at the end (the logger's death always stops "
                     "the mission)")
    run.add_argument("--restart-after-s", type=arguments.non_negative, default=None, metavar="S",
                     help="implies --keep-going: start a dead child again S mission seconds after its death, with "
                     "its command line (at most 3 times; a SITL vehicle where it last was); never the logger")
    run.add_argument("--sitl", choices=("processes", "fleet"), default="processes",
                     help="our SITL vehicles: one process each, or all in one `sitl fleet` process, each still on "
                          "its own links and sysid (less CPU for large teams) (default: %(default)s)")
    run.add_argument("--autopilot", choices=list(AUTOPILOT_CHOICES), default="kinematic",
                     help="what flies the vehicles: kinematic (our SITL, default), or real autopilot SITL: "
                     "ardupilot-copter, ardupilot-plane (SWARMTRACK_ARDUPILOT_DIR), px4-copter, px4-plane "
                     "(SWARMTRACK_PX4_DIR); one instance per vehicle, started at its initial state, in real time")
    run.add_argument("--over-budget", action="store_true",
                     help="fly a team even if its predicted CPU does not fit this machine's cores (without it, such a "
                     "team is refused before anything starts, with what would fit: docs/performance.md)")
    run.add_argument("--hosts", choices=HOST_LAYOUTS, default="one",
                     help="one: every process on this machine (default); netns: each vehicle (its autopilot and "
                     "agent) on a host of its own, the logger and target on a ground host, joined by a bridge, as "
                     "companion computers on one network (Linux network namespaces, root only; removed at the end)")
    run.add_argument("--swarm-link", choices=SWARM_LINKS, default="relay",
                     help="relay: the agents send through the relay, which applies the mission's delay and loss "
                     "(default); broadcast, multicast (netns only): no relay, each agent sends to the whole "
                     "network (the mission's comms delay, jitter and loss must be 0)")
    run.add_argument("--json", action="store_true", help="print summary.json instead of the text summary")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_signing_key_flag(run)
    add_mission_clock_flag(run)
    run.add_argument("--test-clock-offsets-s", type=arguments.comma_separated(float, "seconds", math.isfinite, "finite"),
                     default=(), help=argparse.SUPPRESS)  # (tests: agent k's host clock this wrong)
    add_on_stop_flags(run)
    run.set_defaults(run=_cmd_mission_run)
    stop = mission_sub.add_parser("stop", help="stop a running mission: its team first, then its processes",
                                  description="Stop the mission running in RUN_DIR (started by `mission run`, "
                                  "here or in another terminal): SIGTERM its runner, which puts every vehicle in its "
                                  "--on-stop mode and waits for each HEARTBEAT to confirm it before it stops the "
                                  "processes, as on Ctrl-C. If the runner is gone, each agent left is stopped the same way "
                                  "(each puts its own vehicle in its mode first). Prints the team stop from summary.json.")
    stop.add_argument("run_dir", metavar="RUN_DIR", help="the run folder (holds processes.json)")
    stop.add_argument("--timeout-s", type=arguments.positive, default=90.0,
                      help="how long to wait for the run to end (wall s, default: %(default)s)")
    stop.set_defaults(run=_cmd_mission_stop)

    sitl = sub.add_parser("sitl", help="SITL processes: a simulated aircraft, the ground target",
                          description="Software-in-the-loop processes that stand in for the world.")
    sitl_sub = sitl.add_subparsers(dest="sitl_command", metavar="PROCESS", parser_class=OneLineParser)
    sitl_sub.required = True
    add_sitl_commands(sitl_sub)
    return parser


DELEGATED_HELP = {
    "logger": "the mission logger: mission.tlog, mission.rrd (rerun) and cost.json from live MAVLink",
    "replay": "rebuild mission.rrd (and the cost) from a mission.tlog",
    "view": "open a run's mission.rrd in the rerun viewer, following the newest data (or --headless --screenshot)",
}


def _delegated(command: str, rest: list[str]) -> int:
    if command == "logger":
        from gcs.logger_process import main as logger_main

        return logger_main(rest, prog="swarmtrack logger")
    if command == "view":
        from gcs.viewer import main as view_main

        return view_main(rest)
    from gcs.replay import main as replay_main

    return replay_main(rest, prog="swarmtrack replay")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATED_HELP:
        return _delegated(argv[0], argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    enable_stack_dumps()  # kill -USR1 PID: where a stuck command is
    try:
        return args.run(args)
    except (MissionError, ConnectionStringError) as error:
        print(f"swarmtrack: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("swarmtrack: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
