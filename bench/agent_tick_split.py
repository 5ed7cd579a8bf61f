"""Benchmark: where a flying agent's control tick goes, piece by piece, as it runs after a sleep.

``bench/agent_budget.py`` measures the whole agent process; this splits one tick.  One agent
(``vehicle_agent.agent.Agent``, kinematic profile, the budget benchmark's mission: configuration 4
for ``--vehicles`` N at 50 Hz) runs in this process on its real UDP links, flying (its start-up
taken as done, its table holding N - 1 peers).  Before each step a real socket sends it what the
SITL vehicle sends each tick, ATTITUDE and LOCAL_POSITION_NED in one datagram; between steps it
sleeps one control period in ``select``, as the agent's loop does (on this VM code run right after
such a sleep costs several times what it costs hot, ``docs/performance.md``).  Its setpoints go to a
socket bound here.  Each piece of the tick is timed with thread CPU time around it (the timers add
a little of their own); printed: the median per step of the whole step and of each piece.

    python bench/agent_tick_split.py [--vehicles 40] [--steps 400]
"""

from __future__ import annotations

import argparse
import collections
import logging
import select
import socket
import statistics
import time

from pymavlink.dialects.v20 import common as mavlink2

from agent_budget import budget_mission
from gcs.ports import free_udp_ports
from vehicle_agent.agent import Agent, AgentConfig, open_agent_links
from vehicle_agent.clock import ManualClock
from vehicle_agent.links import MavlinkEncoder
from vehicle_agent.profiles import get_profile
from vehicle_agent.startup import FLYING
from vehicle_agent.state_codec import PeerState

START_S = 10.0


def flying_agent(vehicles: int) -> tuple[Agent, ManualClock, int, socket.socket]:
    """Agent 1 of the budget mission, flying at mission time ``START_S``: ``(agent, its clock,
    its autopilot port, the socket its setpoints go to)``."""
    mission = budget_mission(vehicles, 60.0)
    autopilot_port, swarm_port, target_port = free_udp_ports(3)
    setpoints = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    setpoints.bind(("127.0.0.1", 0))
    setpoints.setblocking(False)
    config = AgentConfig(sysid=1, mission=mission, profile=get_profile("kinematic"),
                         autopilot=f"udpin:127.0.0.1:{autopilot_port}", swarm=f"udpout:127.0.0.1:{swarm_port}",
                         target=f"udpin:127.0.0.1:{target_port}")
    clock = ManualClock(start_s=START_S)
    agent = Agent(config, clock, open_agent_links(config))
    agent.fix.boot_to_mission_s, agent.fix.origin_m = 0.0, 0j  # (SYSTEM_TIME and GPS_GLOBAL_ORIGIN came)
    agent.status.armed, agent.status.phase = True, FLYING
    agent.startup.stream = lambda: "law"  # (its start-up done: the law's setpoints)
    agent._autopilot_heard_s = float("inf")  # (HEARTBEATs are not part of this feed)
    speed = mission.vehicles.speed_m_s
    for k in range(2, vehicles + 1):
        agent.table.update(PeerState(k, complex(k, -k), 0.1 * k, 0.01, speed, START_S - 0.5), START_S - 0.4)
    agent.autopilot.remote = setpoints.getsockname()
    return agent, clock, autopilot_port, setpoints


def telemetry(encoder: MavlinkEncoder, boot_ms: int) -> bytes:
    """What the SITL vehicle sends an agent every tick, in one datagram."""
    return (encoder.pack(mavlink2.MAVLink_attitude_message(boot_ms, 0.01, 0.0, 0.5, 0.0, 0.0, 0.02)) +
            encoder.pack(mavlink2.MAVLink_local_position_ned_message(boot_ms, 10.0, 20.0, -50.0, 12.0, 0.0, 0.0)))


def timed(pieces: dict[str, list[float]], owner, name: str, label: str) -> None:
    """Replace ``owner.name`` by the same callable timed (thread CPU seconds into ``pieces[label]``)."""
    inner = getattr(owner, name)

    def timer(*args, **kwargs):
        started_s = time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            pieces[label].append(time.thread_time() - started_s)

    object.__setattr__(owner, name, timer)  # (a frozen Profile too)


def run(vehicles: int, steps: int) -> None:
    logging.disable(logging.WARNING)  # (peers rejoining at the first tick)
    agent, clock, autopilot_port, setpoints = flying_agent(vehicles)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    encoder = MavlinkEncoder(1, 1)
    pieces: dict[str, list[float]] = collections.defaultdict(list)
    timers = [
            (agent, "_read_autopilot", "read autopilot"), (agent.autopilot, "receive", "  receive"),
            (agent.autopilot._decoder, "decode_datagram", "    decode datagram"),
            (agent, "_autopilot_message", "  classify a message"), (agent, "_control", "control"),
            (agent, "own_state", "  own state"), (agent, "compute_command", "  law"),
            (agent.config.profile, "setpoint", "  setpoint message"), (agent.encoder, "pack", "  pack"),
            (agent.autopilot, "send_bytes", "  sendto"), (agent.tick_timing, "record", "tick accounting"),
            (agent.tick_timing, "record_cost", "tick accounting")]
    for owner, name, label in timers:
        timed(pieces, owner, name, label)
    period_s = agent.control_period_s
    whole = []
    for step in range(steps + 20):
        clock.advance(period_s)
        sender.sendto(telemetry(encoder, int(round(clock.now_s() * 1000))), ("127.0.0.1", autopilot_port))
        select.select([], [], [], period_s)
        started_s = time.thread_time()
        agent.step([])
        whole.append(time.thread_time() - started_s)
        while True:
            try:
                setpoints.recv(65535)
            except BlockingIOError:
                break
    skip = 20  # (the first steps warm up: the peers rejoin, caches fill)
    print(f"N = {vehicles}, {steps} steps, {1e3 * period_s:g} ms select between them; median us per step:")
    print(f"  step {1e6 * statistics.median(whole[skip:]):7.1f}")
    for label in dict.fromkeys(label for _, _, label in timers):  # (in the order above, once each)
        values = pieces[label]
        per_step = len(values) / (steps + 20)
        tail = values[int(skip * per_step):]
        calls = f"  (per call, {per_step:.1f} calls a step)" if abs(per_step - 1.0) > 0.05 else ""
        print(f"  {label:22s} {1e6 * statistics.median(tail):7.1f}{calls}")
    agent.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=40, help="team size N (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=400, help="measured steps (default: %(default)s)")
    args = parser.parse_args()
    if args.vehicles < 2 or args.steps < 1:
        parser.error("need --vehicles >= 2 and --steps >= 1")
    run(args.vehicles, args.steps)


if __name__ == "__main__":
    main()
