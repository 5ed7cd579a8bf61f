"""Benchmark: what one agent costs on its companion computer's CPU (issue 13, goal 2).

One real agent process (``python -m vehicle_agent``, kinematic profile, 50 Hz control) flies one
real SITL vehicle (``python -m sitl vehicle``) with the real target emulator (``python -m sitl
target``) feeding its sensor, while this script plays the radio: it binds the address the agent
broadcasts to, and delivers the other N - 1 vehicles' ODOMETRY every broadcast period, after the
mission's delay, with the states those vehicles had in the in-process simulator's flight of the
same mission (``sitl.simulator.simulate``: the peer traffic of a real team, recorded).  The
mission is the paper's configuration 4 (beacon law, 1 s broadcasts, 0.5 s delay, tau = 1 s) for N
vehicles from random starts within 5 m (``bench/sim_scale.large_team_mission``), control at 50 Hz.

Per team size N (``--vehicles``, default 3 and 40: 2 and 39 peers) and repeat it prints, over
``--duration-s`` of mission time from t = 2 s:

* the agent's CPU, per cent of one core (``/proc/PID/stat`` utime + stime over the window), and
  the SITL vehicle's beside it;
* the CPU cost of a control tick (``tick_cost_ms`` of the agent's stats: thread CPU time from
  reading its inputs to sending its setpoint), median and p99, over every mission tick;
* the ticks it missed and the peer states it used (about (N - 1) x duration: the feed arrived);

then the medians over the repeats and the ratio of N's figures to the smallest N's (same run).
The goal (issue 13): at most 1.5 % of a core and a median tick under 0.3 ms at N = 40.  The load
average is printed before and after each flight: this machine is shared.

``--profile`` runs the agent under cProfile and prints its top functions by own time.

    python bench/agent_budget.py [--vehicles 3,40] [--duration-s 60] [--repeats 3] [--profile]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from arguments import comma_separated
from machine import StealMeter
from realtime_scale import profile_top
from relay_delay import cpu_seconds, stop_process
from sim_scale import large_team_mission
from gcs.ports import free_udp_ports
from sitl.simulator import simulate
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.mission import Mission, with_overrides
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry

REPO = Path(__file__).resolve().parents[1]
CONTROL_RATE_HZ = 50.0
LEAD_S = 6.0             # wall seconds from launch to mission time 0 (imports, arming)
WINDOW_START_S = 2.0     # the CPU window opens at this mission time
GOAL_CPU_PERCENT = 1.5
GOAL_TICK_MEDIAN_MS = 0.3


def budget_mission(vehicles: int, duration_s: float) -> Mission:
    """Configuration 4 for ``vehicles`` vehicles at 50 Hz control, ``duration_s`` long."""
    return with_overrides(large_team_mission(vehicles), {"duration_s": duration_s, "control.rate_hz": CONTROL_RATE_HZ,
                                                         "name": f"agent-budget-{vehicles}"})


class PeerFeed:
    """The other vehicles' broadcasts as the relay would deliver them to agent 1: at k P + delay
    (mission s), the states of vehicles 2..N at k P from the simulator's recorded flight."""

    def __init__(self, mission: Mission, epoch_unix_s: float) -> None:
        (result,) = simulate([mission], record=True, record_period_s=mission.comms.period_s)
        self.period_s = mission.comms.period_s
        self.delay_s = mission.comms.delay_s
        self.frames_by_k: list[list[bytes]] = []  # (a datagram each, as the relay sends them)
        encoders = {k: MavlinkEncoder(k + 1, AGENT_COMPONENT_ID) for k in range(1, mission.vehicle_count)}
        speed = mission.vehicles.speed_m_s
        for i, t in enumerate(result.time_s):
            frames = [
                encoders[k].pack(encode_odometry(PeerState(k + 1, complex(result.position_m[i, k]),
                                                           float(result.heading_rad[i, k]),
                                                           float(result.turn_rate_rad_s[i, k]), speed, float(t)),
                                                 epoch_unix_s))
                for k in encoders]
            self.frames_by_k.append(frames)
        self.sent = 0

    def due_s(self, k: int) -> float:
        return k * self.period_s + self.delay_s


def _wait_for_stats(path: Path, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            time.sleep(0.1)
    raise RuntimeError(f"no stats file {path} after {timeout_s:.0f} s")


def fly(vehicles: int, duration_s: float, work: Path, profile: bool = False) -> dict:
    """One flight of agent 1 in a team of ``vehicles``; its figures (and with ``profile`` the agent
    runs under cProfile, whose top functions are printed: its CPU figures are then cProfile's)."""
    mission = budget_mission(vehicles, duration_s + WINDOW_START_S + 3.0)
    mission_path = work / f"mission-{vehicles}.yaml"
    mission_path.write_text(yaml.safe_dump(mission.to_dict(), sort_keys=False), encoding="utf-8")
    autopilot_port, radio_port, sensor_port = free_udp_ports(3)
    radio = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    radio.bind(("127.0.0.1", radio_port))
    radio.setblocking(False)
    epoch = time.time() + LEAD_S
    feed = PeerFeed(mission, epoch)  # (seconds of simulation: before the epoch comes)
    if time.time() > epoch - 2.0:
        raise RuntimeError("the simulator's flight took longer than the lead: raise LEAD_S")
    clock = ["--epoch", f"{epoch:.6f}"]
    stats_path = work / f"agent-{vehicles}.json"
    children: list[subprocess.Popen] = []
    logs = open(work / f"processes-{vehicles}.log", "w")
    try:
        children.append(subprocess.Popen(
            [sys.executable, "-m", "sitl", "vehicle", "--mission", str(mission_path), "--vehicle", "1",
             "--out", f"udpout:127.0.0.1:{autopilot_port}", *clock], cwd=REPO, stdout=logs, stderr=logs))
        children.append(subprocess.Popen(
            [sys.executable, "-m", "sitl", "target", "--mission", str(mission_path),
             "--out", f"udpout:127.0.0.1:{sensor_port}", *clock], cwd=REPO, stdout=logs, stderr=logs))
        profiler = ["-m", "cProfile", "-o", str(work / f"agent-{vehicles}.prof")] if profile else []
        agent = subprocess.Popen(
            [sys.executable, *profiler, "-m", "vehicle_agent", "--sysid", "1", "--mission", str(mission_path),
             "--autopilot", f"udpin:127.0.0.1:{autopilot_port}", "--swarm", f"udpout:127.0.0.1:{radio_port}",
             "--target", f"udpin:127.0.0.1:{sensor_port}", "--stats-file", str(stats_path), *clock],
            cwd=REPO, stdout=logs, stderr=logs)
        children.append(agent)
        vehicle = children[0]
        load_before = os.getloadavg()
        agent_address = None
        k = 0
        window = None
        window_end_s = WINDOW_START_S + duration_s
        while True:
            now_s = time.time() - epoch
            if agent.poll() is not None:
                raise RuntimeError(f"the agent exited ({agent.returncode}); see {logs.name}")
            while True:  # what the agent says on the radio: its address, nothing else needed
                try:
                    _, agent_address = radio.recvfrom(65535)
                except BlockingIOError:
                    break
            if window is None and now_s >= WINDOW_START_S:
                window = (now_s, cpu_seconds(agent.pid), cpu_seconds(vehicle.pid))
                steal = StealMeter().start()
            if now_s >= window_end_s:
                end = (now_s, cpu_seconds(agent.pid), cpu_seconds(vehicle.pid))
                steal_percent = steal.percent()
                break
            if k < len(feed.frames_by_k) and now_s >= feed.due_s(k):
                if agent_address is not None:
                    for frame in feed.frames_by_k[k]:
                        radio.sendto(frame, agent_address)
                    feed.sent += vehicles - 1
                k += 1
            next_s = min(feed.due_s(k), window_end_s, WINDOW_START_S if window is None else math.inf)
            time.sleep(max(0.0, min(0.05, next_s - (time.time() - epoch))))
        load_after = os.getloadavg()
    finally:
        for child in reversed(children):  # (the agent first: its final stats come from its own exit)
            stop_process(child)
        logs.close()
        radio.close()
    stats = _wait_for_stats(stats_path, 5.0)
    if profile:
        print(profile_top(work / f"agent-{vehicles}.prof", 25), flush=True)
    wall_s = end[0] - window[0]
    return {"vehicles": vehicles, "agent_cpu_percent": 100.0 * (end[1] - window[1]) / wall_s,
            "vehicle_cpu_percent": 100.0 * (end[2] - window[2]) / wall_s,
            "tick_cost_ms": stats["tick_cost_ms"], "ticks_due": stats["ticks_due"], "ticks_missed": stats["ticks_missed"],
            "peer_states": stats["peer_states"], "peer_states_sent": feed.sent, "window_s": wall_s,
            "load": (load_before[0], load_after[0]), "steal_percent": steal_percent}


def print_flight(f: dict) -> None:
    cost = f["tick_cost_ms"]
    print(f"  N = {f['vehicles']:3d}: agent {f['agent_cpu_percent']:5.2f} % of a core (vehicle {f['vehicle_cpu_percent']:5.2f} %), "
          f"tick cost median {cost['median']:.3f} ms, p99 {cost['p99']:.3f} ms over {cost['count']} ticks; "
          f"missed {f['ticks_missed']} of {f['ticks_due']}; peer states used {f['peer_states']} of {f['peer_states_sent']} sent; "
          f"load {f['load'][0]:.2f} -> {f['load'][1]:.2f}, host steal {f['steal_percent']:.1f} %", flush=True)


def run(team_sizes: tuple[int, ...], duration_s: float, repeats: int, profile: bool = False) -> dict:
    flights: dict[int, list[dict]] = {n: [] for n in team_sizes}
    with tempfile.TemporaryDirectory(prefix="agent-budget-") as work:
        for r in range(repeats):  # (interleaved: a load change hits every N alike)
            print(f"repeat {r + 1} of {repeats}", flush=True)
            for n in team_sizes:
                flight = fly(n, duration_s, Path(work), profile)
                flights[n].append(flight)
                print_flight(flight)
    medians = {n: {"agent_cpu_percent": statistics.median(f["agent_cpu_percent"] for f in fs),
                   "tick_median_ms": statistics.median(f["tick_cost_ms"]["median"] for f in fs),
                   "tick_p99_ms": statistics.median(f["tick_cost_ms"]["p99"] for f in fs),
                   "vehicle_cpu_percent": statistics.median(f["vehicle_cpu_percent"] for f in fs)}
               for n, fs in flights.items()}
    base = min(team_sizes)
    print(f"medians of {repeats} (control {CONTROL_RATE_HZ:g} Hz, {duration_s:g} s windows); ratios to N = {base}:")
    for n, m in medians.items():
        b = medians[base]
        print(f"  N = {n:3d}: agent {m['agent_cpu_percent']:.2f} % of a core (x{m['agent_cpu_percent'] / b['agent_cpu_percent']:.2f}), "
              f"tick median {m['tick_median_ms']:.3f} ms (x{m['tick_median_ms'] / b['tick_median_ms']:.2f}), "
              f"p99 {m['tick_p99_ms']:.3f} ms; SITL vehicle {m['vehicle_cpu_percent']:.2f} %")
    top = medians[max(team_sizes)]
    verdict = top["agent_cpu_percent"] <= GOAL_CPU_PERCENT and top["tick_median_ms"] <= GOAL_TICK_MEDIAN_MS
    print(f"goal at N = {max(team_sizes)} (<= {GOAL_CPU_PERCENT} % of a core, median tick <= {GOAL_TICK_MEDIAN_MS} ms): "
          f"{'met' if verdict else 'not met'}")
    return {"flights": flights, "medians": medians}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=comma_separated(int, "team sizes", lambda n: n >= 2, "at least 2"), default=(3, 40),
                        help="team sizes, comma-separated (the agent has N - 1 peers; default: 3,40)")
    parser.add_argument("--duration-s", type=float, default=60.0, help="measured mission seconds per flight (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=3, help="flights per team size (default: %(default)s)")
    parser.add_argument("--profile", action="store_true",
                        help="run the agent under cProfile and print its top functions (own time)")
    args = parser.parse_args()
    if not args.duration_s > 0 or args.repeats < 1:
        parser.error("need --duration-s > 0 and --repeats >= 1")
    run(tuple(args.vehicles), args.duration_s, args.repeats, args.profile)


if __name__ == "__main__":
    main()
