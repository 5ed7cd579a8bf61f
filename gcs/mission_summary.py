"""The summary of a finished ``swarmtrack mission run``: ``summary.json`` and what it prints.

It holds J and its terms, message counts, achieved delay, each process's exit, restarts and
``input``: what it received and dropped, from the ``--stats-file`` each child writes
(``OUT/processes/NAME.json``, the relay's ``OUT/relay.json``); each death with its times; each
agent's peer drops and rejoins, autopilot link losses, time alone, target-loss ladder and team
stop, and for a dead agent when the others dropped it and took it back (the gap); whether J is the
mission's (``data_warnings``), and for a real-autopilot mission the simulator on the mission as
flown (``as_flown``); and for every run the simulator's J distribution from starts perturbed as the
run perturbed them, with whether the stack's J lies in it (``fidelity``, ``gcs.fidelity``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from vehicle_agent.mission import Mission, with_overrides
from gcs.fidelity import fidelity, flown_starts
from sitl.radio import frames_airtime_s
from gcs.budget import Prediction, measured_cores
from gcs.mission_plan import MissionPlan, stats_path

if TYPE_CHECKING:  # (the runner imports this module)
    from gcs.mission_runner import MissionRun

#: The first-order steering lag tau (eq. (31)) fitted to each airframe's turn-rate step response
#: (``bench/autopilot_turn_response.py``), for the simulation of a real-autopilot mission as
#: flown when the run's own calibration (``gcs.calibration``) cannot be fitted; an airframe not
#: measured yet keeps the mission file's tau (the summary says which).
#: The course rate's fit with no dead time (eq. (31) as written: the direction of motion is what
#: the laws' heading is), 2026-12-18, ``docs/performance.md``: ArduCopter 0.81 +- 0.16 s, ArduPlane
#: 0.28 +- 0.09 s (not first-order: it overshoots and rings), PX4 quad 1.45 +- 0.25 s (its course
#: wanders about its yaw), PX4 plane 0.39 +- 0.04 s.
FITTED_TAU_S: dict[str, float] = {"ardupilot-copter": 0.81, "ardupilot-plane": 0.28, "px4-copter": 1.45,
                                  "px4-plane": 0.39}
AGENT_COUNTERS = ("phase", "flying_since_s", "pilot_takeovers", "peers_dropped", "peers_rejoined", "peer_events", "autopilot_link_losses",
                  "autopilot_link_recoveries", "setpoints_withheld", "own_sysid_heard", "fence_turns",
                  "alone_s", "target_lost")


def read_json(path: Path) -> dict:
    """A child's JSON file (stats, cost, relay), or {} where it is missing or unreadable (a child
    that died before its first write)."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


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


def as_flown(mission: Mission, cost: dict, autopilot: str, tlog: Path | None = None) -> dict | None:
    """The in-process simulator on the mission as a real-autopilot team flew it: from where every
    vehicle really was at the first cost sample (position, heading), with the dynamics fitted from
    this run's own ``tlog`` (``gcs.calibration``: per vehicle its lag, turn-rate gain, dead time,
    speed and hover-start ramp, as ``vehicles.calibration``) when every vehicle's fit succeeds, else
    with the airframe's steering lag fitted to its step response (``FITTED_TAU_S``) at the
    mission's speed, else the mission file's; ``dynamics_from`` says which (``calibration`` the
    block used, ``calibration_problems`` why not).  Its J beside the stack's, the mission file's,
    the file's lag's (``J_sim_file_tau``) and the table lag's (``J_sim_table_tau``), and the
    overrides that make the mission as flown from the file (``mission_overrides``: the reference
    the run's ``fidelity`` is judged by).  None without every vehicle's start state."""
    from sitl.simulator import simulate

    initial = flown_starts(mission, cost)
    if initial is None:
        return None
    table_tau_s = FITTED_TAU_S.get(autopilot, mission.vehicles.steering_tau_s)
    table_overrides = {"vehicles.initial": initial, "vehicles.steering_tau_s": table_tau_s}
    flown_table = with_overrides(mission, table_overrides)
    flown_file_tau = with_overrides(mission, {"vehicles.initial": initial})
    block, problems = None, {}
    if tlog is not None:
        from gcs.calibration import CalibrationError, calibrate, calibration_block

        try:
            _, fits, problems = calibrate(Path(tlog), mission=mission)
        except (CalibrationError, OSError, ValueError) as error:
            fits, problems = {}, {"run": str(error)}
        if fits and not problems:
            block = calibration_block(fits)
    if block is not None:
        overrides = {"vehicles.initial": initial, "vehicles.calibration": block}
        dynamics_from = "calibration fitted from this run's tlog"
    else:
        overrides = table_overrides
        dynamics_from = "fitted step response (FITTED_TAU_S)" if autopilot in FITTED_TAU_S else \
            "the mission file (not fitted yet)"
    flown = with_overrides(mission, overrides)
    sim_flown, sim_flown_file_tau, sim_table, sim_file = (
        r.summary() for r in simulate([flown, flown_file_tau, flown_table, mission], record=False))
    j_stack = cost.get("J")
    return {"start_states": cost.get("start_states"), "first_sample_s": cost.get("first_sample_s"),
            "steering_tau_s": table_tau_s if block is None else
            round(sum(entry["steering_tau_s"] for entry in block) / len(block), 3),
            "steering_tau_from": "fitted" if autopilot in FITTED_TAU_S or block else "the mission file (not fitted yet)",
            "dynamics_from": dynamics_from, "calibration": block,
            "calibration_problems": {str(k): v for k, v in problems.items()},
            "J_sim": sim_flown["J"], "J_sim_mission_file": sim_file["J"],
            "J_sim_file_tau": sim_flown_file_tau["J"], "file_steering_tau_s": mission.vehicles.steering_tau_s,
            "J_sim_table_tau": sim_table["J"], "table_steering_tau_s": table_tau_s,
            "J_ratio": None if not j_stack or not sim_flown["J"] else j_stack / sim_flown["J"],
            "mission_overrides": overrides}


def run_fidelity(mission: Mission, cost: dict, flown: dict | None) -> dict | None:
    """The run's ``fidelity`` (``gcs.fidelity``): judged against the mission as flown (``flown``,
    from :func:`as_flown`, on real autopilots: they start where they hovered or loitered) or, on
    our SITL, against the mission file, whose starts it starts on exactly (the logger's 10 Hz truth
    straddles the start, where the vehicles leave their hold, and would put them up to a truth
    period's travel off).  None without a J or without every vehicle's early track."""
    if cost.get("J") is None:
        return None
    if flown is None:
        return fidelity(mission, cost)
    return fidelity(with_overrides(mission, flown["mission_overrides"]), cost, mission)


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


#: A peer's quickest state more than this far (mission s) from the network's own delay: the
#: team's clocks disagree (or the network is not what the mission says).
CLOCK_DISAGREEMENT_S = 0.05


def clock_warnings(mission: Mission, plan: MissionPlan, clocks: dict[str, dict | None]) -> list[str]:
    """The agents whose peers' quickest states came sooner or later than the swarm link's own
    delay allows (the relay's ``comms.delay_s``; a group link's none) by over
    ``CLOCK_DISAGREEMENT_S``: their clocks and their peers' disagree, and the ages they gave the
    peers' states were wrong by that much; and the agents that used no state of a peer at all.
    (A serial radio's air delay is its own: only the peers never used are judged there.)"""
    link = "relay" if plan.layout is None else plan.layout.swarm_link
    expected_s = mission.comms.delay_s if link == "relay" else 0.0
    out = []
    for name, clock in sorted(clocks.items()):
        if clock is None:
            continue
        heard = clock.get("peer_delay_min_s") or {}
        never = [str(k) for k in sorted(mission.vehicle_sysids) if f"agent{k}" != name and str(k) not in heard]
        if never and mission.vehicle_count > 1:
            out.append(f"{name} used no state of peer{'s' if len(never) > 1 else ''} {', '.join(never)} (never heard, "
                       "or every one refused: from the future or too old for its clock)")
        for peer, delay_s in sorted(heard.items()):
            if link != "serial-radio" and abs(delay_s - expected_s) > CLOCK_DISAGREEMENT_S:
                out.append(f"{name}: the states of peer {peer} came at least {delay_s:.3f} s after their stamps, the "
                           f"swarm link's delay is {expected_s:g} s: their clocks disagree by about "
                           f"{delay_s - expected_s:+.3f} s of mission time")
    return out


def group_link_figures(plan: MissionPlan, stats: dict[str, dict]) -> dict | None:
    """A team with no relay (``gcs.hosts``: broadcast, multicast or a serial radio): what the
    agents' swarm links carried, summed over the agents (frames sent, own echoes dropped, peer
    frames heard and the peer states used), or None with the relay."""
    if plan.layout is None or plan.layout.swarm_link == "relay":
        return None
    links = []
    for child in plan.children:
        if child.name.startswith("agent"):
            swarm = child.argv[child.argv.index("--swarm") + 1]
            links.append(stats[child.name].get("links", {}).get(swarm, {}))
    total = {name: sum(link.get(name, 0) for link in links)
             for name in ("messages_out", "echoes", "messages_in", "used", "rejected", "bad_frames", "kernel_drops")}
    shown = plan.layout.swarm(plan.ports.get("swarm", 0)) or plan.layout.swarm_link
    return {"link": shown, "agents_reporting": sum(bool(link) for link in links), **total}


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


def budget_figures(prediction: Prediction | None, run: MissionRun) -> dict | None:
    """The CPU prediction made before the start (``gcs.budget``) beside what the processes used
    from mission time 0 to the end (cores per kind; None where not measured)."""
    if prediction is None:
        return None
    measured = None if run.cpu_at_start is None or run.cpu_at_end is None else \
        measured_cores(run.cpu_at_start, run.cpu_at_end)
    return {**prediction.to_dict(),
            "measured_cores": None if measured is None else round(sum(measured.values()), 3),
            "measured_cores_by_kind": None if measured is None else {k: round(v, 3) for k, v in measured.items()}}


def build_summary(mission: Mission, plan: MissionPlan, out_dir: Path, wall_s: float, interrupted: bool,
                  run: MissionRun, budget: Prediction | None = None) -> dict:
    cost = read_json(out_dir / "cost.json")
    relay = read_json(out_dir / "relay.json")
    stats = {c.name: read_json(stats_path(out_dir, c.name)) for c in plan.children}
    agents = {name: {key: s.get(key) for key in AGENT_COUNTERS} for name, s in stats.items()
              if name.startswith("agent")}
    clocks = {name: s.get("clock") for name, s in stats.items() if name.startswith("agent")}
    flown = None if plan.autopilot == "kinematic" or not cost.get("samples") else \
        as_flown(mission, cost, plan.autopilot, out_dir / "mission.tlog")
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
        "warnings": data_warnings(cost) + late_flyers(agents) + clock_warnings(mission, plan, clocks),
        "autopilot": plan.autopilot,
        "as_flown": flown,
        "fidelity": run_fidelity(mission, cost, flown),
        "J_centroid": cost.get("J_centroid"),
        "J_vehicles": cost.get("J_vehicles"),
        "cost": cost,
        "relay": relay,
        "swarm_link": swarm_link_figures(mission, relay),
        "hosts": None if plan.layout is None else plan.layout.to_dict(),
        "group_link": group_link_figures(plan, stats),
        "clocks": clocks,
        "signing": plan.signing,
        "agents": agents,
        "separation": cost.get("separation"),
        "team_stop": team_stop({name: s.get("stop") for name, s in stats.items() if name.startswith("agent")}),
        "startup": plan.startup,
        "budget": budget_figures(budget, run),
        "processes": {c.name: {"pid": c.process.pid if c.process else None, "exit_code": c.exit_code,
                               "restarts": c.restarts, "input": stats[c.name].get("input")}
                      for c in plan.children},
        "ports": plan.ports,
        "files": {name: str(out_dir / name)
                  for name in ("mission.rrd", "mission.tlog", "summary.json", "mission.yaml", "processes.json")},
    }
