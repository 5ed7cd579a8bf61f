"""Benchmark: how many messages per second the relay forwards on time (issue 6, item 6).

The real relay (``python -m sitl.relay_cli``, ``--delay-s`` 0.5 s) serves ``--agents`` (20) fake
agents: UDP sockets on 127.0.0.1 that join with a HEARTBEAT, then send ODOMETRY frames (the
frames an agent sends, built by ``bench/relay_delay.py``) round-robin at a total offered rate
that steps up (``--rates``, messages per second into the relay); each message fans out to the
other 19 agents.  For every delivered copy the error is

    error = kernel receive stamp (SO_TIMESTAMPNS) - (send time + configured delay)

and each step reports its median and p99, the delivered fraction (copies received / copies
due), the datagrams the kernel dropped on full receive buffers of the agents' sockets
(SO_RXQ_OVFL: the bench fell behind, not the relay), and the CPU use of the relay and of this
bench (copies missing without receive-buffer drops were lost on the relay's own receive
buffer, or had not come out when the step ended).  The result is the highest offered rate
before the first step whose p99 reaches 1 ms or that loses copies.

In the same run, interleaved with the relay at every rate (so that both see the same machine
load), two references carry the same traffic:

* ``udp``: raw loopback, each message sent socket to socket to one other agent: the kernel's
  send-to-receive latency, the floor of the measurement;
* ``forwarder``: a plain Python forwarder process with the same fan-out to the other 19 but no
  MAVLink parsing, no delay, no heap and no counters: the difference to the relay is what the
  relay's own work costs on top of Python's socket calls.

``--rt-priority N`` runs the relay (and the forwarder) under SCHED_FIFO, as the mission runner
does.  On the shared 2-core machine the bench, the relay and the other users compete for the
cores; the load averages are printed before and after.

    python bench/relay_throughput.py [--agents 20] [--delay-s 0.5] [--rates 200,500,...] [--step-s 3] [--rt-priority 0]
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from arguments import comma_separated
from relay_delay import (
    AgentSocket,
    RelayProcess,
    cpu_seconds,
    error_summary_ms,
    odometry_frame,
    stop_process,
)

DEFAULT_RATES_MSG_S = (200, 500, 1000, 1500, 2000, 3000, 4000, 5000)
P99_LIMIT_MS = 1.0
DELIVERED_LIMIT = 0.999          # a rate counts as sustained only if (almost) every copy arrived
QUIET_S = 0.3                    # a step ends this long after the last copy once all are due ...
MAX_DRAIN_S = 15.0               # ... or this long after the last copy was due
SOCKET_BUFFER_BYTES = 1 << 20


# -- the plain forwarder (the reference that does only the socket calls) -----------------------


def forward(rt_priority: int = 0) -> None:
    """A plain Python UDP forwarder on 127.0.0.1: every sender becomes a peer; each datagram
    goes at once to every other peer.  Prints its port, runs until SIGTERM."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    if rt_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except OSError as error:
            print(f"forwarder: normal scheduling ({error})", file=sys.stderr)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    print(sock.getsockname()[1], flush=True)
    peers: dict[tuple[str, int], None] = {}
    while True:
        select.select([sock], [], [], 0.05)
        while True:
            try:
                data, sender = sock.recvfrom(2048)
            except BlockingIOError:
                break
            except ConnectionRefusedError:
                continue
            peers.setdefault(sender)
            for peer in peers:
                if peer != sender:
                    try:
                        sock.sendto(data, peer)
                    except OSError:
                        pass


def start_forwarder(rt_priority: int) -> tuple[subprocess.Popen, tuple[str, int]]:
    process = subprocess.Popen([sys.executable, __file__, "--forwarder", "--rt-priority", str(rt_priority)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = process.stdout.readline()
    if not line.strip().isdigit():
        raise SystemExit(f"forwarder did not start: {stop_process(process)}")
    return process, ("127.0.0.1", int(line))


# -- one rate step ------------------------------------------------------------------------------


@dataclass
class Route:
    """One way the traffic goes: ``destination(k)`` is where agent k sends, each message
    reaches ``receivers`` agents ``delay_s`` after it was sent; ``pid`` is the process in the
    middle (None for raw loopback)."""

    name: str
    agents: list[AgentSocket]
    destination: Callable[[int], tuple[str, int]]
    receivers: int
    delay_s: float
    pid: int | None


class FrameSource:
    """Unique ODOMETRY frames for the steps of a run (stamps never repeat across steps)."""

    def __init__(self) -> None:
        self.next_stamp_us = 1

    def frames(self, agents: list[AgentSocket], count: int) -> list[bytes]:
        first = self.next_stamp_us
        self.next_stamp_us += count
        return [odometry_frame(agents[i % len(agents)].mav, first + i) for i in range(count)]


def offer(route: Route, frames: list[bytes], rate_msg_s: float) -> dict:
    """Send ``frames`` (frame i from agent i mod N) at ``rate_msg_s`` along ``route``; receive
    every copy; the step's figures."""
    agents = route.agents
    n = len(agents)
    index_of = {frame: i for i, frame in enumerate(frames)}
    sent_s = np.full(len(frames), math.nan)
    errors_s: list[float] = []
    by_fd = {agent.fileno(): agent for agent in agents}
    dropped_before = sum(agent.dropped for agent in agents)
    send_failures = 0
    cpu_before = cpu_seconds(route.pid) if route.pid else math.nan
    bench_cpu_before = time.process_time()
    start = time.monotonic() + 0.02
    wall_before = time.monotonic()
    sending_ended = math.inf
    last_copy = start
    i = 0
    while True:
        now = time.monotonic()
        while i < len(frames) and start + i / rate_msg_s <= now:
            k = i % n
            sent_s[i] = time.time()
            try:
                agents[k].sock.sendto(frames[i], route.destination(k))
            except OSError:
                send_failures += 1
                sent_s[i] = math.nan
            i += 1
        if i == len(frames) and sending_ended == math.inf:
            sending_ended = now
        all_due = sending_ended + route.delay_s
        if now > all_due + MAX_DRAIN_S or (now > all_due and now - last_copy > QUIET_S):
            break
        wait_s = start + i / rate_msg_s - now if i < len(frames) else QUIET_S / 3
        readable, _, _ = select.select(list(by_fd), [], [], max(0.0, wait_s))
        for fd in readable:
            for data, kernel_stamp, _ in by_fd[fd].read_all():
                j = index_of.get(data)
                if j is not None:  # else: a join heartbeat
                    errors_s.append(kernel_stamp - (sent_s[j] + route.delay_s))
            last_copy = time.monotonic()
    wall_s = time.monotonic() - wall_before
    sending_s = sending_ended - start
    sent = int(np.count_nonzero(~np.isnan(sent_s)))
    expected = sent * route.receivers
    errors = error_summary_ms(np.array(errors_s))
    return {
        "route": route.name, "rate_msg_s": rate_msg_s, "achieved_msg_s": sent / sending_s if sending_s > 0 else math.nan,
        "sent": sent, "send_failures": send_failures, "expected_copies": expected,
        "delivered_fraction": len(errors_s) / expected if expected else math.nan,
        "receive_buffer_drops": sum(agent.dropped for agent in agents) - dropped_before,
        "error_ms": errors,
        "process_cpu_percent": 100.0 * (cpu_seconds(route.pid) - cpu_before) / wall_s if route.pid else math.nan,
        "bench_cpu_percent": 100.0 * (time.process_time() - bench_cpu_before) / wall_s,
    }


def sustained(step: dict) -> bool:
    """p99 under 1 ms with every copy delivered."""
    return step["error_ms"]["p99"] < P99_LIMIT_MS and step["delivered_fraction"] >= DELIVERED_LIMIT


def highest_before_failure(steps: list[dict]) -> dict:
    """The highest rate sustained before the first step (in rate order) that is not, and that
    step's rate (None if every step was sustained)."""
    last, first_failure = None, None
    for step in sorted(steps, key=lambda s: s["rate_msg_s"]):
        if not sustained(step):
            first_failure = step["rate_msg_s"]
            break
        last = step["rate_msg_s"]
    return {"sustained_msg_s": last, "first_failure_msg_s": first_failure}


# -- the run ------------------------------------------------------------------------------------


def _open_agents(count: int, address: tuple[str, int] | None) -> list[AgentSocket]:
    agents = [AgentSocket(k + 1) for k in range(count)]
    if address is not None:
        for agent in agents:
            agent.join(address)
    return agents


def run(agents: int = 20, delay_s: float = 0.5, rates: tuple[float, ...] = DEFAULT_RATES_MSG_S,
        step_s: float = 3.0, rt_priority: int = 0) -> dict:
    load_before = os.getloadavg()
    relay = RelayProcess(delay_s, rt_priority)
    forwarder, forwarder_address = start_forwarder(rt_priority)
    sockets: list[AgentSocket] = []
    steps: list[dict] = []
    try:
        udp_agents = _open_agents(agents, None)
        forwarder_agents = _open_agents(agents, forwarder_address)
        relay_agents = _open_agents(agents, relay.address)
        sockets = udp_agents + forwarder_agents + relay_agents
        time.sleep(0.3)  # the joins arrive and are forwarded
        for agent in sockets:
            agent.read_all()
        routes = [
            Route("udp", udp_agents, lambda k: udp_agents[(k + 1) % agents].address, 1, 0.0, None),
            Route("forwarder", forwarder_agents, lambda k: forwarder_address, agents - 1, 0.0, forwarder.pid),
            Route("relay", relay_agents, lambda k: relay.address, agents - 1, delay_s, relay.pid),
        ]
        source = FrameSource()
        for rate in rates:
            for route in routes:
                frames = source.frames(route.agents, max(1, int(round(rate * step_s))))
                steps.append(offer(route, frames, rate))
                _print_step(steps[-1])
    finally:
        relay_stderr = relay.stop()
        stop_process(forwarder)
        for agent in sockets:
            agent.close()
    relay_stats = relay.stats()
    relay.cleanup()
    load_after = os.getloadavg()
    best = {name: highest_before_failure([s for s in steps if s["route"] == name]) for name in ("udp", "forwarder", "relay")}
    result = {"agents": agents, "delay_s": delay_s, "step_s": step_s, "rt_priority": rt_priority, "steps": steps,
              "highest_sustained_msg_s": best, "relay_delay_error_ms": relay_stats["delay_error_ms"],
              "relay_totals": relay_stats["totals"], "relay_exit_status": relay.process.returncode,
              "load_before": load_before, "load_after": load_after}
    _print_summary(result, relay_stderr)
    return result


def _print_step(step: dict) -> None:
    e = step["error_ms"]
    cpu = step["process_cpu_percent"]
    print(f"  {step['route']:>9}  {step['rate_msg_s']:7.0f}  {step['achieved_msg_s']:8.0f}  "
          f"{e['median']:8.3f}  {e['p99']:8.3f}  {e['max']:8.2f}  {step['delivered_fraction']:9.4f}  "
          f"{step['receive_buffer_drops']:6d}  {'' if math.isnan(cpu) else f'{cpu:5.0f}':>5}  "
          f"{step['bench_cpu_percent']:5.0f}   {'yes' if sustained(step) else 'no'}", flush=True)


def _print_summary(result: dict, relay_stderr: str) -> None:
    fan_out = result["agents"] - 1
    best = result["highest_sustained_msg_s"]
    own = result["relay_delay_error_ms"]
    totals = result["relay_totals"]
    print(f"highest offered rate before the first step with p99 >= {P99_LIMIT_MS:g} ms or "
          f"< {100 * DELIVERED_LIMIT:g} % delivered:")
    for name, figure in best.items():
        rate, failure = figure["sustained_msg_s"], figure["first_failure_msg_s"]
        copies = "" if rate is None or name == "udp" else f" ({rate * fan_out:.0f} copies/s out)"
        print(f"  {name:>9}: {'none of the rates' if rate is None else f'{rate:g} msg/s'}{copies}; first failure: "
              f"{'none up to the top rate' if failure is None else f'{failure:g} msg/s'}")
    print(f"relay's own figures over the run (send - due): count {own['count']}, median {own['median']} ms, "
          f"p99 {own['p99']} ms, max {own['max']} ms; received {totals['received']}, delivered {totals['delivered']}, "
          f"send errors {totals['send_errors']}; exit status {result['relay_exit_status']}")
    print(f"load average before {' '.join(f'{x:.2f}' for x in result['load_before'])}, "
          f"after {' '.join(f'{x:.2f}' for x in result['load_after'])}")
    if result["relay_exit_status"] not in (0, None):
        print(f"relay stderr: {relay_stderr.strip()[-500:]}")


_rates = comma_separated(float, "rates", lambda r: r > 0, "> 0")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=20, help="fake agents (default: %(default)s)")
    parser.add_argument("--delay-s", type=float, default=0.5, help="relay delay (default: %(default)s)")
    parser.add_argument("--rates", type=_rates, default=DEFAULT_RATES_MSG_S,
                        help="offered messages per second into the relay, comma-separated "
                        f"(default: {','.join(str(r) for r in DEFAULT_RATES_MSG_S)})")
    parser.add_argument("--step-s", type=float, default=3.0, help="sending time per rate step (default: %(default)s)")
    parser.add_argument("--rt-priority", type=int, default=0,
                        help="SCHED_FIFO priority of the relay and the forwarder (default: %(default)s, normal)")
    parser.add_argument("--forwarder", action="store_true", help=argparse.SUPPRESS)  # the reference process
    args = parser.parse_args()
    if args.forwarder:
        forward(args.rt_priority)
    if args.agents < 2 or args.delay_s < 0 or not args.step_s > 0:
        parser.error("need --agents >= 2, --delay-s >= 0, --step-s > 0")
    print(f"relay throughput: {args.agents} agents, ODOMETRY round-robin, each message to {args.agents - 1} others "
          f"(udp: to one), relay delay {args.delay_s:g} s, {args.step_s:g} s per step, "
          f"{'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority else 'normal scheduling'}")
    print("      route  offered  achieved    median       p99       max  delivered   drops  proc%  "
          "bench%  p99<1ms")
    print("             msg/s     msg/s        ms        ms        ms   fraction")
    run(args.agents, args.delay_s, args.rates, args.step_s, args.rt_priority)
