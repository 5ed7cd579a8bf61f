"""Measure the relay's achieved delay: ``python -m sitl.relay_cli`` with N fake agents on 127.0.0.1.

Each fake agent is a plain UDP socket sending ODOMETRY frames (the size an agent sends: NaN
covariances, MAVLink 2 trailing-zero truncation) to the relay at ``--rate-hz``, phases spread
evenly; every agent receives the others' frames back.  For every delivered copy the error is

    error = receive time - (send time + delay)

with the send time ``time.time()`` just before ``sendto`` and the receive time the kernel's
SO_TIMESTAMPNS stamp of the datagram on the receiving socket (same clock; the bench's own
wake-up latency is reported apart, as "user-space receive").  Prints count, median, p99 and max
in ms, whether p99 < 1 ms, the relay's own stats-file figures (send time - due time), and the
relay's CPU use.  ``--rt-priority N`` runs the relay under SCHED_FIFO (root or CAP_SYS_NICE):
on a busy machine that, not the relay's loop, decides the tail.

    python bench/relay_delay.py [--agents 3] [--rate-hz 50] [--delay-s 0.5] [--duration-s 20] [--rt-priority 0]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from gcs.budget import process_cpu_s as cpu_seconds, stat_cpu_seconds  # noqa: F401 (the benches' CPU meter)
from gcs.ports import free_udp_ports
from vehicle_agent.links import SO_TIMESTAMPNS, enable_receive_metadata, receive_metadata

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions" / "paper" / "beacon-both.yaml"
NAN_COVARIANCE = [math.nan] + [0.0] * 20


def odometry_frame(mav, stamp_us: int) -> bytes:
    """One ODOMETRY frame as an agent sends it; ``stamp_us`` (and the sender's sysid and
    sequence number) make it unique, so a receiver can find its send time by its bytes."""
    return mavlink2.MAVLink_odometry_message(
        stamp_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD, 12.5, -3.25, -50.0,
        [0.92, 0.0, 0.0, 0.39], 1.0, 0.0, 0.0, 0.0, 0.0, -0.2, NAN_COVARIANCE, NAN_COVARIANCE, 0,
        mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100).pack(mav)


def error_summary_ms(values_s: np.ndarray) -> dict:
    """Count, median, p99 and max (ms) of errors in seconds; NaNs when there are none."""
    if len(values_s) == 0:
        return {"count": 0, "median": math.nan, "p99": math.nan, "max": math.nan}
    return {"count": int(len(values_s)), "median": float(np.median(values_s) * 1e3),
            "p99": float(np.percentile(values_s, 99) * 1e3), "max": float(values_s.max() * 1e3)}


class AgentSocket:
    """A fake agent: a non-blocking UDP socket on 127.0.0.1 (1 MiB receive buffer) whose
    datagrams carry the kernel's receive stamp (SO_TIMESTAMPNS) and, on Linux, the kernel's
    count of datagrams it dropped on a full receive buffer (SO_RXQ_OVFL)."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        _, self.counts_drops = enable_receive_metadata(self.sock)
        #: Datagrams the kernel dropped because this socket's buffer was full (cumulative).
        self.dropped = 0
        self.address = self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def join(self, address: tuple[str, int]) -> None:
        """Send one HEARTBEAT to ``address``: a relay learns this agent from it."""
        self.sock.sendto(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(self.mav), address)

    def read_all(self) -> list[tuple[bytes, float, float]]:
        """Every waiting datagram as ``(data, kernel receive stamp, user-space read time)``,
        both on ``time.time()``'s clock (the kernel stamp is the read time without SO_TIMESTAMPNS)."""
        out = []
        while True:
            try:
                data, ancillary, _, _ = self.sock.recvmsg(2048, 64)
            except BlockingIOError:
                return out
            user_stamp = time.time()
            stamp_s, drops = receive_metadata(ancillary)
            kernel_stamp = user_stamp if stamp_s is None else stamp_s
            if drops is not None:
                self.dropped = drops
            out.append((data, kernel_stamp, user_stamp))

    def close(self) -> None:
        self.sock.close()


class RelayProcess:
    """``python -m sitl.relay_cli`` on a free port of 127.0.0.1 with a stats file; started (and
    waited for: the stats file appears once it listens) on construction."""

    def __init__(self, delay_s: float, rt_priority: int = 0, startup_timeout_s: float = 15.0) -> None:
        (port,) = free_udp_ports(1)
        self.address = ("127.0.0.1", port)
        self._workdir = tempfile.TemporaryDirectory(prefix="relay-bench-")
        self.stats_path = Path(self._workdir.name) / "relay.json"
        self.process = subprocess.Popen(
            [sys.executable, "-m", "sitl.relay_cli", "--listen", f"udpin:127.0.0.1:{port}", "--mission", str(MISSION),
             "--delay-s", repr(delay_s), "--stats-file", str(self.stats_path), "--rt-priority", str(rt_priority)],
            cwd=REPO, stderr=subprocess.PIPE, text=True)
        self.pid = self.process.pid
        deadline = time.monotonic() + startup_timeout_s
        while not self.stats_path.exists():
            if self.process.poll() is not None or time.monotonic() > deadline:
                stderr = self.stop()
                raise SystemExit(f"relay did not start: {stderr}")
            time.sleep(0.02)

    def stop(self) -> str:
        """SIGTERM (SIGKILL after 10 s); the relay's stderr."""
        return stop_process(self.process)

    def stats(self) -> dict:
        """The stats file's last content (after :meth:`stop`: the final counters)."""
        return json.loads(self.stats_path.read_text())

    def cleanup(self) -> None:
        self._workdir.cleanup()


def stop_process(process: subprocess.Popen) -> str:
    """Stop a child with SIGTERM, SIGKILL if it has not exited 10 s later; its stderr."""
    if process.poll() is None:
        os.kill(process.pid, signal.SIGTERM)
    try:
        _, stderr = process.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        os.kill(process.pid, signal.SIGKILL)
        _, stderr = process.communicate()
    return stderr or ""


def run(agents: int = 3, rate_hz: float = 50.0, delay_s: float = 0.5, duration_s: float = 20.0,
        rt_priority: int = 0, quiet: bool = False) -> dict:
    relay = RelayProcess(delay_s, rt_priority)
    socks: list[AgentSocket] = []
    try:
        socks = [AgentSocket(k + 1) for k in range(agents)]
        relay_address = relay.address
        for sock in socks:  # join: the relay learns every address
            sock.join(relay_address)
        time.sleep(0.2)

        sent_s: dict[bytes, float] = {}
        kernel_errors: list[float] = []
        user_errors: list[float] = []
        unknown = 0
        by_fd = {sock.fileno(): sock for sock in socks}
        period_s = 1.0 / rate_hz
        start = time.monotonic() + 0.05
        next_send = [start + k * period_s / agents for k in range(agents)]
        stop_sending = start + duration_s
        stop_receiving = stop_sending + delay_s + 0.5
        cpu_before = cpu_seconds(relay.pid)
        wall_before = time.monotonic()

        def receive(sock: AgentSocket) -> None:
            nonlocal unknown
            for data, kernel_stamp, user_stamp in sock.read_all():
                sent = sent_s.get(data)
                if sent is None:
                    unknown += 1  # the join heartbeats
                    continue
                kernel_errors.append(kernel_stamp - (sent + delay_s))
                user_errors.append(user_stamp - (sent + delay_s))

        expected = 0
        while (now := time.monotonic()) < stop_receiving:
            for k in range(agents):
                if next_send[k] <= now and next_send[k] < stop_sending:
                    data = odometry_frame(socks[k].mav, int(time.time() * 1e6))  # unique: sysid, seq, stamp
                    sent_s[data] = time.time()
                    socks[k].sock.sendto(data, relay_address)
                    expected += agents - 1
                    next_send[k] += period_s
            upcoming = min((t for t in next_send if t < stop_sending), default=stop_receiving)
            wait_s = max(0.0, min(upcoming, stop_receiving) - time.monotonic())
            readable, _, _ = select.select(list(by_fd), [], [], wait_s)
            for fd in readable:
                receive(by_fd[fd])
        relay_cpu_s = cpu_seconds(relay.pid) - cpu_before
        relay_wall_s = time.monotonic() - wall_before
    finally:
        relay.stop()
        for sock in socks:
            sock.close()
    stats = relay.stats()
    relay.cleanup()
    kernel = error_summary_ms(np.array(kernel_errors))
    user = error_summary_ms(np.array(user_errors))
    own = stats["delay_error_ms"]
    result = {"agents": agents, "rate_hz": rate_hz, "delay_s": delay_s, "duration_s": duration_s,
              "expected_copies": expected, "error_ms": kernel, "user_space_error_ms": user,
              "p99_below_1ms": bool(kernel["p99"] < 1.0), "relay_delay_error_ms": own,
              "relay_totals": stats["totals"], "relay_cpu_percent": 100.0 * relay_cpu_s / relay_wall_s,
              "relay_exit_status": relay.process.returncode, "relay_rt_priority": stats["relay"]["rt_priority"]}
    if not quiet:
        stamp = "kernel SO_TIMESTAMPNS" if SO_TIMESTAMPNS is not None else "user-space (no SO_TIMESTAMPNS)"
        print(f"relay delay benchmark: {agents} agents x {rate_hz:g} Hz ODOMETRY ({len(next(iter(sent_s)))} B), "
              f"delay {delay_s:g} s, {duration_s:g} s, relay scheduling: "
              f"{'SCHED_FIFO ' + str(result['relay_rt_priority']) if result['relay_rt_priority'] else 'normal'}")
        print(f"  delivered copies       {kernel['count']} of {expected} expected")
        print(f"  error = receive - (send + delay), receive stamped by {stamp}:")
        print(f"    median {kernel['median']:.3f} ms   p99 {kernel['p99']:.3f} ms   max {kernel['max']:.3f} ms"
              f"   -> p99 < 1 ms: {'yes' if result['p99_below_1ms'] else 'NO'}")
        print(f"  same, user-space receive (includes this bench's wake-up): median {user['median']:.3f} ms   "
              f"p99 {user['p99']:.3f} ms   max {user['max']:.3f} ms")
        if not result["p99_below_1ms"] and not result["relay_rt_priority"]:
            print("    (normal scheduling on a busy machine: the scheduler's wake-up latency dominates; "
                  "try --rt-priority 10)")
        print(f"  relay stats file (send - due): count {own['count']}   median {own['median']} ms   "
              f"p99 {own['p99']} ms   max {own['max']} ms")
        totals = stats["totals"]
        print(f"  relay totals: received {totals['received']}, delivered {totals['delivered']}, "
              f"send errors {totals['send_errors']}, bad frames {totals['bad_frames']}; "
              f"relay CPU {result['relay_cpu_percent']:.1f} % of one core; exit status {relay.process.returncode}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=3, help="fake agents (default: %(default)s)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="ODOMETRY rate per agent (default: %(default)s)")
    parser.add_argument("--delay-s", type=float, default=0.5, help="relay delay (default: %(default)s)")
    parser.add_argument("--duration-s", type=float, default=20.0, help="sending time (default: %(default)s)")
    parser.add_argument("--rt-priority", type=int, default=0,
                        help="pass --rt-priority to the relay (SCHED_FIFO; default: %(default)s, normal scheduling)")
    args = parser.parse_args()
    if args.agents < 2 or not args.rate_hz > 0 or args.delay_s < 0 or not args.duration_s > 0:
        parser.error("need --agents >= 2, --rate-hz > 0, --delay-s >= 0, --duration-s > 0")
    run(agents=args.agents, rate_hz=args.rate_hz, delay_s=args.delay_s, duration_s=args.duration_s,
        rt_priority=args.rt_priority)
