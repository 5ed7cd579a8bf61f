"""The tlog format (``gcs/tlog.py``): what we write, pymavlink's own readers (``mavutil``, which
``mavlogdump.py`` and MAVExplorer use) read back, and a file cut by a kill -9 still reads."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.tlog import TlogReadStats, TlogWriter, frame_source, mission_time_s, read_tlog
from tests.processes import REPO

EPOCH_US = 1_700_000_000_000_000


def pack(message, sysid: int = 1, compid: int = 1, mavlink1: bool = False) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(message.pack(mav, force_mavlink1=mavlink1))


def sample_frames() -> list[tuple[int, bytes]]:
    """(timestamp_us, frame): a vehicle's telemetry, the target, an agent, 10 ms apart."""
    frames = []
    for i in range(20):
        t = EPOCH_US + i * 10_000
        if i % 4 == 0:
            frames.append((t, pack(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3), sysid=1)))
        elif i % 4 == 1:
            frames.append((t, pack(mavlink2.MAVLink_global_position_int_message(i, 473977420, 85455940, 0, 0, 0, 0, 0, 0),
                                   sysid=1)))
        elif i % 4 == 2:
            frames.append((t, pack(mavlink2.MAVLink_attitude_message(i, 0.0, 0.0, 0.1 * i, 0.0, 0.0, -0.2), sysid=1)))
        else:
            frames.append((t, pack(mavlink2.MAVLink_named_value_float_message(i, b"cmd_rate", 0.01 * i), sysid=2,
                                   compid=191)))
    return frames


def write(path, frames) -> None:
    with TlogWriter(path) as writer:
        for stamp, frame in frames:
            writer.write(stamp, frame)


def run_python(code: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter: pymavlink's mavutil changes process-wide state (it sets
    MAVLINK20 in os.environ when it sees a MAVLink 2 frame), so it stays out of this process."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)


MAVUTIL_DUMP = """
    import json, sys
    from pymavlink import mavutil
    conn = mavutil.mavlink_connection(sys.argv[1] if len(sys.argv) > 1 else {path!r})
    out = []
    while True:
        msg = conn.recv_match()
        if msg is None:
            break
        out.append([msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), round(msg._timestamp * 1e6)])
    print(json.dumps(out))
"""


def test_frames_read_back_unchanged_with_read_tlog(tmp_path):
    path = tmp_path / "mission.tlog"
    frames = sample_frames()
    write(path, frames)
    stats = TlogReadStats()
    records = list(read_tlog(path, stats))
    assert [(r.timestamp_us, r.frame) for r in records] == frames
    assert [r.message.get_type() for r in records][:4] == ["HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE",
                                                           "NAMED_VALUE_FLOAT"]
    assert records[3].message.name == "cmd_rate" and records[3].message.get_srcComponent() == 191
    assert stats.records == 20 and stats.bad_regions == 0 and stats.truncated_bytes == 0
    assert stats.by_type["HEARTBEAT"] == 5
    assert path.stat().st_size == sum(8 + len(f) for _, f in frames)
    assert mission_time_s(records[-1].timestamp_us, EPOCH_US / 1e6) == pytest.approx(0.19, abs=1e-6)


def test_pymavlink_mavutil_reads_our_tlog(tmp_path):
    """mavutil.mavlink_connection(path) -- what mavlogdump.py and MAVExplorer open a log with."""
    path = tmp_path / "mission.tlog"
    frames = sample_frames()
    write(path, frames)
    done = run_python(MAVUTIL_DUMP.format(path=str(path)))
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    assert [row[0] for row in seen] == [r.message.get_type() for r in read_tlog(path)]
    assert [row[3] for row in seen] == [stamp for stamp, _ in frames]  # our timestamps, to the microsecond
    assert {(row[1], row[2]) for row in seen} == {(1, 1), (2, 191)}


def test_timestamps_never_decrease(tmp_path):
    path = tmp_path / "mission.tlog"
    frame = pack(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3))
    with TlogWriter(path) as writer:
        written = [writer.write(stamp, frame) for stamp in (EPOCH_US + 500, EPOCH_US + 100, EPOCH_US + 900)]
    assert written == [EPOCH_US + 500, EPOCH_US + 500, EPOCH_US + 900]  # a clock step back is held
    stamps = [r.timestamp_us for r in read_tlog(path)]
    assert stamps == written and stamps == sorted(stamps)


def test_writer_flushes_within_its_period(tmp_path):
    """Records reach the operating system at least every flush period (a kill -9 then loses no more)."""
    now = [0.0]
    path = tmp_path / "mission.tlog"
    writer = TlogWriter(path, flush_period_s=1.0, monotonic=lambda: now[0])
    frame = pack(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3))
    writer.write(EPOCH_US, frame)
    assert path.stat().st_size == 0  # still in this process's buffer
    now[0] = 1.0
    writer.maybe_flush()  # an idle loop
    assert path.stat().st_size == 8 + len(frame)
    writer.write(EPOCH_US + 1, frame)
    now[0] = 2.5
    writer.write(EPOCH_US + 2, frame)  # a write past the period flushes too
    assert path.stat().st_size == 3 * (8 + len(frame))
    writer.close()
    assert writer.closed


def test_a_file_cut_mid_frame_reads_every_complete_frame_and_mavlogdump_prints_them(tmp_path):
    path = tmp_path / "mission.tlog"
    frames = sample_frames()
    write(path, frames)
    data = path.read_bytes()
    ends = []
    offset = 0
    for _, frame in frames:
        offset += 8 + len(frame)
        ends.append(offset)
    for complete in (0, 1, 7, 19):
        for extra in (3, 8, 8 + 5):  # inside the timestamp, right after it, inside the frame
            cut = tmp_path / f"cut_{complete}_{extra}.tlog"
            cut.write_bytes(data[: (ends[complete - 1] if complete else 0) + extra])
            stats = TlogReadStats()
            records = list(read_tlog(cut, stats))
            assert [(r.timestamp_us, r.frame) for r in records] == frames[:complete]
            assert stats.truncated_bytes == extra and stats.bad_regions == 0
    cut = tmp_path / "killed.tlog"
    cut.write_bytes(data[: ends[9] + 13])
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", str(cut)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    lines = [line for line in dump.stdout.splitlines() if "{" in line]
    assert len(lines) == 10
    assert "HEARTBEAT" in lines[0] and "GLOBAL_POSITION_INT" in lines[1] and "lat : 473977420" in lines[1]
    assert "NAMED_VALUE_FLOAT" in lines[3] and "cmd_rate" in lines[3]


def test_garbage_inside_the_file_is_skipped_and_counted(tmp_path):
    path = tmp_path / "mission.tlog"
    frames = sample_frames()
    good = b"".join(stamp.to_bytes(8, "big") + frame for stamp, frame in frames[:5])
    rest = b"".join(stamp.to_bytes(8, "big") + frame for stamp, frame in frames[6:])
    corrupted = bytearray(frames[5][1])
    corrupted[-1] ^= 0xFF  # bad CRC
    path.write_bytes(good + b"\x00\xfd\x13garbage" + frames[5][0].to_bytes(8, "big") + bytes(corrupted) + rest)
    stats = TlogReadStats()
    records = list(read_tlog(path, stats))
    assert [(r.timestamp_us, r.frame) for r in records] == frames[:5] + frames[6:]
    assert stats.bad_regions == 1 and stats.bad_bytes == 10 + 8 + len(corrupted)


def test_mavlink1_signed_and_unknown_frames_are_records_too(tmp_path):
    path = tmp_path / "mission.tlog"
    v1 = pack(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3), sysid=7, mavlink1=True)
    signer = mavlink2.MAVLink(None, srcSystem=8, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = bytes(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3).pack(signer))
    header = bytes([0xFD, 3, 0, 0, 0, 9, 1]) + (54321).to_bytes(3, "little")  # an id outside common.xml
    unknown = header + b"\x01\x02\x03" + b"\xaa\xbb"
    write(path, [(EPOCH_US, v1), (EPOCH_US + 1, signed), (EPOCH_US + 2, unknown)])
    records = list(read_tlog(path))
    assert [r.frame for r in records] == [v1, signed, unknown]
    assert [r.message.get_type() for r in records] == ["HEARTBEAT", "HEARTBEAT", "UNKNOWN_54321"]
    assert [frame_source(r.frame) for r in records] == [(7, 1), (8, 1), (9, 1)]
    assert len(signed) == 12 + 9 + 13


def test_read_tlog_errors_are_one_line(tmp_path):
    from gcs.tlog import TlogError

    with pytest.raises(TlogError, match=r"nope\.tlog: no such file$"):
        list(read_tlog(tmp_path / "nope.tlog"))
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert list(read_tlog(empty)) == []
