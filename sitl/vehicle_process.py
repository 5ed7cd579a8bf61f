"""``swarmtrack sitl vehicle``: one simulated aircraft per process, on real UDP sockets
(``swarmtrack sitl fleet``: many, each still on its own links and sysid, in one process).

The process runs :class:`sitl.kinematic_autopilot.KinematicAutopilot` against the mission clock: every
loop it reads a bounded batch of the datagrams waiting on each link (``vehicle_agent.links``: a
flood on one link never holds up the physics, the telemetry or the other links), integrates the
physics up to each message's arrival (the kernel's receive stamp of its datagram, so a setpoint
steers from the instant it came however late the loop woke) and handles it there, then
integrates up to the clock's mission time, answers, and sends the telemetry each link is due
(the frames due on a link together in one datagram).  It sleeps in ``select`` until the next
packet or the next due message (not for physics steps: nothing needs them in between).  SIGINT or SIGTERM stops
it cleanly; on exit it logs one line of counters to stderr (and to ``--stats-file``, also
rewritten about once a second): the autopilot's (setpoints, commands, refusals), ``input`` (what
its links received and dropped, by category: bad frames by reason, then each message used,
ignored or rejected by reason), per-link counters, and its state (armed, mode, position).

Port layout (as PX4 SITL's multi-instance one): vehicle with sysid k sends, by default, to
``udpout:127.0.0.1:{14540 + k - 1}`` (its agent or an offboard API such as MAVSDK) and to
``udpout:127.0.0.1:14550`` (a ground station), and accepts commands from whoever answers.
"""

from __future__ import annotations

import json
import logging
import math
import select
from dataclasses import dataclass

from sitl.kinematic_autopilot import KinematicAutopilot, LinkSession, VehicleConfig
from vehicle_agent.clock import MissionClock
from vehicle_agent.links import MavlinkEncoder, UdpLink, input_summary, open_link, send_frames
from vehicle_agent.process import ProcessLoop, StatsFile, StopFlag
from vehicle_agent.conventions import GCS_PORT, OFFBOARD_BASE_PORT

#: A mission's SITL vehicle k flies at ``SITL_BASE_ALTITUDE_M + SITL_ALTITUDE_STEP_M k`` above
#: home: apart, so that a team never collides (``mission run`` and ``sitl fleet``).
SITL_BASE_ALTITUDE_M = 40.0
SITL_ALTITUDE_STEP_M = 5.0
log = logging.getLogger("swarmtrack.sitl.vehicle")


def default_outs(sysid: int) -> list[str]:
    """The PX4-style default links of vehicle ``sysid``."""
    return [f"udpout:127.0.0.1:{OFFBOARD_BASE_PORT + sysid - 1}", f"udpout:127.0.0.1:{GCS_PORT}"]


@dataclass
class VehicleChannel:
    """One of the vehicle's links (an ``--out``), with its MAVLink session and its encoder
    (the vehicle's sysid, compid 1)."""

    link: UdpLink
    session: LinkSession
    encoder: MavlinkEncoder

    def receive(self, clock: MissionClock) -> list[tuple[float, VehicleChannel, object]]:
        """The messages waiting on the link, each as ``(arrival in mission time, self, message)``:
        its datagram's kernel receive stamp on a UDP link (``UdpLink.enable_kernel_stamps``),
        else the time it was read."""
        if not isinstance(self.link, UdpLink):
            messages = self.link.receive()
            return [(clock.now_s(), self, message) for message in messages]
        arrivals: list[float] = []
        messages = self.link.receive(arrivals=arrivals)
        return [((unix_s - clock.epoch_unix_s) * clock.speedup, self, message) for unix_s, message in zip(arrivals, messages)]

    def send(self, messages: list) -> None:
        """Send ``messages`` together: in one datagram where they fit (``send_frames``)."""
        send_frames(self.link, (self.encoder.pack(message) for message in messages))


def vehicle_counters(autopilot: KinematicAutopilot, channels: list[VehicleChannel], now_s: float) -> dict:
    """What the vehicle reports (its exit line and ``--stats-file``)."""
    return {
        "sysid": autopilot.sysid,
        "mission_time_s": round(now_s, 3),
        "armed": autopilot.armed,
        "mode": autopilot.mode_name,
        "position_m": [autopilot.position_m.real, autopilot.position_m.imag],
        "heading_rad": autopilot.heading_rad,
        "params": {name: param.value for name, param in autopilot.params.items()},
        "autopilot": dict(autopilot.counters),
        "input": input_summary(c.link.stats for c in channels),
        "links": {str(c.link.endpoint): c.link.stats.totals() for c in channels},
    }


class SitlVehicle:
    """One simulated aircraft with its links: the loop body of ``swarmtrack sitl vehicle``, and
    of each member of ``swarmtrack sitl fleet`` (:func:`run_fleet`)."""

    def __init__(self, config: VehicleConfig, outs: list[str], clock: MissionClock,
                 stats_file: str | None = None) -> None:
        self.config = config
        self.clock = clock
        links = [open_link(text) for text in outs]
        for link in links:
            if isinstance(link, UdpLink):
                link.enable_kernel_stamps()
        self.channels = [VehicleChannel(link, LinkSession(), MavlinkEncoder(config.sysid, 1)) for link in links]
        self.autopilot = KinematicAutopilot(config, boot_time_s=clock.now_s(), epoch_unix_s=clock.epoch_unix_s)
        self.stats_out = StatsFile(stats_file, log=log)
        try:
            self.stats_out.first_write(self.counters(clock.now_s()))
        except ValueError:
            self.close()
            raise
        log.info("sitl vehicle %d: %s, speed %.2f m/s, tau %.2f s, start (%.1f, %.1f) m heading %.2f rad, speedup %g",
                 config.sysid, ", ".join(str(link.endpoint) for link in links), config.speed_m_s, config.tau_s,
                 config.start_position_m.real, config.start_position_m.imag, config.start_heading_rad, clock.speedup)

    def fds(self) -> list[int]:
        return [channel.link.fileno() for channel in self.channels]

    def counters(self, now_s: float) -> dict:
        return vehicle_counters(self.autopilot, self.channels, now_s)

    def step(self, now_s: float, readable: set[int] | None = None) -> None:
        """Handle what its links received (each message at its arrival; only the links in
        ``readable`` are read, all if None), fly to ``now_s``, send the telemetry each link is
        due, and rewrite its stats file when due."""
        autopilot = self.autopilot
        received = sorted((arrival for channel in self.channels
                           if readable is None or channel.link.fileno() in readable
                           for arrival in channel.receive(self.clock)), key=lambda a: a[0])
        for arrival_s, channel, message in received:
            # Each message at its arrival (never before the physics' present, nor after now):
            # a setpoint steers from the instant it came, however late this loop woke.
            at_s = min(max(arrival_s, autopilot.time_s), now_s)
            autopilot.advance_to(at_s)
            replies, verdict = autopilot.handle_counted(message, channel.session, at_s)
            channel.link.stats.count(verdict)
            channel.send(replies)
        autopilot.advance_to(now_s)
        texts = autopilot.take_statustexts()
        for channel in self.channels:
            channel.send(texts + autopilot.telemetry(channel.session, now_s))
        for text in texts:
            log.info("sitl vehicle %d: %s", self.config.sysid, text.text)
        if self.stats_out.due():
            self.stats_out.write(self.counters(now_s))

    def next_event_s(self) -> float:
        """Mission time of its next due telemetry (inf: none)."""
        return min(channel.session.next_event_s() for channel in self.channels)

    def close(self) -> None:
        for channel in self.channels:
            channel.link.close()

    def finish(self) -> dict:
        """Close its links, write its final stats and log its exit line; returns the counters."""
        self.close()
        counters = self.counters(self.clock.now_s())
        self.stats_out.final_write(counters)
        log.info("sitl vehicle %d stopped: %s", self.config.sysid, json.dumps(counters))
        return counters


def run_vehicle(config: VehicleConfig, outs: list[str], clock: MissionClock, duration_s: float | None = None,
                stop: StopFlag | None = None, stats_file: str | None = None) -> dict:
    """Fly until ``stop`` is set (or mission time passes ``duration_s``); returns the counters."""
    return run_fleet([(config, outs, stats_file)], clock, duration_s=duration_s, stop=stop)[0]


def run_fleet(members: list[tuple[VehicleConfig, list[str], str | None]], clock: MissionClock,
              duration_s: float | None = None, stop: StopFlag | None = None) -> list[dict]:
    """Fly every ``(config, outs, stats file)`` in this one process until ``stop`` is set (or
    mission time passes ``duration_s``); returns each vehicle's counters.

    Each vehicle keeps its own links, sysid, session and stats file, so to every MAVLink client
    it is the same aircraft as in a process of its own; what they share is the wake-up: one
    ``select`` over every link, after which only the vehicles with input or due telemetry run.
    """
    vehicles: list[SitlVehicle] = []
    try:
        for config, outs, stats_file in members:
            vehicles.append(SitlVehicle(config, outs, clock, stats_file))
    except BaseException:
        for vehicle in vehicles:
            vehicle.close()
        raise
    by_fd = {fd: vehicle for vehicle in vehicles for fd in vehicle.fds()}
    fds = list(by_fd)
    due_s = [-math.inf] * len(vehicles)  # each vehicle's next due telemetry, mission s
    readable: set[int] | None = None  # the first pass reads every link
    finished: list[dict] = []

    def finish() -> None:  # each vehicle writes its own stats file and exit line
        finished.extend(vehicle.finish() for vehicle in vehicles)

    with ProcessLoop("sitl fleet", lambda: {"vehicles": len(vehicles)}, clock=clock, stop=stop,
                     duration_s=duration_s, close=finish, log=log, exit_line=False) as loop:
        while loop.running():
            now = clock.now_s()
            woken = None if readable is None else {id(by_fd[fd]) for fd in readable}
            for i, vehicle in enumerate(vehicles):
                if woken is None or id(vehicle) in woken or due_s[i] <= now:
                    vehicle.step(now, readable)
                    due_s[i] = vehicle.next_event_s()
            # Only messages wake it: the physics is integrated exactly up to each wake-up
            # (``advance_to``), so stepping it on its own would only cost CPU.
            wait_s = min(max(clock.wall_delay_s(min(due_s) - clock.now_s()), 0.0), 0.05)
            if not math.isfinite(wait_s):
                wait_s = 0.05
            readable = set(select.select(fds, [], [], wait_s)[0])
    return finished
