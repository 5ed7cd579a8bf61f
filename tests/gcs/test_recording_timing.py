"""The recording's cost against a late logger (``gcs/recording.py``): truth stamped with the
source's time (SYSTEM_TIME + time_boot_ms), sampled on the grid by interpolation once every
system has reported past the grid time, whatever the receipt times; and the throttled map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.recording import MissionRecording
from gcs.recording_reader import read_recording
from sitl.cost import mission_cost
from vehicle_agent import frames
from vehicle_agent.mission import mission_from_dict

EPOCH_S = 1_700_000_000.0
DURATION_S = 6.0
RHO_T0_M = 3.0
TARGET = 200
#: vehicle k's boot (mission s), phase of its 10 Hz reports (s), and its motion in 1e-7 deg per report
VEHICLES = {1: (-7.3, 0.013, (9, 0)), 2: (-6.1, 0.047, (-4, 7)), 3: (-5.55, 0.081, (3, -8))}
TARGET_STEP = (0, 3)  # 0.3 m/s east-ish
START = {1: (45, 0), 2: (-180, 270), 3: (360, -90), TARGET: (450, 450)}  # 1e-7 deg from home


def make_mission(count: int = 3):
    initial = [{"position_m": [0.0, 0.0], "heading_rad": 0.0} for _ in range(count)]
    return mission_from_dict({"name": "timing-test", "duration_s": DURATION_S, "vehicles": {"initial": initial},
                              "control": {"law": "beacon"}, "cost": {"rho_t0_m": RHO_T0_M}})


def decoded(message, sysid: int, compid: int = 1):
    packed = message.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    (out,) = mavlink2.MAVLink(None).parse_buffer(packed)
    return out


class Truth:
    """Every system moves in straight lines, its reports every 0.1 s of its own clock landing on
    whole 1e-7 degrees: the true position at any time is the linear function, exactly."""

    def __init__(self, mission) -> None:
        self.home = mission.home
        self.lat0 = int(round(self.home.lat_deg * 1e7))
        self.lon0 = int(round(self.home.lon_deg * 1e7))

    def first_s(self, sysid: int) -> float:
        return 0.0 if sysid == TARGET else -1.0 + VEHICLES[sysid][1]

    def step(self, sysid: int) -> tuple[int, int]:
        return TARGET_STEP if sysid == TARGET else VEHICLES[sysid][2]

    def lat_lon_e7(self, sysid: int, t: float) -> tuple[float, float]:
        i = (t - self.first_s(sysid)) / 0.1
        (dlat, dlon), (lat, lon) = self.step(sysid), START[sysid]
        return self.lat0 + lat + dlat * i, self.lon0 + lon + dlon * i

    def position(self, sysid: int, t: float) -> complex:
        lat, lon = self.lat_lon_e7(sysid, t)
        return complex(frames.global_to_local(lat / 1e7, lon / 1e7, self.home.lat_deg, self.home.lon_deg))

    def velocity_cm_s(self, sysid: int) -> tuple[int, int]:
        v = (self.position(sysid, 1.0) - self.position(sysid, 0.0)) * 100.0  # m/s -> cm/s, mission frame
        return int(round(v.imag)), int(round(v.real))  # north, east

    def report(self, sysid: int, t: float) -> tuple[float, object]:
        """(source mission time, GLOBAL_POSITION_INT stamped with the source's boot time)."""
        lat, lon = self.lat_lon_e7(sysid, t)
        assert abs(lat - round(lat)) < 1e-6 and abs(lon - round(lon)) < 1e-6
        boot_s = 0.0 if sysid == TARGET else VEHICLES[sysid][0]
        vn, ve = self.velocity_cm_s(sysid)
        msg = mavlink2.MAVLink_global_position_int_message(int(round((t - boot_s) * 1000)), int(round(lat)),
                                                           int(round(lon)), 0, 0, vn, ve, 0, 0)
        return t, decoded(msg, sysid)

    def system_time(self, sysid: int, t: float) -> tuple[float, object]:
        boot_s = 0.0 if sysid == TARGET else VEHICLES[sysid][0]
        unix_us = int(round(EPOCH_S * 1e6)) + int(round(t * 1e6))
        return t, decoded(mavlink2.MAVLink_system_time_message(unix_us, int(round((t - boot_s) * 1000))), sysid)

    def stream(self, end_s: float) -> list[tuple[float, object]]:
        """Every message in source-time order: SYSTEM_TIME at 1 Hz (vehicles from -1 s, the target
        from 0 s, each before its first report), GLOBAL_POSITION_INT at 10 Hz."""
        out = []
        for sysid in (*VEHICLES, TARGET):
            first = self.first_s(sysid)
            n = int(math.floor((end_s - first) / 0.1)) + 1
            for i in range(n):
                t = round(first + 0.1 * i, 3)
                if i % 10 == 0:
                    # just before the report (the target's at 0: the stable sort keeps it first)
                    out.append(self.system_time(sysid, t if sysid == TARGET else round(t - 0.001, 3)))
                out.append(self.report(sysid, t))
        out.sort(key=lambda item: item[0])
        return out

    def expected_cost(self, grid: np.ndarray):
        positions = np.array([[self.position(k, g) for k in VEHICLES] for g in grid])
        target = np.array([self.position(TARGET, g) for g in grid])
        centroid = np.abs(positions.mean(axis=1) - target)
        vehicles = np.abs(positions - target[:, None])
        return mission_cost(centroid, vehicles, RHO_T0_M)


def late(stream, burst_s: float = 0.7):
    """Receipt times of a logger that falls further and further behind (2 s at first, 5 s at the
    end) and gets its datagrams in bursts: everything sent in one ``burst_s`` arrives at once."""
    out = []
    for source_s, msg in stream:
        burst = math.floor(source_s / burst_s) * burst_s + burst_s
        out.append((burst + 2.0 + 3.0 * max(burst, 0.0) / DURATION_S, source_s, msg))
    assert [r for r, *_ in out] == sorted(r for r, *_ in out)
    return out


def grid() -> np.ndarray:
    return np.round(np.arange(0, int(round(DURATION_S / 0.1)) + 1) * 0.1, 9)


def run(feed, path, epoch=EPOCH_S):
    recording = MissionRecording(make_mission(), path, epoch_unix_s=epoch)
    for receipt_s, _, msg in feed:
        recording.handle(msg, receipt_s)
    return recording, recording.close()


def test_a_late_bursty_logger_gets_the_cost_of_the_true_positions_on_the_grid(tmp_path):
    truth = Truth(make_mission())
    feed = late(truth.stream(DURATION_S + 0.3))
    assert min(r - s for r, s, _ in feed) > 2.0  # every message is seconds late
    _, summary = run(feed, tmp_path / "late.rrd")
    expected = truth.expected_cost(grid())
    assert summary.samples == len(grid()) and summary.first_sample_s == 0.0
    assert summary.last_sample_s == pytest.approx(DURATION_S)
    assert summary.J == pytest.approx(float(expected.J), rel=1e-6)
    assert summary.J_centroid == pytest.approx(float(expected.J_centroid), rel=1e-6)
    assert summary.J_vehicles == pytest.approx(float(expected.J_vehicles), rel=1e-6)
    data = read_recording(tmp_path / "late.rrd")
    np.testing.assert_allclose(data["/cost/J"].times_s, grid(), atol=1e-9)
    distance = data["/distance/vehicle_2"].scalars()
    np.testing.assert_allclose(distance, [abs(truth.position(2, g) - truth.position(TARGET, g)) for g in grid()],
                               rtol=1e-6)
    # the map shows the truth when it was true, not when the logger got it
    assert data["/map/vehicles/1/position"].times_s[0] == pytest.approx(truth.first_s(1), abs=1e-6)

    # stamped at reception instead (no epoch: the sources' clocks are unknown), the same traffic
    # gives a cost several per cent off: the bug this guards against
    _, by_receipt = run(feed, tmp_path / "receipt.rrd", epoch=None)
    assert abs(by_receipt.J - float(expected.J)) > 0.02 * float(expected.J)


def test_reports_stamped_at_reception_before_the_source_clock_is_known_do_not_hold_samples_back(tmp_path):
    truth = Truth(make_mission())
    feed = late(truth.stream(DURATION_S + 0.3))
    # the vehicles' first SYSTEM_TIME (at -1 s) is lost: their pre-flight reports are stamped at their
    # reception (seconds later than their truth) until the next one, at 0 s
    first = {k: next(i for i, (_, _, m) in enumerate(feed) if m.get_type() == "SYSTEM_TIME" and m.get_srcSystem() == k)
             for k in VEHICLES}
    feed = [item for i, item in enumerate(feed) if i not in first.values()]
    _, summary = run(feed, tmp_path / "lost.rrd")
    # from 0.1 s on (vehicle 3's first source-stamped report is at 0.081 s)
    expected = truth.expected_cost(grid()[1:])
    assert summary.samples == len(grid()) - 1 and summary.first_sample_s == pytest.approx(0.1)
    assert summary.J == pytest.approx(float(expected.J), rel=1e-6)


def test_the_same_traffic_on_time_or_late_gives_the_same_cost(tmp_path):
    truth = Truth(make_mission())
    stream = truth.stream(DURATION_S + 0.3)
    on_time = [(s + 0.002, s, msg) for s, msg in stream]
    _, a = run(on_time, tmp_path / "a.rrd")
    _, b = run(late(stream), tmp_path / "b.rrd")
    assert a.samples == b.samples and a.J == pytest.approx(b.J, rel=1e-9)


def test_messages_out_of_order_are_put_in_their_place(tmp_path):
    truth = Truth(make_mission())
    feed = late(truth.stream(DURATION_S + 0.3))
    # swap a few pairs of vehicle 2's and the target's reports (the later one arrives first)...
    for sysid in (2, TARGET):
        positions = [i for i, (_, _, m) in enumerate(feed)
                     if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == sysid]
        for j in (5, 17, 30, 44):
            i, k = positions[j], positions[j + 1]
            (ri, si, mi), (rk, sk, mk) = feed[i], feed[k]
            feed[i], feed[k] = (ri, sk, mk), (rk, si, mi)
    # ...and deliver one of vehicle 3's early reports again, long after its time was sampled
    old = next(m for _, s, m in feed if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 3 and s > 1.0)
    feed.insert(len(feed) * 3 // 4, (feed[len(feed) * 3 // 4][0], 1.0, old))
    _, summary = run(feed, tmp_path / "swapped.rrd")
    expected = truth.expected_cost(grid())
    assert summary.samples == len(grid())
    assert summary.J == pytest.approx(float(expected.J), rel=1e-6)


def test_the_samples_left_at_close_are_dead_reckoned_up_to_the_duration(tmp_path):
    truth = Truth(make_mission())
    # the traffic stops 0.25 s before the end: the last grid times have no report after them
    feed = late(truth.stream(DURATION_S - 0.25))
    recording, summary = run(feed, tmp_path / "short.rrd")
    expected = truth.expected_cost(grid())
    assert summary.samples == len(grid()) and summary.last_sample_s == pytest.approx(DURATION_S)
    # dead-reckoned with the cm/s velocities: close to, not exactly, the truth
    assert summary.J == pytest.approx(float(expected.J), rel=1e-3)


def test_map_and_series_are_throttled(tmp_path):
    truth = Truth(make_mission())
    feed = late(truth.stream(DURATION_S + 0.3))
    # vehicle 1's ATTITUDE at 50 Hz, and its agent's cmd_rate at 50 Hz (unknown clock: receipt time)
    extra = []
    for i in range(int(DURATION_S * 50)):
        t = i / 50.0
        extra.append((t + 0.001, t, decoded(mavlink2.MAVLink_attitude_message(
            int(round((t - VEHICLES[1][0]) * 1000)), 0, 0, 0, 0, 0, -0.01 * i), 1)))
        extra.append((t + 0.001, t, decoded(mavlink2.MAVLink_named_value_float_message(0, b"cmd_rate", 0.01 * i),
                                            1, 191)))
    # attitude sent by the same late logger: merge by receipt time (stable)
    merged = sorted(feed + [(late([(s, m)])[0][0], s, m) for _, s, m in extra], key=lambda item: item[0])
    recording, summary = run(merged, tmp_path / "throttled.rrd")
    data = read_recording(tmp_path / "throttled.rrd")
    for path, entity in data.items():
        if path.startswith("/map/") and len(entity.times_s):
            seconds = max(entity.times_s[-1] - entity.times_s[0], 0.0)
            # at most 5 rows per mission second (one per 0.2 s), plus the newest at close
            assert len(entity.times_s) <= 5 * seconds + 2, (path, len(entity.times_s), seconds)
    for path in ("/map/vehicles/1/position", "/map/vehicles/1/velocity", "/map/vehicles/1/trail/recent",
                 "/map/target/position", "/map/target/rho_t0", "/map/centroid/position"):
        times = data[path].times_s  # (a trail's ``recent`` ends with its Clear, at close)
        assert len(times) >= 4.5 * (times[-2] - times[0]), path  # and not much fewer either: the 5 Hz are kept
    actual = data["/turn_rate/vehicle_1/actual"]  # on the autopilot's clock: 10 Hz of it
    seconds = actual.times_s[-1] - actual.times_s[0]
    assert 9 * seconds <= len(actual.times_s) <= 10 * seconds + 2
    commanded = data["/turn_rate/vehicle_1/commanded"]  # the agent's clock is unknown: receipt times, in bursts
    assert len(commanded.times_s) <= 10 * (commanded.times_s[-1] - commanded.times_s[0]) + 2
    assert data["/turn_rate/vehicle_1/actual"].scalars()[-1] == pytest.approx(0.01 * (DURATION_S * 50 - 1))
    # the cost series keep every sample
    assert len(data["/cost/J"].times_s) == len(data["/distance/centroid"].times_s) == summary.samples == len(grid())
    # the trails' history is complete: every report (they are more than 5 cm apart)
    history = data["/map/vehicles/1/trail/history"].last("LineStrips2D:strips")[0]
    reports = [m for _, _, m in feed if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1]
    assert len(history) == len(reports)
