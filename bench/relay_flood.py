"""Benchmark: the relay through a fuzz flood (issue 25): where its time goes, and its ceiling.

The flood is the reliability tests' (``tests/fuzz.py``: the relay test's templates and seed): 15 %
noise, 12 % truncated frames, 3 % oversized datagrams, 15 % bit flips, 10 % unknown ids, 10 %
MAVLink 1 and 35 % well-formed MAVLink 2 frames with absurd values, under the team's sysids and
others'.  Two parts:

1. **In process, per kind**: ``RelayCore.receive`` (framing, the team check, counters, the
   schedule; no sockets) timed per datagram of each kind of the corpus and for an agent's real
   ODOMETRY, median and mean in microseconds, and the mix's mean: the core's ceiling on one core
   (with ``--compare``, the other checkout's core too, the two taking turns).
2. **Every receiver's decoder, per kind**: ``FrameDecoder.decode_datagram`` (what the agent, the
   SITL vehicle, the target emulator and the logger read every datagram with) against pymavlink's
   own parser (``tests.fuzz.PymavlinkDatagrams``: what they read with before), in the same run,
   median microseconds per datagram of each kind and the mix's mean.
3. **The relay process**: ``python -m sitl.relay_cli`` (a 3-vehicle mission, ``--delay-s``
   0.1 s), pinned to CPU 0 with this bench pinned to CPU 1, serves two fake agents: agent 1 sends
   an ODOMETRY every 20 ms to agent 2 while a third socket floods the relay at each rate of
   ``--rates`` (datagrams a second, paced, for ``--step-s``).  Each step prints the relay's CPU
   time per datagram read (and so the datagrams a second one core would take), what it read and
   what the kernel dropped, and agent 1's states: delivered of sent, delay error (kernel receive
   stamp - send - delay) median, p99 and max; and the relay's own delay error p99.

``--compare DIR`` runs parts 1 and 3 also with the relay of another checkout (e.g. a ``git worktree`` of
an older commit), step by step alternating with this one's, so that both see the same machine;
the load averages and the host's steal time are printed with every step.

    python bench/relay_flood.py [--rates 5000,10000,20000,30000] [--step-s 4] [--compare DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.fuzz: the corpus of the reliability tests

from arguments import comma_separated  # noqa: E402
from machine import StealMeter  # noqa: E402
from relay_delay import AgentSocket, cpu_seconds, error_summary_ms, stop_process  # noqa: E402

from gcs.ports import free_udp_ports  # noqa: E402
from tests.fuzz import (CATEGORIES, PymavlinkDatagrams, autopilot_templates, build_corpus, follow_target_templates,  # noqa: E402
                        odometry_templates, vehicle_templates)
from vehicle_agent.links import FrameDecoder, LinkStats  # noqa: E402
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, encode_odometry  # noqa: E402

MISSION = REPO / "missions" / "paper" / "beacon-both.yaml"  # 3 vehicles: the team is sysids 1-3
HOME = (47.397742, 8.545594)
CORPUS_SEED = 3  # the relay fuzz test's
AGENT_PERIOD_S = 0.02
RELAY_CPU, BENCH_CPU = 0, 1
PROFILE = os.environ.get("RELAY_FLOOD_PROFILE", "").split()  # e.g. "-m cProfile -o relay.prof"


def corpus(count: int, epoch_unix_s: float):
    templates = (vehicle_templates(1) + autopilot_templates(1, *HOME, epoch_unix_s)
                 + odometry_templates([1, 2, 3], epoch_unix_s) + follow_target_templates(*HOME))
    return build_corpus(templates, count, seed=CORPUS_SEED)


def heartbeat(mav) -> bytes:
    return bytes(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav))


#: Part 1, run in a child whose working directory is the checkout timed (this one's or
#: ``--compare``'s), so that each times its own ``RelayCore``: argv[1] a pickle of the datagrams
#: (fuzz datagrams with their kinds, then the agents' frames), argv[2] where to write the times.
CORE_CHILD = """
import inspect, json, pickle, sys, time
from sitl.relay import RelayComms, RelayCore
from vehicle_agent.clock import ManualClock
hellos, datagrams, kinds, real, repeats = pickle.load(open(sys.argv[1], "rb"))
team = {"team_sysids": {1, 2, 3}} if "team_sysids" in inspect.signature(RelayCore).parameters else {}
core = RelayCore(RelayComms(delay_s=0.1), ManualClock(1.0), **team)
for k, hello in enumerate(hellos):
    core.receive(hello, ("127.0.0.1", 1 + k), 0.0)
times = {}
clock = time.perf_counter
for _ in range(repeats):
    for data, kind in zip(datagrams, kinds):
        started = clock()
        core.receive(data, ("127.0.0.1", 3), 1.0)
        times.setdefault(kind, []).append(clock() - started)
    for data in real:
        started = clock()
        core.receive(data, ("127.0.0.1", 1), 1.0)
        times.setdefault("real", []).append(clock() - started)
    core._heap.clear()  # (the deliveries are not the point here)
json.dump(times, open(sys.argv[2], "w"))
"""


def per_kind_us(checkouts: list[tuple[str, Path]], count: int = 50_000, repeats: int = 3,
                rounds: int = 2) -> dict[str, dict[str, tuple[float, float]]]:
    """``checkout label -> kind -> (median, mean)`` microseconds of ``RelayCore.receive`` per
    datagram (``mix``: the corpus's mean), each checkout's core in a child of its own, the
    checkouts taking turns ``rounds`` times."""
    epoch = time.time()
    fuzz = corpus(count, epoch)
    agents = [mavlink2.MAVLink(None, srcSystem=k, srcComponent=AGENT_COMPONENT_ID) for k in (1, 2)]
    real = [bytes(encode_odometry(PeerState(1, complex(i, 0.0), 0.0, 0.0, 1.0, float(i)), epoch, 50.0).pack(agents[0]))
            for i in range(5000)]
    times: dict[str, dict[str, list[float]]] = {label: {} for label, _ in checkouts}
    with tempfile.TemporaryDirectory(prefix="relay-core-") as folder:
        inputs = Path(folder) / "in.pickle"
        inputs.write_bytes(pickle.dumps(([heartbeat(mav) for mav in agents], [bytes(d) for d in fuzz.datagrams],
                                         fuzz.categories, real, repeats)))
        for _ in range(rounds):
            for label, checkout in checkouts:
                output = Path(folder) / f"{label}.json"
                subprocess.run([sys.executable, "-c", CORE_CHILD, str(inputs), str(output)], cwd=checkout, check=True)
                for kind, values in json.loads(output.read_text()).items():
                    times[label].setdefault(kind, []).extend(values)
    shares = {kind: n / len(fuzz) for kind, n in fuzz.counts().items()}
    out = {}
    for label, by_kind in times.items():
        figures = {kind: (float(np.median(v)) * 1e6, float(np.mean(v)) * 1e6) for kind, v in by_kind.items()}
        figures["mix"] = (math.nan, sum(figures[kind][1] * share for kind, share in shares.items()))
        out[label] = figures
    return out


def decoder_us(count: int = 30_000, repeats: int = 3) -> dict[str, dict[str, float]]:
    """``kind -> {decoder: median us}`` of ``decode_datagram`` per datagram (``mix``: the mean),
    the project's decoder and pymavlink's parser taking turns over the same datagrams."""
    fuzz = corpus(count, time.time())
    datagrams = [bytes(d) for d in fuzz.datagrams]
    decoders = {"ours": FrameDecoder(), "pymavlink": PymavlinkDatagrams()}
    times = {name: {kind: [] for kind in CATEGORIES} for name in decoders}
    clock = time.perf_counter
    for _ in range(repeats):
        for name, decoder in decoders.items():
            stats, table = LinkStats(), times[name]
            for data, kind in zip(datagrams, fuzz.categories):
                started = clock()
                decoder.decode_datagram(data, stats)
                table[kind].append(clock() - started)
    out = {kind: {name: float(np.median(times[name][kind])) * 1e6 for name in decoders} for kind in CATEGORIES}
    out["mix"] = {name: float(np.mean([t for v in times[name].values() for t in v])) * 1e6 for name in decoders}
    return out


def relay_step(checkout: Path, rate_per_s: float, step_s: float, delay_s: float) -> dict:
    """One flood step against the relay of ``checkout``: the figures of part 2."""
    (port,) = free_udp_ports(1)
    address = ("127.0.0.1", port)
    with tempfile.TemporaryDirectory(prefix="relay-flood-") as folder:
        stats_path = Path(folder) / "relay.json"
        relay = subprocess.Popen(
            ["taskset", "-c", str(RELAY_CPU), sys.executable, *PROFILE, "-m", "sitl.relay_cli", "--listen",
             f"udpin:127.0.0.1:{port}", "--mission", str(MISSION), "--delay-s", repr(delay_s),
             "--stats-file", str(stats_path)], cwd=checkout, stderr=subprocess.PIPE, text=True)
        a1, a2, flooder = AgentSocket(1), AgentSocket(2), AgentSocket(250)
        arrivals: dict[bytes, float] = {}  # agent 2's datagrams -> kernel receive stamp (UNIX s)

        def pump() -> None:
            arrivals.update((data, stamp) for data, stamp, _ in a2.read_all())

        try:
            deadline = time.monotonic() + 20.0
            while not stats_path.exists():
                if relay.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"relay of {checkout} did not start: {stop_process(relay)}")
                time.sleep(0.02)
            a2.sock.sendto(heartbeat(a2.mav), address)
            time.sleep(0.05)
            a1.sock.sendto(heartbeat(a1.mav), address)
            time.sleep(0.2)
            count = int(rate_per_s * step_s)
            epoch = time.time()
            datagrams = [bytes(d) for d in corpus(count, epoch).datagrams]
            sent: dict[bytes, float] = {}
            steal = StealMeter().start()
            load_before = os.getloadavg()[0]
            cpu_before = cpu_seconds(relay.pid)
            start = time.monotonic()
            next_state = next_hello = start
            sendto = flooder.sock.sendto
            for i, data in enumerate(datagrams):
                if i % 32 == 0:
                    while (ahead_s := start + i / rate_per_s - time.monotonic()) > 0:
                        time.sleep(min(ahead_s, 0.0005))
                    if time.monotonic() >= next_state:
                        state = PeerState(1, complex(len(sent), 0.0), 0.0, 0.0, 1.0, float(len(sent)))
                        frame = bytes(encode_odometry(state, epoch, 50.0).pack(a1.mav))
                        sent[frame] = time.time()
                        a1.sock.sendto(frame, address)
                        next_state += AGENT_PERIOD_S
                        pump()
                    if time.monotonic() >= next_hello:  # agent 2 speaks now and then, as agents do (else
                        a2.sock.sendto(heartbeat(a2.mav), address)  # the flood's sysid-2 frames take its place)
                        next_hello += 0.5
                try:
                    sendto(data, address)
                except BlockingIOError:
                    pass
            wall_s = time.monotonic() - start
            time.sleep(delay_s + 0.3)
            cpu_s = cpu_seconds(relay.pid) - cpu_before
            pump()
            steal_percent = steal.percent()
            load_after = os.getloadavg()[0]
            stop_process(relay)
            stats = json.loads(stats_path.read_text())
        finally:
            if relay.poll() is None:
                stop_process(relay)
            for s in (a1, a2, flooder):
                s.close()
    errors_s = np.array([arrivals[d] - t - delay_s for d, t in sent.items() if d in arrivals])
    read = stats["input"]["datagrams_in"]
    return {"rate_per_s": rate_per_s, "offered_per_s": count / wall_s, "read": read,
            "kernel_drops": stats["input"]["kernel_drops"], "cpu_us_per_datagram": 1e6 * cpu_s / max(read, 1),
            "sent_states": len(sent), "delivered_states": len(errors_s), "error_ms": error_summary_ms(errors_s),
            "relay_error_ms": stats["delay_error_ms"], "load": (load_before, load_after), "steal_percent": steal_percent}


def print_step(label: str, r: dict) -> None:
    e, own = r["error_ms"], r["relay_error_ms"]
    ceiling = 1e6 / r["cpu_us_per_datagram"]
    print(f"  {label:>8} {r['rate_per_s']:>7.0f}/s (offered {r['offered_per_s']:.0f}/s): read {r['read']}, "
          f"kernel drops {r['kernel_drops']}; relay CPU {r['cpu_us_per_datagram']:.1f} us a datagram "
          f"(one core: {ceiling:,.0f}/s); agent 1's states {r['delivered_states']}/{r['sent_states']}, error median "
          f"{e['median']:.2f} p99 {e['p99']:.2f} max {e['max']:.1f} ms; relay's own p99 {own['p99']} ms; "
          f"load {r['load'][0]:.2f}->{r['load'][1]:.2f}, steal {r['steal_percent']:.1f} %", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", type=comma_separated(float, "rates", lambda rate: rate > 0, "> 0"),
                        default=(5000.0, 10000.0, 20000.0, 30000.0),
                        help="flood rates, datagrams a second (default: 5000,10000,20000,30000)")
    parser.add_argument("--step-s", type=float, default=4.0, help="seconds of flood per step (default: %(default)s)")
    parser.add_argument("--delay-s", type=float, default=0.1, help="the relay's delay (default: %(default)s)")
    parser.add_argument("--compare", type=Path, default=None, metavar="DIR",
                        help="also run parts 1 and 3 with the relay of this checkout, alternating")
    parser.add_argument("--skip-core", action="store_true", help="skip parts 1 and 2")
    args = parser.parse_args()
    os.sched_setaffinity(0, {BENCH_CPU})
    print(f"relay flood bench: load {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs; relay on CPU {RELAY_CPU}, "
          f"this bench on CPU {BENCH_CPU}", flush=True)
    checkouts = [("this", REPO)] + ([("compare", args.compare.resolve())] if args.compare else [])
    if not args.skip_core:
        print("1. RelayCore.receive per datagram, by kind (microseconds, median / mean"
              + (", this checkout's | --compare's):" if args.compare else "):"), flush=True)
        figures = per_kind_us(checkouts)
        for kind in (*CATEGORIES, "real", "mix"):
            cells = []
            for label, _ in checkouts:
                median, mean = figures[label][kind]
                cells.append(f"mean {mean:6.1f} -> {1e6 / mean:,.0f}/s on one core" if kind == "mix"
                             else f"{median:6.1f} / {mean:6.1f}")
            print(f"  {kind:>12}: {' | '.join(cells)}")
        print("2. decode_datagram per datagram, by kind (median microseconds: ours / pymavlink's parser):")
        for kind, by_decoder in decoder_us().items():
            ours, theirs = by_decoder["ours"], by_decoder["pymavlink"]
            print(f"  {kind:>12}: {ours:6.1f} / {theirs:6.1f}   ({theirs / ours:.1f}x){'  (mean)' if kind == 'mix' else ''}")
    print(f"3. the relay process through the flood (delay {args.delay_s:g} s, {args.step_s:g} s a step):", flush=True)
    for rate in args.rates:
        for label, checkout in checkouts:
            print_step(label, relay_step(checkout, rate, args.step_s, args.delay_s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
