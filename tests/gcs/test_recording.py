"""The rerun recording (``gcs/recording.py``): synthetic MAVLink in, the .rrd read back with
rerun's own reader (``rerun.chunk.RrdReader``, through ``gcs.recording_reader.read_recording``)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs.recording import MissionRecording
from gcs.recording_reader import read_recording
from sitl.cost import mission_cost
from vehicle_agent import frames
from vehicle_agent.mission import mission_from_dict

EPOCH_S = 1_700_000_000.0


def make_mission(count: int = 3, rho_t0_m: float = 3.0, duration_s: float = 2.0):
    initial = [{"position_m": [0.0, 0.0], "heading_rad": 0.0} for _ in range(count)]
    return mission_from_dict({"name": "rec-test", "duration_s": duration_s, "vehicles": {"initial": initial},
                              "control": {"law": "beacon"}, "cost": {"rho_t0_m": rho_t0_m}})


def decoded(message, sysid: int, compid: int = 1):
    """``message`` as a receiver sees it: packed by (sysid, compid), parsed by pymavlink."""
    packed = message.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid))
    (out,) = mavlink2.MAVLink(None).parse_buffer(packed)
    return out


class Feed:
    """Builds truth messages from mission-frame positions, remembering the truth each one carries
    (the position its integer lat/lon decodes to, as the recording must compute it)."""

    def __init__(self, mission) -> None:
        self.home = mission.home
        self.events: list[tuple[float, int, complex, complex]] = []  # (arrival s, sysid, position, velocity)

    def gpi(self, sysid: int, position_m: complex, arrival_s: float, velocity_ne=(0.0, 0.0)):
        lat, lon = frames.local_to_global(position_m, self.home.lat_deg, self.home.lon_deg)
        lat_e7, lon_e7 = int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))
        truth = complex(frames.global_to_local(lat_e7 / 1e7, lon_e7 / 1e7, self.home.lat_deg, self.home.lon_deg))
        assert abs(truth - position_m) < 0.02  # the 1e-7 deg quantisation
        vn_cm_s, ve_cm_s = int(round(velocity_ne[0] * 100)), int(round(velocity_ne[1] * 100))
        self.events.append((arrival_s, sysid, truth, complex(ve_cm_s / 100.0, vn_cm_s / 100.0)))
        return decoded(mavlink2.MAVLink_global_position_int_message(0, lat_e7, lon_e7, 0, 0, vn_cm_s, ve_cm_s, 0, 0),
                       sysid)


def fly(recording: MissionRecording, feed: Feed):
    """Three vehicles and a target, 10 Hz each, t = -0.3 .. 2.6 s; vehicle 3 from t = 0.3 s."""
    for i in range(30):
        t = -0.3 + 0.1 * i
        recording.handle(feed.gpi(1, complex(t, 0.0), t + 0.013, (0.0, 1.0)), t + 0.013)
        recording.handle(feed.gpi(2, complex(3.0, 2.0 * t), t + 0.026, (2.0, 0.0)), t + 0.026)
        if t > 0.25:
            recording.handle(feed.gpi(3, complex(-2.0, 1.0), t + 0.039), t + 0.039)
        recording.handle(feed.gpi(200, complex(5.0 + 0.3 * t, 5.0), t + 0.05, (0.0, 0.3)), t + 0.05)


def expected_samples(events, vehicle_count: int, target_sysid: int, period_s: float, duration_s: float):
    """The grid samples over ``events`` (independent of the recording's code): each system's
    position at the sample time, interpolated linearly between its last report at or before it
    and its first report after it (past its last report: dead-reckoned with that report's
    velocity, for at most 0.5 s), from the time every system has reported."""
    events = sorted(events)
    last_arrival = events[-1][0]
    by_system: dict[int, list] = {}
    for arrival, sysid, position, velocity in events:
        by_system.setdefault(sysid, []).append((arrival, position, velocity))
    systems = list(range(1, vehicle_count + 1)) + [target_sysid]
    start = max(by_system[s][0][0] for s in systems)

    def at(sysid: int, g: float) -> complex:
        reports = by_system[sysid]
        before = [r for r in reports if r[0] <= g]
        after = [r for r in reports if r[0] > g]
        a = before[-1]
        if not after or a[0] == g:
            return a[1] + a[2] * min(g - a[0], 0.5)
        b = after[0]
        return a[1] + (b[1] - a[1]) * (g - a[0]) / (b[0] - a[0])

    times, centroid, vehicles = [], [], []
    k = 0
    while k * period_s <= min(duration_s, last_arrival) + 1e-9:
        g = k * period_s
        k += 1
        if g < start - 1e-9:
            continue
        positions = np.array([at(v, g) for v in range(1, vehicle_count + 1)])
        target = at(target_sysid, g)
        times.append(g)
        centroid.append(abs(positions.mean() - target))
        vehicles.append(np.abs(positions - target))
    return np.array(times), np.array(centroid), np.array(vehicles)


@pytest.fixture
def flown(tmp_path):
    mission = make_mission()
    path = tmp_path / "mission.rrd"
    recording = MissionRecording(mission, path, epoch_unix_s=EPOCH_S)
    feed = Feed(mission)
    fly(recording, feed)
    summary = recording.close()
    return mission, feed, summary, read_recording(path), path


def test_distance_series_are_the_known_distances_on_the_cost_grid(flown):
    mission, feed, summary, data, _ = flown
    times, centroid, vehicles = expected_samples(feed.events, 3, 200, 0.1, mission.duration_s)
    # vehicle 3 first reports at 0.339 s: the first sample is at 0.4 s; the mission ends at 2.0 s
    assert times[0] == pytest.approx(0.4) and times[-1] == pytest.approx(2.0) and len(times) == 17
    for k in (1, 2, 3):
        series = data[f"/distance/vehicle_{k}"]
        np.testing.assert_allclose(series.times_s, times, atol=1e-9)
        np.testing.assert_allclose(series.scalars(), vehicles[:, k - 1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["/distance/centroid"].scalars(), centroid, rtol=0, atol=1e-9)
    # and against the geometry itself, at t = 1.0 s: the dead-reckoned reports are late only by their
    # latency (13 ms at 1 m/s, 26 ms at 2 m/s, 50 ms at 0.3 m/s in this feed), not by a whole period
    i = int(np.argmin(np.abs(times - 1.0)))
    target = complex(5.0 + 0.3 * 1.0, 5.0)
    assert data["/distance/vehicle_1"].scalars()[i] == pytest.approx(abs(complex(1.0, 0.0) - target), abs=0.04)
    assert data["/distance/vehicle_2"].scalars()[i] == pytest.approx(abs(complex(3.0, 2.0) - target), abs=0.07)
    np.testing.assert_allclose(data["/distance/rho_t0"].scalars(), 3.0)


def test_final_cost_equals_mission_cost_of_the_same_samples(flown):
    mission, feed, summary, data, _ = flown
    times, centroid, vehicles = expected_samples(feed.events, 3, 200, 0.1, mission.duration_s)
    expected = mission_cost(centroid, vehicles, 3.0)
    assert summary.samples == len(times) == len(data["/cost/J"].times_s)
    assert summary.J == pytest.approx(float(expected.J), rel=0, abs=1e-9)
    assert summary.J_centroid == pytest.approx(float(expected.J_centroid), rel=0, abs=1e-9)
    assert summary.J_vehicles == pytest.approx(float(expected.J_vehicles), rel=0, abs=1e-9)
    assert data["/cost/J"].scalars()[-1] == pytest.approx(float(expected.J), rel=0, abs=1e-9)
    # the recording's own series, read back, give the same J: the file is self-consistent
    from_file = mission_cost(data["/distance/centroid"].scalars(),
                             np.stack([data[f"/distance/vehicle_{k}"].scalars() for k in (1, 2, 3)], axis=-1), 3.0)
    assert float(from_file.J) == pytest.approx(data["/cost/J"].scalars()[-1], rel=0, abs=1e-9)
    assert data["/cost/J_centroid"].scalars()[-1] + data["/cost/J_vehicles"].scalars()[-1] == pytest.approx(
        data["/cost/J"].scalars()[-1], abs=1e-12)
    # J(t) is the running cost: its first value is the first sample's cost alone
    first = mission_cost(centroid[:1], vehicles[:1], 3.0)
    assert data["/cost/J"].scalars()[0] == pytest.approx(float(first.J), abs=1e-9)
    assert sum(summary.J_by_vehicle.values()) == pytest.approx(summary.J_vehicles, abs=1e-12)


def test_map_positions_trails_centroid_and_the_rho_t0_circle(flown):
    mission, feed, summary, data, _ = flown
    for path in ("/map", "/map/home", "/map/target/position", "/map/target/path/history", "/map/target/rho_t0",
                 "/map/centroid/position", "/map/centroid/trail/history", "/map/vehicles/1/position",
                 "/map/vehicles/1/velocity", "/map/vehicles/1/trail/history", "/map/vehicles/3/trail/recent"):
        assert path in data, path
    assert data["/map"].static["Transform3D:scale"] == [pytest.approx([1.0, -1.0, 1.0])]  # north up on screen
    v1 = [e for e in feed.events if e[1] == 1]  # (arrival, sysid, position, velocity)
    positions = data["/map/vehicles/1/position"].columns["Points2D:positions"]
    # throttled to 5 Hz of mission time (one row per 0.2 s bucket), plus the newest report at close
    buckets = {math.floor(e[0] / 0.2 + 1e-9) for e in v1}
    assert len(buckets) <= len(positions) <= len(buckets) + 1 < len(v1)
    assert positions[-1][0] == pytest.approx([v1[-1][2].real, v1[-1][2].imag], abs=1e-5)
    assert data["/map/vehicles/1/position"].times_s[0] == pytest.approx(-0.3 + 0.013)
    # the style (label, colour, radius) is logged once, static; each row carries the position only
    assert data["/map/vehicles/1/position"].static["Points2D:labels"] == ["UAV 1"]
    assert data["/map/vehicles/1/position"].last("Points2D:labels") is None
    assert data["/map/vehicles/2/velocity"].last("Arrows2D:vectors")[0] == pytest.approx([0.0, 2.0])  # east, north
    # the final trail is the whole path (points at least 5 cm apart), ending where the vehicle is
    trail = np.array(data["/map/vehicles/1/trail/history"].last("LineStrips2D:strips")[0])
    assert trail[0] == pytest.approx([v1[0][2].real, v1[0][2].imag], abs=1e-5)
    assert trail[-1] == pytest.approx([v1[-1][2].real, v1[-1][2].imag], abs=1e-5)
    assert len(trail) == len(v1)
    circle = np.array(data["/map/target/rho_t0"].last("LineStrips2D:strips")[0])
    target = [e for e in feed.events if e[1] == 200][-1][2]
    np.testing.assert_allclose(np.hypot(circle[:, 0] - target.real, circle[:, 1] - target.imag), 3.0, atol=1e-5)
    centroid = data["/map/centroid/position"]
    # a cost sample every 0.1 s, the centroid on the map every 0.2 s (and the last sample's at close)
    sample_buckets = {math.floor(t / 0.2 + 1e-9) for t in data["/cost/J"].times_s}
    assert len(sample_buckets) <= len(centroid.times_s) <= len(sample_buckets) + 1 < summary.samples
    assert centroid.times_s[-1] == pytest.approx(summary.last_sample_s)


def test_turn_rates_delays_ages_odometry_and_text(tmp_path):
    mission = make_mission(count=2, duration_s=10.0)
    path = tmp_path / "mission.rrd"
    recording = MissionRecording(mission, path, epoch_unix_s=EPOCH_S)
    typemask_rate = 1479  # velocity + yaw rate, as MAVSDK and ArduCopter GUIDED send it
    for i in range(5):
        t = 0.1 * i
        recording.handle(decoded(mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.2 - i), 1), t)
        recording.handle(decoded(mavlink2.MAVLink_position_target_local_ned_message(
            0, mavlink2.MAV_FRAME_LOCAL_NED, typemask_rate, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0.1 * i), 1), t)
        recording.handle(decoded(mavlink2.MAVLink_position_target_local_ned_message(
            0, mavlink2.MAV_FRAME_LOCAL_NED, typemask_rate | 2048, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 9.0), 2), t)  # no rate
        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(0, b"cmd_rate", 0.5 + i), 1, 191), t)
        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(0, b"msg_delay", 0.25), 2, 191), t)
        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(0, b"nbr_age_1", 0.7 + i), 2, 191), t)
        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(0, b"battery", 12.5), 2, 191), t)
    from vehicle_agent.state_codec import PeerState, encode_odometry

    state = PeerState(sysid=2, position_m=complex(4.0, -1.0), heading_rad=0.3, turn_rate_rad_s=0.1, speed_m_s=1.0,
                      stamp_s=0.5)
    recording.handle(decoded(encode_odometry(state, EPOCH_S), 2, 191), 0.75)
    recording.handle(decoded(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_WARNING,
                                                                 b"Setpoints lost for 3 s: loitering"), 1), 0.8)
    armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for t, base, custom in ((0.8, 1, 4 << 16 | 3 << 24), (0.9, 1, 4 << 16 | 3 << 24), (1.0, armed, 6 << 16)):
        recording.handle(decoded(mavlink2.MAVLink_heartbeat_message(1, mavlink2.MAV_AUTOPILOT_PX4, base, custom, 3, 3), 1), t)
    recording.handle(decoded(mavlink2.MAVLink_system_time_message(1, 2), 1), 1.0)  # ignored
    summary = recording.close()
    assert summary.samples == 0 and summary.J is None  # no positions: no cost
    data = read_recording(path)
    actual = data["/turn_rate/vehicle_1/actual"]
    np.testing.assert_allclose(actual.scalars(), [0.2 + i for i in range(5)], atol=1e-6)  # u = -yawspeed
    np.testing.assert_allclose(actual.times_s, [0.1 * i for i in range(5)], atol=1e-9)
    np.testing.assert_allclose(data["/turn_rate/vehicle_1/setpoint"].scalars(), [-0.1 * i for i in range(5)], atol=1e-6)
    assert "/turn_rate/vehicle_2/setpoint" not in data  # yaw rate ignored by its type_mask
    np.testing.assert_allclose(data["/turn_rate/vehicle_1/commanded"].scalars(), [0.5 + i for i in range(5)], atol=1e-6)
    np.testing.assert_allclose(data["/comms/msg_delay/vehicle_2"].scalars(), 0.25)
    np.testing.assert_allclose(data["/comms/nbr_age/vehicle_2/peer_1"].scalars(), [0.7 + i for i in range(5)], atol=1e-6)
    np.testing.assert_allclose(data["/named_values/vehicle_2/battery"].scalars(), 12.5)
    assert data["/comms/odometry_age/vehicle_2"].scalars() == pytest.approx([0.25], abs=1e-6)
    assert data["/map/vehicles/2/broadcast"].last("Points2D:positions")[0] == pytest.approx([4.0, -1.0], abs=1e-5)
    texts = data["/log/vehicle_1"].columns["TextLog:text"]
    levels = data["/log/vehicle_1"].columns["TextLog:level"]
    assert ["[1.1] Setpoints lost for 3 s: loitering"] in texts
    assert levels[texts.index(["[1.1] Setpoints lost for 3 s: loitering"])] == ["WARN"]
    assert ["[1.1] first heartbeat: disarmed, AUTO_LOITER"] in texts
    assert ["[1.1] heartbeat: armed, OFFBOARD"] in texts and len(texts) == 3  # unchanged heartbeats are not logged
    assert data["/log/recording"].last("TextLog:text")[0].startswith("no cost")
    assert data["/turn_rate/vehicle_1/actual"].static["SeriesLines:names"] == ["actual"]


def test_agent_values_are_placed_at_the_instant_they_describe_once_its_clock_is_known(tmp_path):
    """An agent (compid 191) stamps NAMED_VALUE_FLOAT with mission milliseconds and sends SYSTEM_TIME
    (vehicle_agent/agent.py, ``_report``): each value goes at its stamp, not at its (late) arrival;
    before the agent's clock is known, at its arrival."""
    mission = make_mission(count=2, duration_s=10.0)
    path = tmp_path / "mission.rrd"
    recording = MissionRecording(mission, path, epoch_unix_s=EPOCH_S)
    late_s = 0.030  # a busy logger reads each value 30 ms after it was sent
    recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(100, b"cmd_rate", 0.1), 1, 191), 0.1 + late_s)
    recording.handle(decoded(mavlink2.MAVLink_system_time_message(int((EPOCH_S + 0.5) * 1e6), 500), 1, 191),
                     0.5 + late_s)
    for stamp_ms in (1000, 1100, 1200):
        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(stamp_ms, b"cmd_rate", 0.2), 1, 191),
                         stamp_ms / 1e3 + late_s)
    recording.close()
    commanded = read_recording(path)["/turn_rate/vehicle_1/commanded"]
    np.testing.assert_allclose(commanded.times_s, [0.1 + late_s, 1.0, 1.1, 1.2], atol=1e-9)


def test_target_falls_back_to_follow_target_and_odd_input_is_harmless(tmp_path):
    mission = make_mission(count=1, duration_s=10.0)
    path = tmp_path / "mission.rrd"
    recording = MissionRecording(mission, path)
    feed = Feed(mission)
    home = mission.home
    lat, lon = frames.local_to_global(complex(6.0, 8.0), home.lat_deg, home.lon_deg)
    follow = decoded(mavlink2.MAVLink_follow_target_message(
        0, 0b011, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0.0, [0.3, 0.0, 0.0], [0.0] * 3,
        [1.0, 0.0, 0.0, 0.0], [0.0] * 3, [0.0] * 3, 0), 200)
    recording.handle(follow, 0.0)
    recording.handle(feed.gpi(1, 0j, 0.0), 0.0)
    unknown = bytes([0xFD, 3, 0, 0, 0, 1, 1]) + (54321).to_bytes(3, "little") + b"\x01\x02\x03\xaa\xbb"
    for message in mavlink2.MAVLink(None).parse_buffer(unknown):
        recording.handle(message, 0.05)
    recording.handle(feed.gpi(9, 5j, 0.06), 0.06)  # a system outside the team: not a vehicle
    recording.handle(decoded(mavlink2.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0), 1), 0.07)  # no fix
    recording.handle(decoded(mavlink2.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0.1), 1), math.nan)  # no time
    summary = recording.close()
    assert summary.samples == 1  # t = 0 only: the last message is at 0.07 s
    assert summary.J_centroid == pytest.approx(10.0, abs=0.02)  # |(6, 8)|, from FOLLOW_TARGET
    assert summary.J_vehicles == pytest.approx(7.0, abs=0.02)  # 10 - rho_t0
    data = read_recording(path)
    assert data["/map/target/sensed"].last("Points2D:positions")[0] == pytest.approx([6.0, 8.0], abs=0.02)
    assert "/map/vehicles/9/position" not in data and "/turn_rate/vehicle_1/actual" not in data
    assert data["/map/vehicles/1/position"].last("Points2D:positions")[0] == pytest.approx([0.0, 0.0], abs=0.02)


def test_the_file_carries_a_blueprint_and_only_the_mission_timeline(flown):
    from rerun.chunk import RrdReader

    *_, path = flown
    reader = RrdReader(str(path))
    assert len(reader.recordings()) == 1 and reader.recordings()[0].application_id == "swarmtrack"
    assert len(reader.blueprints()) == 1  # the default layout: map, distances, cost, turn rates, comms
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        timelines = {name for chunk in reader.stream() for name in chunk.timeline_names}
    assert timelines == {"mission_time"}
    blueprint_entities = {chunk.entity_path for chunk in reader.stream(store=reader.blueprints()[0])}
    assert any(e.startswith("/view/") for e in blueprint_entities)


def _fly_with_target_gap(recording: MissionRecording, feed: Feed, gap_s: tuple[float, float] | None) -> None:
    """Three vehicles and the target at 10 Hz of source time, t = -0.3 .. 2.6 s, all from the
    start; the target says nothing in ``gap_s`` (open interval), as if its datagrams were lost."""
    for i in range(30):
        t = round(-0.3 + 0.1 * i, 9)
        for k, position in ((1, complex(t, 0.0)), (2, complex(3.0, 2.0 * t)), (3, complex(-2.0, 1.0))):
            recording.handle(feed.gpi(k, position, t + 0.01 * k), t + 0.01 * k)
        if gap_s is None or not gap_s[0] < t < gap_s[1]:
            recording.handle(feed.gpi(200, complex(5.0 + 0.3 * t, 5.0), t + 0.05, (0.0, 0.3)), t + 0.05)


def test_a_recording_that_holds_the_whole_mission_gives_the_missions_j(tmp_path):
    mission = make_mission(duration_s=2.0)
    recording = MissionRecording(mission, tmp_path / "mission.rrd", epoch_unix_s=EPOCH_S)
    _fly_with_target_gap(recording, Feed(mission), None)
    summary = recording.close()
    assert summary.expected_samples == 21 and summary.samples == 21  # t = 0, 0.1, ... 2.0 s at 10 Hz
    assert summary.complete and summary.gaps() == []
    assert all(count == 0 for count in summary.unsupported_samples.values())
    assert max(summary.largest_gap_s.values()) == pytest.approx(0.1, abs=1e-6)  # the reports' own period


def test_truth_missing_for_over_a_second_marks_j_as_not_the_missions_and_says_whose(tmp_path):
    """The target silent for 1.4 s (its reports, stamped at reception, at 0.75 s and 2.15 s, none
    between): the 13 samples at 0.8 .. 2.0 s are interpolated across a 1.4 s gap, over
    MAX_SUPPORT_GAP_S (1 s): J is computed, but it is not the mission's J (issue 13: a J from a
    recording with gaps)."""
    from gcs.cost_sampler import MAX_SUPPORT_GAP_S

    mission = make_mission(duration_s=2.0)
    recording = MissionRecording(mission, tmp_path / "mission.rrd", epoch_unix_s=EPOCH_S)
    _fly_with_target_gap(recording, Feed(mission), (0.75, 2.05))
    summary = recording.close()
    assert MAX_SUPPORT_GAP_S == 1.0 and summary.samples == 21
    assert summary.unsupported_samples == {"vehicle_1": 0, "vehicle_2": 0, "vehicle_3": 0, "target": 13}
    assert summary.largest_gap_s["target"] == pytest.approx(1.4, abs=1e-6)
    assert not summary.complete
    (line,) = summary.gaps()
    assert line.startswith("target: truth missing at 13 of 21 cost samples") and "1.4 s" in line
    data = summary.to_dict()
    assert data["complete"] is False and data["gaps"] == [line]
    # the recording says so beside its final cost, as a warning
    (text,) = read_recording(tmp_path / "mission.rrd")["/log/recording"].last("TextLog:text")
    assert "not the mission's J" in text and "target" in text


def test_a_recording_cut_short_covers_part_of_the_mission_only(tmp_path):
    mission = make_mission(duration_s=5.0)
    recording = MissionRecording(mission, tmp_path / "mission.rrd", epoch_unix_s=EPOCH_S)
    _fly_with_target_gap(recording, Feed(mission), None)  # truth up to 2.65 s of a 5 s mission
    summary = recording.close()
    assert summary.expected_samples == 51 and summary.samples < 51 and not summary.complete
    assert summary.gaps()[0].startswith(f"J covers {summary.samples} of the 51 cost samples of the mission")


def test_neighbour_ages_in_one_array_frame_record_as_the_named_values_do(tmp_path):
    """An agent's neighbour ages as one DEBUG_FLOAT_ARRAY ``nbr_age`` frame (data[i]: peer i + 1,
    NaN for itself) give the same series as one NAMED_VALUE_FLOAT ``nbr_age_<j>`` per peer; the
    entries past the team and the sender's own are ignored."""
    mission = make_mission(count=4, duration_s=10.0)
    paths = {"array": tmp_path / "array.rrd", "named": tmp_path / "named.rrd"}
    ages = [[0.1 + i, math.nan, 0.3 + i, 0.4 + i] for i in range(5)]  # agent 2's view of peers 1..4
    for form, path in paths.items():
        recording = MissionRecording(mission, path, epoch_unix_s=EPOCH_S)
        for i, row in enumerate(ages):
            t, stamp_ms = 0.1 * i + 0.05, 100 * i
            if form == "array":
                data = row + [7.0] + [0.0] * 53  # index 4 is peer 5: not in the team
                recording.handle(decoded(mavlink2.MAVLink_debug_float_array_message(
                    stamp_ms * 1000, b"nbr_age", 0, data), 2, 191), t)
            else:
                for peer, age in enumerate(row, start=1):
                    if math.isfinite(age):
                        recording.handle(decoded(mavlink2.MAVLink_named_value_float_message(
                            stamp_ms, f"nbr_age_{peer}".encode(), age), 2, 191), t)
        recording.close()
    array, named = read_recording(paths["array"]), read_recording(paths["named"])
    age_paths = sorted(p for p in named if p.startswith("/comms/nbr_age/"))
    assert age_paths == ["/comms/nbr_age/vehicle_2/peer_1", "/comms/nbr_age/vehicle_2/peer_3",
                         "/comms/nbr_age/vehicle_2/peer_4"]
    assert sorted(p for p in array if p.startswith("/comms/nbr_age/")) == age_paths
    for path in age_paths:
        np.testing.assert_array_equal(array[path].scalars(), named[path].scalars())
        np.testing.assert_array_equal(array[path].times_s, named[path].times_s)
    np.testing.assert_allclose(array["/comms/nbr_age/vehicle_2/peer_4"].scalars(), [0.4 + i for i in range(5)],
                               atol=1e-6)


def test_many_series_are_flushed_less_often_but_none_is_lost(tmp_path):
    """N (N - 1) neighbour-age series: the chunks sent per mission second stay within the budget
    (SERIES_FLUSHES_PER_S), and every row still reaches the file."""
    from gcs import recording as recording_module

    count, seconds = 12, 6
    mission = make_mission(count=count, duration_s=10.0)
    path = tmp_path / "mission.rrd"
    recording = MissionRecording(mission, path, epoch_unix_s=EPOCH_S)
    sent = []
    real_flush = recording._flush_series
    recording._flush_series = lambda: (sent.append(sum(bool(rows) for rows in recording._series.values())),
                                       real_flush())[-1]
    for step in range(seconds * 10):
        t = 0.1 * step
        for sysid in range(1, count + 1):
            data = [0.05 * step if peer != sysid else math.nan for peer in range(1, count + 1)]
            recording.handle(decoded(mavlink2.MAVLink_debug_float_array_message(
                int(t * 1e6), b"nbr_age", 0, data + [0.0] * (58 - count)), sysid, 191), t)
    during_flight = sum(sent)
    recording.close()
    series = count * (count - 1)
    assert during_flight <= recording_module.SERIES_FLUSHES_PER_S * seconds + series  # + the first flush
    data = read_recording(path)
    rows = [len(data[f"/comms/nbr_age/vehicle_{s}/peer_{p}"].scalars())
            for s in range(1, count + 1) for p in range(1, count + 1) if p != s]
    assert rows == [seconds * 10] * series


def test_map_rows_go_out_as_a_few_column_chunks_each_row_at_its_time(tmp_path):
    """A map entity's rows (throttled to MAP_RATE_HZ) are buffered and sent as one chunk every
    MAP_FLUSH_S of mission time to a file: about duration / MAP_FLUSH_S chunks instead of a
    chunk per row, and every row reaches the file with its own time and position."""
    from rerun.chunk import RrdReader

    from gcs import recording as recording_module

    duration_s = 20.0
    mission = make_mission(duration_s=duration_s)
    feed = Feed(mission)
    path = tmp_path / "mission.rrd"
    with MissionRecording(mission, path, epoch_unix_s=EPOCH_S) as recording:
        for i in range(int(duration_s * 10) + 1):
            t = 0.1 * i
            for sysid in (1, 2, 3, 200):
                recording.handle(feed.gpi(sysid, complex(sysid + 0.5 * t, 0.0), t, (0.0, 0.5)), t)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        chunks = [chunk for chunk in RrdReader(str(path)).stream()
                  if chunk.entity_path == "/map/vehicles/1/position" and not chunk.is_static]
    rows = read_recording(path)["/map/vehicles/1/position"]
    every_s = 1.0 / recording_module.MAP_RATE_HZ
    assert len(rows.times_s) == int(duration_s / every_s) + 1  # t = 0, 0.2, ... 20 s
    np.testing.assert_allclose(rows.times_s, np.arange(len(rows.times_s)) * every_s, atol=1e-9)
    x_m = np.array([row[0][0] for row in rows.columns["Points2D:positions"]])
    np.testing.assert_allclose(x_m, 1.0 + 0.5 * rows.times_s, atol=0.02)  # (lat/lon quantisation)
    assert len(chunks) <= math.ceil(duration_s / recording_module.MAP_FLUSH_S) + 2


def test_many_series_are_still_flushed_at_least_every_series_max_flush_s(tmp_path, monkeypatch):
    """However many series, a flush at least every SERIES_MAX_FLUSH_S of mission time (what is
    held back stays bounded): 132 series at 25 chunks a second would wait 5.3 s; with the bound
    at 2 s they are flushed every 2 s (after the first two flushes, at t = 0 and, the series
    being few then, 1 s later)."""
    from gcs import recording as recording_module

    monkeypatch.setattr(recording_module, "SERIES_MAX_FLUSH_S", 2.0)
    count = 12
    recording = MissionRecording(make_mission(count=count, duration_s=10.0), tmp_path / "m.rrd", epoch_unix_s=EPOCH_S)
    flushed_at = []
    real_flush = recording._flush_series
    recording._flush_series = lambda: (flushed_at.append(recording.last_time_s), real_flush())[-1]
    for step in range(60):
        t = 0.1 * step
        for sysid in range(1, count + 1):
            data = [0.05 * step if peer != sysid else math.nan for peer in range(1, count + 1)]
            recording.handle(decoded(mavlink2.MAVLink_debug_float_array_message(
                int(t * 1e6), b"nbr_age", 0, data + [0.0] * (58 - count)), sysid, 191), t)
    recording.close()
    assert flushed_at[:4] == pytest.approx([0.0, 1.0, 3.0, 5.0], abs=0.11)
