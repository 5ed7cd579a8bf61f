"""Benchmark: the mission logger alone, fed a real mission's traffic at its real rate (issue 13, goal 4).

A run folder kept by ``bench/realtime_scale.py --keep DIR`` (or any ``mission run``) holds the
logger's ``mission.tlog``: every frame the logger received, stamped with its arrival on the mission
clock.  This bench starts a real ``swarmtrack logger`` process on a fresh loopback port and sends
it those frames again, each at its recorded mission time (times ``1 / --speedup`` of wall time),
the frames of one source that arrived together in one datagram, as their senders sent them.  So
the logger does the work of that mission without the mission's other processes on the machine.

It prints the logger's CPU (per cent of one core over the replayed stretch, from ``/proc``), what
it kept against what was sent (frames, datagrams the kernel dropped on its full queue), the
lateness of the sender itself (if the sender falls behind, the rate was not offered), and the
load average.  Goal: at most 10 % of a core for N = 20 in real time, no kernel drops at N = 40.

The frames are the recorded ones, so time fields inside them (SYSTEM_TIME, ODOMETRY stamps) are
those of the original epoch: the replayed logger, on a new epoch, stamps their truth at
reception instead (``gcs.recording``: an implausible source clock), which costs the same.

    python bench/realtime_scale.py --vehicles 20 --duration-s 60 --sitl fleet --keep /tmp/kept
    python bench/logger_budget.py /tmp/kept/n20 [--speedup 1] [--repeats 3] [--profile]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import StealMeter
from relay_delay import cpu_seconds, stat_cpu_seconds, stop_process

from gcs.tlog import frame_source, read_tlog
from gcs.ports import free_udp_ports

REPO = Path(__file__).resolve().parents[1]
LEAD_S = 3.0  # wall seconds for the logger to start before the first frame is due
GOAL_PERCENT_N20 = 10.0


def datagrams(run_dir: Path) -> tuple[list[tuple[float, bytes]], int]:
    """The run's tlog as (arrival mission time s, datagram), consecutive frames of one source with
    the same arrival stamp in one datagram; and how many frames in all."""
    epoch_s = json.loads((run_dir / "cost.json").read_text())["epoch_unix_s"]
    out: list[tuple[float, bytes]] = []
    last_key, frames = None, 0
    for record in read_tlog(run_dir / "mission.tlog"):
        frames += 1
        key = (record.timestamp_us, frame_source(record.frame))
        if key == last_key:
            out[-1] = (out[-1][0], out[-1][1] + record.frame)
        else:
            out.append((record.timestamp_us / 1e6 - epoch_s, record.frame))
            last_key = key
    return out, frames


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """User + system CPU seconds of each thread of a process by thread name (Linux /proc; the
    main thread is named after the program, rerun's threads after their jobs), summed over
    threads of one name; empty elsewhere."""
    out: dict[str, float] = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            text = task.joinpath("stat").read_text()
            name, seconds = text.split("(", 1)[1].rsplit(")", 1)[0], stat_cpu_seconds(text)
        except (OSError, IndexError, ValueError):
            continue
        out[name] = out.get(name, 0.0) + seconds
    return out


def replay_once(run_dir: Path, sends: list[tuple[float, bytes]], frames: int, speedup: float,
                profile: Path | None = None) -> dict:
    """One replay of ``sends`` (:func:`datagrams`) into a fresh logger; its figures."""
    first_s, last_s = sends[0][0], sends[-1][0]
    (port,) = free_udp_ports(1)
    with tempfile.TemporaryDirectory(prefix="logger-budget-") as tmp:
        epoch = time.time() + LEAD_S - first_s / speedup  # the first frame is due LEAD_S from now
        logger = subprocess.Popen(
            [sys.executable, *(["-m", "cProfile", "-o", str(profile)] if profile else []), "-m", "gcs.logger_process", "--listen", f"udpin:127.0.0.1:{port}",
             "--mission", str(run_dir / "mission.yaml"), "--out", tmp, "--epoch", repr(epoch),
             "--speedup", repr(speedup), "--duration-s", repr(last_s + 2.0)],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            lateness_s: list[float] = []
            load_before = os.getloadavg()
            time.sleep(max(0.0, epoch + first_s / speedup - time.time() - 0.5))
            cpu_start, wall_start = cpu_seconds(logger.pid), time.time()
            threads_start = thread_cpu_seconds(logger.pid)
            steal = StealMeter().start()
            for mission_s, data in sends:
                due = epoch + mission_s / speedup
                wait = due - time.time()
                if wait > 0:
                    time.sleep(wait)
                else:
                    lateness_s.append(-wait)
                sender.sendto(data, ("127.0.0.1", port))
            cpu_end, wall_end = cpu_seconds(logger.pid), time.time()
            threads_end = thread_cpu_seconds(logger.pid)
            steal_percent = steal.percent()
            load_after = os.getloadavg()
            _, err = logger.communicate(timeout=120)
            stats = json.loads((Path(tmp) / "cost.json").read_text())
        finally:
            stop_process(logger)
            sender.close()
    late = sorted(lateness_s)
    return {
        "cpu_percent": 100.0 * (cpu_end - cpu_start) / (wall_end - wall_start),
        "thread_cpu_percent": {name: round(100.0 * (seconds - threads_start.get(name, 0.0)) / (wall_end - wall_start), 2)
                               for name, seconds in sorted(threads_end.items(), key=lambda kv: -kv[1])
                               if seconds - threads_start.get(name, 0.0) > 0.0},
        "mission_s": last_s - first_s,
        "datagrams_sent": len(sends),
        "frames_sent": frames,
        "frames_logged": stats["frames"],
        "kernel_drops": stats["kernel_drops"],
        "sender_late_p99_ms": 1e3 * late[int(0.99 * (len(late) - 1))] if late else 0.0,
        "load": [load_before, load_after],
        "steal_percent": steal_percent,
        "logger_exit": logger.returncode,
        "logger_stderr_tail": err.strip().splitlines()[-1:] if err else [],
    }


def run(run_dir: Path, speedup: float, repeats: int, profile: bool = False) -> list[dict]:
    cost = json.loads((run_dir / "cost.json").read_text())
    vehicles = cost.get("vehicles")
    sends, frames = datagrams(run_dir)  # read once for every repeat
    rows = []
    for i in range(repeats):
        row = replay_once(run_dir, sends, frames, speedup, Path(tempfile.gettempdir()) / "logger_budget.prof" if profile else None)
        rows.append(row)
        print(f"  repeat {i + 1}: logger {row['cpu_percent']:.1f} % of a core over {row['mission_s']:.0f} s of mission "
              f"at speedup {speedup:g}; frames logged {row['frames_logged']} of {row['frames_sent']} sent, kernel drops "
              f"{row['kernel_drops']}; sender late p99 {row['sender_late_p99_ms']:.2f} ms; load "
              f"{row['load'][0][0]:.2f} -> {row['load'][1][0]:.2f}, host steal {row['steal_percent']:.1f} %", flush=True)
        print("    by thread, % of a core: " + ", ".join(f"{name} {percent:.2f}" for name, percent
                                                       in row["thread_cpu_percent"].items()), flush=True)
    median = statistics.median(r["cpu_percent"] for r in rows)
    print(f"logger, N = {vehicles} at speedup {speedup:g}: median {median:.1f} % of a core of {repeats}; "
          f"kernel drops {sum(r['kernel_drops'] for r in rows)} in all"
          + (f" (goal at N = 20: <= {GOAL_PERCENT_N20:g} %: {'met' if median <= GOAL_PERCENT_N20 else 'NOT met'})"
             if vehicles == 20 and speedup == 1 else ""))
    if profile:
        import pstats

        print("cProfile of the logger (last repeat), top functions by own time:")
        pstats.Stats(str(Path(tempfile.gettempdir()) / "logger_budget.prof")).sort_stats("tottime").print_stats(20)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a kept run folder (mission.tlog, mission.yaml, cost.json)")
    parser.add_argument("--speedup", type=float, default=1.0, help="replay this much faster than recorded")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="run the logger under cProfile and print its top")
    args = parser.parse_args()
    run(args.run_dir, args.speedup, args.repeats, args.profile)
