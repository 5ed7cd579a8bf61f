"""``swarmtrack sitl target``: the mission's ground target and its onboard sensor feed.

On the wire (MAVLink 2, sysid ``--sysid``, default 200, compid 1):

* ``FOLLOW_TARGET`` to every ``--out`` link at the mission's ``target.sensor_period_s``
  (mission time t = 0, P, 2P, ...; a period of 0 means every 20 ms; a process started late, or
  stalled, skips the samples it missed rather than replaying them): the true position
  (lat/lon from the mission home, flat earth), NED velocity, ``est_capabilities`` = position |
  velocity, and ``timestamp`` = the sample's mission time in milliseconds; none in the
  mission's ``target.sensor_outages`` (the sensor is quiet: ``samples_withheld_by_outages``);
* ``HEARTBEAT`` (MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_INVALID) at 1 Hz and
  ``GLOBAL_POSITION_INT`` at 5 Hz, so that a ground station shows the target on its map;
  from mission time 0, ``SYSTEM_TIME`` at 1 Hz (its boot time is mission time, so a logger can
  stamp GLOBAL_POSITION_INT with the instant it describes).

Nothing is sent for mission time before 0 except the heartbeat and position (the target waits
at its start).  Whatever arrives on its links is read (a bounded batch per loop, so a flood
never delays a sample), counted (``ignored``: the target uses no input) and dropped.  On exit it
logs one line of counters, ``input`` (what its links received and dropped) included, also
written to ``--stats-file`` (rewritten about once a second too).
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import common as mavlink2

from sitl.target import TargetTrajectory
from vehicle_agent import frames
from vehicle_agent.clock import MissionClock, wait_for_input_or
from vehicle_agent.links import MavlinkEncoder, ignored, input_summary, open_link
from vehicle_agent.mission import Mission
from vehicle_agent.process import ProcessLoop, StopFlag
from vehicle_agent.conventions import TARGET_SYSID

CONTINUOUS_SENSOR_PERIOD_S = 0.02
HEARTBEAT_PERIOD_S = 1.0
POSITION_PERIOD_S = 0.2
log = logging.getLogger("swarmtrack.sitl.target")


def follow_target_message(trajectory: TargetTrajectory, mission: Mission, time_s: float):
    """FOLLOW_TARGET for the target's true state at mission time ``time_s`` (>= 0)."""
    state = trajectory.state(max(time_s, 0.0))
    lat, lon = frames.local_to_global(state.position_m, mission.home.lat_deg, mission.home.lon_deg)
    north, east = frames.mission_to_ned(state.velocity_m_s)
    nan3 = [0.0, 0.0, 0.0]
    return mavlink2.MAVLink_follow_target_message(
        int(round(max(time_s, 0.0) * 1000.0)), 0b011, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), 0.0,
        [float(north), float(east), 0.0], nan3, [1.0, 0.0, 0.0, 0.0], nan3, nan3, 0)


def _global_position(trajectory: TargetTrajectory, mission: Mission, time_s: float):
    state = trajectory.state(max(time_s, 0.0))
    lat, lon = frames.local_to_global(state.position_m, mission.home.lat_deg, mission.home.lon_deg)
    north, east = frames.mission_to_ned(state.velocity_m_s if time_s >= 0 else 0j)
    hdg = int(round(math.degrees(float(frames.heading_to_yaw(state.heading_rad))) * 100)) % 36000
    return mavlink2.MAVLink_global_position_int_message(
        int(round(max(time_s, 0.0) * 1000)) & 0xFFFFFFFF, int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
        0, 0, int(round(float(north) * 100)), int(round(float(east) * 100)), 0, hdg)


UNUSED = ignored("target_uses_no_input")


def run_target(mission: Mission, outs: list[str], clock: MissionClock, sysid: int = TARGET_SYSID,
               duration_s: float | None = None, stop: StopFlag | None = None, stats_file: str | None = None) -> dict:
    """Send the target's sensor feed and position to ``outs`` until ``stop.stopped`` (or mission
    time passes ``duration_s``); the final counters."""
    trajectory = TargetTrajectory(mission.target)
    links = [open_link(text) for text in outs]
    encoder = MavlinkEncoder(sysid, 1)
    period = mission.target.sensor_period_s or CONTINUOUS_SENSOR_PERIOD_S
    samples_sent = skipped = withheld = next_index = 0

    def counters() -> dict:
        return {"sysid": sysid, "samples_sent": samples_sent, "samples_skipped": skipped,
                "samples_withheld_by_outages": withheld,
                "input": input_summary(link.stats for link in links),
                "links": {str(link.endpoint): link.stats.totals() for link in links}}

    def close() -> None:
        for link in links:
            link.close()

    next_heartbeat = next_position = -math.inf
    prepared: tuple[int, object] | None = None  # (sample index, its FOLLOW_TARGET, built ahead)
    fds = [link.fileno() for link in links]

    def broadcast(message) -> None:
        data = encoder.pack(message)
        for link in links:
            link.send_bytes(data)

    with ProcessLoop("sitl target", counters, clock=clock, stats_file=stats_file, stop=stop, duration_s=duration_s,
                     close=close, log=log) as loop:
        log.info("sitl target %d: sensor every %g s to %s", sysid, period,
                 ", ".join(str(link.endpoint) for link in links))
        while loop.running():
            now = clock.now_s()
            for link in links:
                for _ in link.receive():
                    link.stats.count(UNUSED)
            if now >= next_heartbeat:
                broadcast(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GROUND_ROVER,
                                                             mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3))
                if now >= 0.0:  # boot time is mission time (from 0): SYSTEM_TIME maps one to UNIX time
                    broadcast(mavlink2.MAVLink_system_time_message(int(clock.unix_time_s(now) * 1e6),
                                                                   int(now * 1000.0) & 0xFFFFFFFF))
                next_heartbeat = now + HEARTBEAT_PERIOD_S
            if now >= next_position:
                broadcast(_global_position(trajectory, mission, now))
                next_position = now + POSITION_PERIOD_S
            if now >= 0.0:
                latest = int(math.floor(now / period + 1e-9))
                if latest >= next_index:
                    # A sensor reports what is true now: a late loop skips samples, never replays them.
                    skipped += latest - next_index
                    if not mission.target.sensing(latest * period):  # (target.sensor_outages)
                        withheld += 1
                    else:
                        if prepared is None or prepared[0] != latest:
                            prepared = (latest, follow_target_message(trajectory, mission, latest * period))
                        broadcast(prepared[1])
                        samples_sent += 1
                    next_index = latest + 1
            loop.write_stats_if_due()
            next_sample = next_index * period if now >= 0.0 else 0.0
            if prepared is None or prepared[0] != next_index:  # built ahead, so it leaves on time
                prepared = (next_index, follow_target_message(trajectory, mission, next_sample))
            next_event = min(next_heartbeat, next_position, next_sample)
            wait_for_input_or(clock, next_event, fds, on_time=next_event == next_sample)
    return loop.final
