"""The mission logger as a real process (``python -m gcs.logger_process``) on loopback UDP, fed by
a real SITL vehicle and target emulator, by raw datagrams, and stopped by SIGTERM or SIGKILL;
and the replay of its tlog (``python -m gcs.replay``)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.recording_reader import read_recording
from gcs.tlog import TlogReadStats, read_tlog
from sitl.target import TargetTrajectory
from tests.processes import REPO, ChildProcesses, free_udp_port
from vehicle_agent.mission import load_mission

SPEEDUP = 4.0
MISSION_YAML = """\
name: logger-test
duration_s: 60.0
vehicles:
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
control: {law: beacon}
target: {sensor_period_s: 0.5}
cost: {rho_t0_m: 2.0}
"""


@pytest.fixture
def mission_file(tmp_path) -> Path:
    path = tmp_path / "mission.yaml"
    path.write_text(MISSION_YAML)
    return path


def read_stats(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def wait_for(condition, timeout_s: float, what: str, child=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        if child is not None and child.poll() is not None:
            raise AssertionError(f"child exited with {child.returncode} while waiting for {what}: {child.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def start_logger(processes: ChildProcesses, mission_file: Path, out: Path, port: int, epoch: float, *extra: str):
    child = processes.start("gcs.logger_process", "--listen", f"udpin:127.0.0.1:{port}", "--mission", str(mission_file),
                            "--out", str(out), "--speedup", str(SPEEDUP), "--epoch", repr(epoch), *extra)
    wait_for(lambda: read_stats(out / "cost.json"), 20.0, "the logger to start", child)
    return child


def replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.replay", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=60)


def test_logger_records_a_sitl_vehicle_and_the_target(processes, mission_file, tmp_path):
    out = tmp_path / "run"
    port = free_udp_port()
    # (3 s: the target must be running by t = 0 for its first sample to be on time, and it starts
    # only once the logger is up; with 1 s, the first run in a fresh venv, importing rerun and
    # compiling every module, stamped the t = 0 sample 0.52 s late)
    epoch = time.time() + 3.0
    clock = ["--speedup", str(SPEEDUP), "--epoch", repr(epoch)]
    logger = start_logger(processes, mission_file, out, port, epoch)
    vehicle = processes.start("sitl", "vehicle", "--mission", str(mission_file), "--vehicle", "1",
                              "--out", f"udpout:127.0.0.1:{port}", *clock)
    target = processes.start("sitl", "target", "--mission", str(mission_file), "--out", f"udpout:127.0.0.1:{port}",
                             *clock)
    wait_for(lambda: (s := read_stats(out / "cost.json")) and s["samples"] >= 40, 20.0, "4 s of cost samples", logger)
    processes.stop(logger)
    assert logger.returncode == 0, logger.stderr
    processes.stop(vehicle)
    processes.stop(target)

    stats = read_stats(out / "cost.json")
    assert stats["running"] is False and stats["epoch_unix_s"] == epoch
    assert math.isfinite(stats["J"]) and stats["J"] > 0 and stats["samples"] >= 40
    assert stats["J"] == pytest.approx(stats["J_centroid"] + stats["J_vehicles"], rel=1e-12)
    # (a vehicle sends the frames due together in one datagram: links.send_frames)
    assert stats["bad_frames"] == 0 and stats["kernel_drops"] == 0 and 0 < stats["datagrams"] < stats["frames"]
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "FOLLOW_TARGET"} <= set(stats["by_type"])
    assert set(stats["by_sysid"]) == {"1", "200"}

    # the tlog: every frame, stamped on the mission clock
    read = TlogReadStats()
    records = list(read_tlog(out / "mission.tlog", read))
    assert len(records) == stats["frames"] and read.bad_regions == 0 and read.truncated_bytes == 0
    stamps = [r.timestamp_us for r in records]
    assert stamps == sorted(stamps)
    kinds = {(r.message.get_type(), r.message.get_srcSystem()) for r in records}
    assert {("HEARTBEAT", 1), ("GLOBAL_POSITION_INT", 1), ("FOLLOW_TARGET", 200), ("GLOBAL_POSITION_INT", 200)} <= kinds
    for r in records:
        if r.message.get_type() == "FOLLOW_TARGET":  # received just after the sample's mission time
            assert 0.0 <= r.timestamp_us / 1e6 - epoch - r.message.timestamp / 1000.0 < 0.5
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", "FOLLOW_TARGET",
                           str(out / "mission.tlog")], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0 and dump.stdout.count("FOLLOW_TARGET {") == stats["by_type"]["FOLLOW_TARGET"]

    # the recording: the map and the series; the (disarmed) vehicle sits at its start, (0, 0)
    data = read_recording(out / "mission.rrd")
    for path in ("/map/vehicles/1/position", "/map/vehicles/1/trail/history", "/map/target/position",
                 "/map/target/path/history", "/map/target/rho_t0", "/map/centroid/position", "/distance/vehicle_1",
                 "/distance/centroid", "/cost/J", "/cost/J_centroid", "/cost/J_vehicles", "/turn_rate/vehicle_1/actual",
                 "/log/vehicle_1"):
        assert path in data, path
    distance = data["/distance/vehicle_1"]
    truth = np.abs(TargetTrajectory(load_mission(mission_file).target).state(distance.times_s).position_m)
    np.testing.assert_allclose(distance.scalars(), truth, atol=0.03)  # reports dead-reckoned to the samples
    np.testing.assert_allclose(data["/turn_rate/vehicle_1/actual"].scalars(), 0.0)
    assert data["/cost/J"].scalars()[-1] == pytest.approx(stats["J"], rel=1e-12)
    assert data["/map/vehicles/1/position"].last("Points2D:positions")[0] == pytest.approx([0.0, 0.0], abs=0.02)

    # replaying the tlog with the mission's epoch rebuilds the same cost; without, nearly the same
    exact = replay(str(out / "mission.tlog"), "-o", str(tmp_path / "replay.rrd"), "--mission", str(mission_file),
                   "--epoch", repr(epoch), "--json")
    assert exact.returncode == 0, exact.stderr
    rebuilt = json.loads(exact.stdout)
    assert rebuilt["J"] == stats["J"] and rebuilt["samples"] == stats["samples"]
    assert rebuilt["frames"] == stats["frames"] and rebuilt["by_sysid"] == stats["by_sysid"]
    assert read_recording(tmp_path / "replay.rrd")["/cost/J"].scalars()[-1] == stats["J"]
    # next to the tlog is the mission's own recording: kept unless --force
    original = (out / "mission.rrd").read_bytes()
    refused = replay(str(out / "mission.tlog"), "--mission", str(mission_file), "--json")
    assert refused.returncode == 2 and "exists" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
    assert (out / "mission.rrd").read_bytes() == original
    inferred = replay(str(out / "mission.tlog"), "--mission", str(mission_file), "--json", "--force")
    assert inferred.returncode == 0, inferred.stderr
    guessed = json.loads(inferred.stdout)
    # the target's SYSTEM_TIME gives the epoch to its millisecond truncation (of mission time)
    assert guessed["epoch_source"] == "SYSTEM_TIME" and abs(guessed["epoch_unix_s"] - epoch) < 0.0011
    assert guessed["J"] == pytest.approx(stats["J"], rel=0.02)
    assert (out / "mission.rrd").exists() and guessed["rrd"] == str(out / "mission.rrd")


def test_after_kill_9_the_tlog_written_so_far_is_readable(processes, mission_file, tmp_path):
    out = tmp_path / "run"
    port = free_udp_port()
    epoch = time.time() + 0.5
    logger = start_logger(processes, mission_file, out, port, epoch)
    processes.start("sitl", "vehicle", "--mission", str(mission_file), "--vehicle", "1",
                    "--out", f"udpout:127.0.0.1:{port}", "--speedup", str(SPEEDUP), "--epoch", repr(epoch))
    wait_for(lambda: (s := read_stats(out / "cost.json")) and s["frames"] >= 100, 20.0, "100 frames", logger)
    time.sleep(0.6)  # > the logger's flush period
    os.kill(logger.pid, signal.SIGKILL)
    logger.wait(timeout=10)
    assert logger.returncode == -signal.SIGKILL
    stats = read_stats(out / "cost.json")  # the last periodic one, intact (written atomically)
    assert stats["running"] is True
    read = TlogReadStats()
    records = list(read_tlog(out / "mission.tlog", read))
    assert len(records) >= stats["frames"] >= 100 and read.bad_regions == 0
    assert {r.message.get_srcSystem() for r in records} == {1}
    assert (out / "mission.tlog").stat().st_size > 0
    data = read_recording(out / "mission.rrd")  # no footer, still readable by scanning
    assert "/map" in data and "/map/vehicles/1/position" in data


def test_garbage_datagrams_are_counted_and_the_logger_keeps_logging(processes, mission_file, tmp_path):
    out = tmp_path / "run"
    port = free_udp_port()
    logger = start_logger(processes, mission_file, out, port, time.time())
    encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    valid = []
    rng = np.random.default_rng(7)
    garbage = [bytes(rng.integers(0, 256, size=int(n), dtype=np.uint8)) for n in rng.integers(1, 200, size=15)]
    heartbeat = bytes(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3).pack(encoder))
    bad_crc = bytearray(heartbeat)
    bad_crc[-1] ^= 0xFF
    garbage += [heartbeat[:7], bytes(bad_crc), b"\xfd" * 40, b"\xfe\x09garbage"]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for i, junk in enumerate(garbage):
            sock.sendto(junk, ("127.0.0.1", port))
            frame = bytes(mavlink2.MAVLink_named_value_float_message(i, b"cmd_rate", 0.1 * i).pack(encoder))
            valid.append(frame)
            sock.sendto(frame, ("127.0.0.1", port))
        tail = bytes(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3).pack(encoder))
        valid.append(tail)
        sock.sendto(tail + b"\x00\x01trailing junk", ("127.0.0.1", port))  # a good frame, then junk
    wait_for(lambda: (s := read_stats(out / "cost.json")) and s["frames"] >= len(valid), 10.0, "the valid frames",
             logger)
    assert logger.poll() is None  # still running
    processes.stop(logger)
    assert logger.returncode == 0, logger.stderr
    stats = read_stats(out / "cost.json")
    assert stats["frames"] == len(valid) and stats["bad_frames"] >= len(garbage)
    assert stats["by_type"] == {"NAMED_VALUE_FLOAT": len(garbage), "HEARTBEAT": 1}
    assert [r.frame for r in read_tlog(out / "mission.tlog")] == valid  # exactly the valid frames, unchanged
    # the burst arrived within milliseconds: the series is throttled to 10 Hz of mission time (each
    # datagram has its own arrival stamp), its first row the first value and its last the newest
    commanded = read_recording(out / "mission.rrd")["/turn_rate/vehicle_1/commanded"].scalars()
    sent = [0.1 * i for i in range(len(garbage))]
    assert 2 <= len(commanded) <= len(sent)
    assert commanded[0] == pytest.approx(sent[0], abs=1e-6) and commanded[-1] == pytest.approx(sent[-1], abs=1e-6)
    assert all(any(abs(c - v) < 1e-6 for v in sent) for c in commanded) and list(commanded) == sorted(commanded)


def test_bad_inputs_print_one_line_and_exit_2(mission_file, tmp_path):
    def run(module: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True,
                              timeout=60)

    missing = run("gcs.logger_process", "--mission", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o"))
    sending = run("gcs.logger_process", "--mission", str(mission_file), "--listen", "udpout:127.0.0.1:9")
    no_tlog = run("gcs.replay", str(tmp_path / "nope.tlog"), "--mission", str(mission_file))
    from gcs.tlog import TlogWriter

    with TlogWriter(tmp_path / "no_target.tlog") as writer:
        encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        writer.write(1_700_000_000_000_000, mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3).pack(encoder))
    no_epoch = run("gcs.replay", str(tmp_path / "no_target.tlog"), "--mission", str(mission_file))
    for done, text in ((missing, "nope.yaml: no such file"), (sending, "the logger listens"),
                       (no_tlog, "nope.tlog: no such file"), (no_epoch, "give --epoch")):
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and text in done.stderr, done.stderr
    assert not (tmp_path / "o").exists()


def test_swarmtrack_logger_and_replay_name_themselves_so(mission_file, tmp_path):
    """``swarmtrack logger`` and ``swarmtrack replay`` (the real command line, ``gcs/cli.py``)
    parse the logger's and the replay's flags and say ``swarmtrack logger: error: ...``, not
    their module's name, in their one-line errors and their usage."""
    def swarmtrack(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "gcs", *args], cwd=REPO, capture_output=True, text=True,
                              timeout=60)

    bad_viewer = swarmtrack("logger", "--mission", str(mission_file), "--connect", "ftp://10.0.0.5:9876")
    no_tlog = swarmtrack("replay", str(tmp_path / "nope.tlog"), "--mission", str(mission_file))
    bad_sysid = swarmtrack("replay", str(tmp_path / "nope.tlog"), "--mission", str(mission_file),
                           "--target-sysid", "999")
    for done, text in ((bad_viewer, "swarmtrack logger: error: argument --connect: expected rerun+http://"),
                       (no_tlog, "swarmtrack replay: error: " + str(tmp_path / "nope.tlog") + ": no such file"),
                       (bad_sysid, "swarmtrack replay: error: argument --target-sysid: expected a system id 1-254")):
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and done.stderr.startswith(text), done.stderr
    for command in ("logger", "replay"):
        shown = swarmtrack(command, "--help")
        assert shown.returncode == 0 and shown.stdout.startswith(f"usage: swarmtrack {command} "), shown.stdout


def test_viewer_addresses_become_rerun_urls():
    import argparse

    from gcs.logger_process import viewer_url

    assert viewer_url("10.0.0.5:9876") == "rerun+http://10.0.0.5:9876/proxy"
    assert viewer_url(":9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert viewer_url("rerun+http://10.0.0.5:9876/proxy") == "rerun+http://10.0.0.5:9876/proxy"
    for bad in ("ftp://10.0.0.5:9876", "10.0.0.5", "10.0.0.5:0", "10.0.0.5:http"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected rerun"):
            viewer_url(bad)


def test_each_datagram_gets_its_own_arrival_stamp_though_read_in_one_batch():
    from gcs.logger_process import StampedReader
    from vehicle_agent.clock import MissionClock
    from vehicle_agent.links import open_link

    port = free_udp_port()
    link = open_link(f"udpin:127.0.0.1:{port}")
    clock = MissionClock(time.time(), SPEEDUP)
    for kernel_stamps in (True, False):
        reader = StampedReader(link, clock, kernel_stamps=kernel_stamps)
        encoder = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        sent = []
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                # Linux turns receive stamping on lazily: the first datagram after may be stamped
                # when it is read; one to warm up, dropped
                sock.sendto(b"warm-up", ("127.0.0.1", port))
                time.sleep(0.05)
                reader.read()
                warm = reader.stamped
                for i in range(3):
                    sent.append(clock.now_s())
                    sock.sendto(bytes(mavlink2.MAVLink_named_value_float_message(i, b"x", i).pack(encoder)),
                                ("127.0.0.1", port))
                    time.sleep(0.05)
            time.sleep(0.1)  # a busy logger: all three wait in the socket when it reads
            read_at = clock.now_s()
            batch = reader.read()
        finally:
            reader.close()
        assert [m[0].time_boot_ms for _, m in batch] == [0, 1, 2]
        arrivals = [a for a, _ in batch]
        if reader.kernel_stamps:  # Linux: the kernel's stamps, 50 ms (x speed-up) apart, not the read time
            assert reader.stamped - warm == 3
            np.testing.assert_allclose(np.diff(arrivals), 0.05 * SPEEDUP, atol=0.02 * SPEEDUP)
            # Stamped at arrival (well before the read, 0.1 s after the last send), not when read;
            # the bound leaves a busy machine 40 ms between a send and its kernel stamp.
            assert all(-1e-3 <= a - s < 0.04 * SPEEDUP for a, s in zip(arrivals, sent))
            assert all(a < read_at - 0.05 * SPEEDUP for a in arrivals)
        else:  # read one after the other: in order, each its own stamp, all after the sends
            assert arrivals == sorted(arrivals) and arrivals[0] >= read_at
    assert link.stats.datagrams_in == 8 and link.stats.bad_frames == 2  # (the warm-ups are no MAVLink)
    link.close()
