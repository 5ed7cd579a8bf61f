"""``swarmtrack agent``: the program on each vehicle's companion computer.

Links (pymavlink connection strings, ``vehicle_agent.links``):

* ``--autopilot``: its autopilot (our SITL, or ArduPilot/PX4 over UDP or serial);
* ``--swarm``: the radio network (in SITL, the relay), carrying every agent's state (ODOMETRY or
  SWARM_STATE, ``comms.state_message``);
* ``--target``: the onboard target sensor feed (FOLLOW_TARGET);
* ``--log`` (optional): the mission logger, which gets NAMED_VALUE_FLOAT ``cmd_rate`` and
  ``msg_delay`` (stamped in mission ms), every neighbour's age in one DEBUG_FLOAT_ARRAY
  ``nbr_age`` (``state_codec.encode_neighbour_ages``), all in one datagram at 10 Hz, and
  SYSTEM_TIME once a second.

What it does, on the mission clock (``vehicle_agent.clock``):

1. waits for its autopilot's HEARTBEAT; sets ATTITUDE and LOCAL_POSITION_NED to the control
   rate and GLOBAL_POSITION_INT to ``GLOBAL_POSITION_RATE_HZ`` (its altitude, for the take-off),
   asks for SYSTEM_TIME (to map the autopilot's boot time onto mission time) and
   GPS_GLOBAL_ORIGIN (to place LOCAL_POSITION_NED, float metres, in the mission frame; until it
   comes, the position is GLOBAL_POSITION_INT's, quantised to ~1 cm);
2. runs its profile's start-up (``vehicle_agent.startup``: wait until the autopilot is ready,
   mode, arm, take off; each step retried until the message that proves it comes) and, in
   flight, yields to a pilot who takes the vehicle out of its guided mode ("pilot took over");
3. every control tick (``control.rate_hz``) computes the turn rate of eq. (2) from its own
   state (the latest fix, carried forward to now along its arc), its neighbour table
   (``vehicle_agent.neighbours``: hold or predict) and its target estimate, and sends the
   setpoint.  Ties: a message due at the tick's instant t itself (a peer state at k P + delay,
   a target sample at k times the sensor period, exact in SITL) reaches us a fraction of a
   millisecond after t; if it arrives within ``--input-guard-ms`` of wall time after t (1 ms by
   default, at most a quarter of the control period) the tick's command is recomputed with it
   at once (``tick_revisions``), as the in-process simulator uses every delivery due by t.
   Without this a tie goes to the next tick, an extra delay of one control period that moves J
   by several per cent on the paper's configurations; waiting for the guard before every tick
   would instead delay every command;
4. broadcasts its own state (``comms.state_message``) at t = 0, P, 2P, ... (``comms.period_s``; 0 = every
   tick), stamped with the mission time the state describes;
5. drops peers silent for ``--silence-timeout-s`` from its centroid, and logs it; a peer that
   speaks again rejoins (each drop and rejoin, with its mission time, is in ``peer_events``);
6. watches its autopilot link: no HEARTBEAT for ``--autopilot-timeout-s`` (wall seconds) and it
   says so ("autopilot link lost": its log, and STATUSTEXT to the logger), stops sending
   setpoints (``setpoints_withheld``) and broadcasts (its own state is no longer known; peers
   drop it after their silence timeout); when a HEARTBEAT comes back it says so ("autopilot link
   back") and redoes its start-up from step 1 (rates, clock, origin, arming, mode: a rebooted
   autopilot has lost them all).  ``autopilot_link_losses`` and ``autopilot_link_recoveries``
   count these.

What it cannot use it counts and drops, on the link it came on (``LinkStats``: bad frames by
reason, then each message ``used``, ``ignored`` or ``rejected`` by reason): states are checked by
``vehicle_agent.state_codec`` (``StateLimits``) before they reach the neighbour table, the target
estimate or the own fix, so no NaN, no position 100 km away, no stamp from the future and no
sysid outside the mission ever gets into a command; a command that still comes out non-finite
is not sent (the previous one is held, ``bad_commands`` counts it).  Each link reads a bounded
batch per step (``vehicle_agent.links``), so a flood on one port cannot stall the control loop.

Signing (``--signing-key FILE`` or the mission's ``comms.signing_key_file``;
``vehicle_agent.signing``): every frame the agent sends on the swarm link is MAVLink 2 signed
with the team key as link id = its sysid, and the swarm link takes only frames signed with that
key and newer than the last of their (link id, sysid, compid) stream; unsigned, wrongly signed
and replayed frames are rejected (``unsigned``, ``bad_signature``, ``replay``) before anything
reads them, and peer states must still come from the mission's sysids.  The autopilot, target
and log links stay unsigned: signing the autopilot link is the autopilot's own MAVLink signing
setup (its key, its parameters), outside this program.

The neighbour table starts with the mission's initial states and the target estimate with the
target's t = 0 state (both known from the mission file before take-off), as the in-process
simulator does.  SIGINT/SIGTERM stop it; it logs one JSON line of counters on exit (also
written to ``--stats-file``, about once a second and at exit): the counters above, ``input``
(what its links received and dropped), its neighbour table, target estimate and command, whether
the mission's ticks met the control period (``ticks_due``, ``ticks_missed``: served more than one
period late or skipped, ``tick_late_ms``: lateness percentiles in wall ms, ``tick_cost_ms``: the
CPU time of a tick, reading its inputs to sending its setpoint;
``vehicle_agent.timing.TickAccounting``), and the mission times of the first setpoint and of
reaching "flying" (``first_setpoint_s``, ``flying_since_s``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import frames
from vehicle_agent.clock import CorrectedWall, MissionClock, wait_for_input_or
from vehicle_agent.kinematics import propagate_arc_one
from vehicle_agent.laws import turn_rate_command_one
from vehicle_agent.links import USED, Link, MavlinkEncoder, Verdict, ignored, input_summary, open_link, rejected, send_frames
from vehicle_agent.mission import Mission
from vehicle_agent.neighbours import NeighbourTable, estimate_target
from vehicle_agent.process import ProcessLoop
from vehicle_agent.fence import fence_turn_rate_one
from vehicle_agent.target_loss import Step, ladder_step
from vehicle_agent.profiles import Profile, TurnRateRatio, autopilot_fence
from vehicle_agent.safe_stop import DEFAULT_STOP_ACTION, DEFAULT_STOP_TIMEOUT_WALL_S, SafeStop
from vehicle_agent.signing import SigningKey
from vehicle_agent.startup import Phase, Startup
from vehicle_agent.conventions import AGENT_REPORT_COMPID
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, PeerState, Rejected, StateLimits, TargetSample, \
    encode_neighbour_ages, \
    STATE_TYPES, SWARM_HEARTBEAT_PERIOD_S, check_position, check_stamp, check_turn_rate, encode_state, read_follow_target, read_odometry, \
    swarm_heartbeat
from vehicle_agent.timing import TickAccounting

log = logging.getLogger("swarmtrack.agent")
COMMAND_RETRY_S = 1.0
REPORT_PERIOD_S = 0.1  # NAMED_VALUE_FLOAT to the logger at 10 Hz of mission time
#: (``GLOBAL_POSITION_RATE_HZ``, from ``vehicle_agent.startup``: GLOBAL_POSITION_INT is only the
#: altitude once the EKF origin is known (the position is the origin plus LOCAL_POSITION_NED), so it
#: need not come at the control rate: a third less telemetry to pack and decode per tick, and a
#: 57600 baud radio is not filled by telemetry alone (ATTITUDE + LOCAL_POSITION_NED +
#: GLOBAL_POSITION_INT at 50 Hz are 6000 B/s of its 5760).)
#: The latest peer drops and rejoins kept in ``peer_events``.
PEER_EVENTS_KEPT = 100
#: SYSTEM_TIME tells the time at the autopilot now: it may be this much behind ours (wall s: the
#: link's latency), or ``StateLimits.max_future_s`` ahead; else it is refused.
CLOCK_LAG_TOLERANCE_WALL_S = 1.0
#: The autopilot link's handlers: message type -> the Agent method that takes it (returns None
#: when it used the message, else the Verdict; raises Rejected for an absurd value).
AUTOPILOT_HANDLERS = {
    "HEARTBEAT": "_on_heartbeat",
    "SYSTEM_TIME": "_on_system_time",
    "GPS_GLOBAL_ORIGIN": "_on_gps_global_origin",
    "ATTITUDE": "_on_attitude",
    "LOCAL_POSITION_NED": "_on_local_position_ned",
    "GLOBAL_POSITION_INT": "_on_global_position_int",
}
#: Where the target-loss ladder is climbed (at control ticks from mission time 0).
LADDER_PHASES = frozenset({Phase.FLYING, Phase.TARGET_LOST_HOLD, Phase.TARGET_LOST_RTL})
#: The soft fence's event line (log, STATUSTEXT) at most this often (mission s); each take-over counts.
FENCE_ANNOUNCE_PERIOD_S = 10.0
#: Telemetry stamped by the autopilot's boot clock: ignored (``no_clock_yet``) until SYSTEM_TIME placed it.
NEEDS_AUTOPILOT_CLOCK = frozenset({"ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"})


@dataclass
class AgentConfig:
    sysid: int
    mission: Mission
    profile: Profile
    autopilot: str
    swarm: str
    target: str
    log_link: str | None = None
    silence_timeout_s: float = 5.0
    autopilot_timeout_wall_s: float = 3.0  # no HEARTBEAT this long (wall time): the link is lost
    altitude_m: float = 50.0
    input_guard_wall_s: float = 1e-3  # a fresh input this long (wall time) after a tick revises it
    signing_key: SigningKey | None = None  # sign the swarm link (None: unsigned)
    #: After a pilot took over, redo the start-up once the pilot's mode has lasted this long (wall
    #: s; None: never, the pilot stays in charge until they hand the guided mode back).
    retake_after_pilot_s: float | None = None
    #: What the agent leaves its vehicle in when it stops (``vehicle_agent.safe_stop``), and how
    #: long (wall s) it waits for the autopilot's HEARTBEAT to confirm it.
    on_stop: str = DEFAULT_STOP_ACTION
    stop_timeout_wall_s: float = DEFAULT_STOP_TIMEOUT_WALL_S
    #: Mission time from the autopilot's clock (``autopilot``: SYSTEM_TIME, GPS time on a real
    #: vehicle) or the host's (``host``: NTP assumed); None: the profile's (``Profile.mission_clock``).
    clock_source: str | None = None
    #: A deliberate error of this host's clock (s; tests of a team whose companions disagree).
    host_clock_offset_s: float = 0.0
    #: The soft fence of ``safety.fence`` (``vehicle_agent.fence``); off only to prove the
    #: autopilot's own fence in tests (``--no-soft-fence``, not in --help).
    soft_fence: bool = True


@dataclass
class OwnFix:
    """The latest own state from the autopilot, stamped with the mission time it describes."""

    position_m: complex | None = None
    heading_rad: float | None = None
    turn_rate_rad_s: float = 0.0
    stamp_s: float | None = None
    boot_to_mission_s: float | None = None  # mission time = boot ms / 1000 + this
    #: The autopilot's EKF origin (GPS_GLOBAL_ORIGIN) in the mission frame, once known: then the
    #: position comes from LOCAL_POSITION_NED (float metres) instead of GLOBAL_POSITION_INT
    #: (1e-7 degree, about 1 cm: enough noise to move J by a few per cent on a sensitive mission).
    origin_m: complex | None = None
    #: The latest LOCAL_POSITION_NED (north, east) in metres, in the autopilot's own frame.
    local_ned_m: tuple[float, float] | None = None


@dataclass
class AgentCounters:
    """What the agent counted since it started (its stats' counters, in this order).  The start-up
    (``vehicle_agent.startup.Startup``) counts ``commands_sent``, ``acks``, ``commands_refused`` and
    ``pilot_takeovers``; the agent the rest."""

    ticks: int = 0
    tick_revisions: int = 0
    setpoints: int = 0
    broadcasts: int = 0
    peer_states: int = 0
    peer_rejected: int = 0
    target_samples: int = 0
    target_rejected: int = 0
    fix_rejected: int = 0
    bad_commands: int = 0
    peers_dropped: int = 0
    peers_rejoined: int = 0
    commands_sent: int = 0
    acks: int = 0
    autopilot_link_losses: int = 0
    autopilot_link_recoveries: int = 0
    setpoints_withheld: int = 0
    own_sysid_heard: int = 0
    commands_refused: int = 0
    pilot_takeovers: int = 0
    fence_turns: int = 0  # the soft fence took over from the law (vehicle_agent.fence)

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


@dataclass
class AgentStatus:
    phase: Phase = Phase.WAITING_FOR_AUTOPILOT
    armed: bool = False
    in_mode: bool = False
    counters: AgentCounters = field(default_factory=AgentCounters)


@dataclass
class AgentLinks:
    """The agent's four links, opened by the caller (:func:`open_agent_links` for the connection
    strings of an :class:`AgentConfig`; in-process ``MemoryLink`` ends in tests): the agent itself
    opens no socket."""

    autopilot: Link
    swarm: Link
    target: Link
    log: Link | None = None


def open_agent_links(config: AgentConfig) -> AgentLinks:
    """The links of ``config``'s connection strings (the swarm link signed with its key, if any);
    a one-line ``ConnectionStringError`` if one cannot be opened (those opened before it are closed)."""
    opened: list = []
    try:
        for text, signing in ((config.autopilot, None), (config.swarm, config.signing_key), (config.target, None)):
            opened.append(open_link(text, signing=signing))
        log_link = open_link(config.log_link) if config.log_link else None
    except BaseException:
        for link in opened:
            link.close()
        raise
    return AgentLinks(*opened, log=log_link)


class Agent:
    """One vehicle's agent: state, control and protocol, driven by :meth:`step` on the links it is
    given (``links``; it closes them in :meth:`close`)."""

    def __init__(self, config: AgentConfig, clock: MissionClock, links: AgentLinks,
                 clock_sync: CorrectedWall | None = None) -> None:
        self.config = config
        self.clock = clock
        #: The wall ``clock`` runs on, corrected to the autopilot's time by its SYSTEM_TIME
        #: (``--clock autopilot``); None: the host's clock as it is (NTP assumed).
        self.clock_sync = clock_sync
        #: Each peer's smallest (arrival - stamp) seen, mission s: the network's quickest delivery
        #: plus how far that peer's clock is behind ours (the offsets the team's clocks show).
        self.peer_delay_min_s: dict[int, float] = {}
        self._other_autopilot_warned = False  # (an autopilot of another sysid heard: said once)
        self.mission = config.mission
        self.control = config.mission.control
        self.speed_m_s = config.mission.vehicles.speed_m_s
        self.autopilot = links.autopilot
        self.swarm = links.swarm
        self.target_link = links.target
        self.log_link = links.log
        # One encoder a link: each link numbers its own frames (sequence numbers).
        self.encoder = MavlinkEncoder(config.sysid, AGENT_COMPONENT_ID)  # the autopilot link
        self.log_encoder = MavlinkEncoder(config.sysid, AGENT_REPORT_COMPID)
        # (signing timestamps from the mission's wall clock, corrected like it)
        self.swarm_encoder = MavlinkEncoder(config.sysid, AGENT_COMPONENT_ID, signing=config.signing_key,
                                            link_id=config.sysid, wall_clock=clock_sync or time.time)
        self.status = AgentStatus()
        self.fix = OwnFix()
        self.table = NeighbourTable(config.sysid, config.silence_timeout_s)
        self.limits = StateLimits(sysids=self.mission.vehicle_sysids)
        self.clock_limits = StateLimits(max_age_s=CLOCK_LAG_TOLERANCE_WALL_S * clock.speedup)
        positions, headings = self.mission.initial_states()
        #: The mission file's start heading of this vehicle (mission frame, rad): what a hold
        #: before mission time 0 faces, so that the team starts as the file says.
        self.start_heading_rad = float(np.atleast_1d(headings)[config.sysid - 1])
        self.table.seed([PeerState(k + 1, complex(p), float(h), 0.0, self.speed_m_s, 0.0)
                         for k, (p, h) in enumerate(zip(positions, headings))])
        start = self.mission.target
        self.target_sample = TargetSample(complex(*start.start_m), complex(start.speed_m_s * np.exp(1j * start.heading_rad)), 0.0)
        self.command_rad_s = 0.0
        self.control_period_s = 1.0 / self.control.rate_hz if self.control.rate_hz > 0 else 0.02
        self.next_tick_s = math.ceil(clock.now_s() / self.control_period_s) * self.control_period_s
        #: Whether the ticks of the mission (t >= 0) met the control period (``vehicle_agent.timing``).
        self.tick_timing = TickAccounting(self.control_period_s, clock.speedup)
        #: Mission times of the first setpoint sent and of reaching the "flying" phase (start-up).
        self.first_setpoint_s: float | None = None
        self.flying_since_s: float | None = None
        #: Mission seconds after a tick's instant in which a fresh input revises its command.
        self._revise_until_s = -math.inf
        self._origin_requested_s = -math.inf
        self.input_guard_s = min(config.input_guard_wall_s * clock.speedup, 0.25 * self.control_period_s)
        self.broadcasts = 0
        self.active_peers: set[int] = set(self.table.active_peers(clock.now_s()))  # (a restart mid-mission: none)
        self._believed_sysids: list[int] | None = None  # (the table's sysids at the last command)
        self._wake_fds: dict[bool, list[int]] = {}  # (``wake_fds``: flying or not)
        self.turn_ratio = TurnRateRatio() if config.profile.adapt_turn_ratio else None
        self._phase_before_loss = self.status.phase
        self._last_law_setpoint_s = -math.inf
        #: Where the current hold stream began, ``((north_m, east_m) in LOCAL_NED, heading_rad)``:
        #: the vehicle hovers over it (None outside a hold, or before a local position came).
        self._hold_anchor: tuple[tuple[float, float], float] | None = None
        start_distance_m = abs(complex(np.atleast_1d(positions)[config.sysid - 1]))
        self.startup = Startup(config.profile, self.status, config.sysid, config.altitude_m, self.control_period_s,
                               send=lambda message: self._send(self.autopilot, message), say=self._announce,
                               wall_s=clock.wall_delay_s, retake_after_pilot_s=config.retake_after_pilot_s,
                               fence=autopilot_fence(config.profile, self.mission.safety, start_distance_m))
        self._last_delay_s = math.nan
        self.relative_altitude_m = 0.0
        self._next_heartbeat_s = -math.inf
        self._next_report_s = -math.inf
        self._next_log_clock_s = -math.inf
        self._autopilot_heard_s = -math.inf  # mission time of the last HEARTBEAT from our autopilot
        self.peer_events: list[dict] = []
        self._autopilot_handlers = {kind: getattr(self, name) for kind, name in AUTOPILOT_HANDLERS.items()}
        #: The stop under way or done (:meth:`begin_stop`); None while the agent flies.
        self.safe_stop: SafeStop | None = None
        self._fencing = False  # the soft fence had the vehicle at the last command
        self._fenced_last_tick = False  # and at the tick before this one
        #: Flying alone (every peer silent, :meth:`_peers_changed`): since when (mission s), and the
        #: seconds alone before that.
        self.alone_since_s: float | None = None
        self.alone_s = 0.0
        #: The target-loss ladder (``vehicle_agent.target_loss``): the step, its changes, and the
        #: mode request of its hold or RTL.
        self.ladder_step = Step.TRACK
        self.ladder_events: list[dict] = []
        self.ladder_request: SafeStop | None = None
        self._fence_announced_s = -math.inf

    # ------------------------------------------------------------ links

    def _send(self, link, message) -> None:
        encoder = self.swarm_encoder if link is self.swarm else self.log_encoder if link is self.log_link else self.encoder
        link.send_bytes(encoder.pack(message))

    def _read_autopilot(self, now_s: float) -> None:
        stats = self.autopilot.stats
        for msg in self.autopilot.receive():
            verdict = self._autopilot_message(msg, now_s)
            if verdict.kind == "rejected":
                self.status.counters.fix_rejected += 1
            stats.count(verdict)

    def _autopilot_message(self, msg, now_s: float) -> Verdict:
        """Take one message from the autopilot link; what was done with it (its handler in
        ``AUTOPILOT_HANDLERS``, a message of the start-up's ``Startup.TAKES``, or ignored)."""
        if msg.get_srcSystem() != self.config.sysid or msg.get_srcComponent() != 1:
            if (not self._other_autopilot_warned and msg.get_srcComponent() == 1 and msg.get_type() == "HEARTBEAT"
                    and msg.type != mavlink2.MAV_TYPE_GCS and self.status.phase == Phase.WAITING_FOR_AUTOPILOT):
                self._other_autopilot_warned = True
                log.warning("agent %d: the autopilot link carries the autopilot of system %d, not %d: --sysid must be "
                            "its SYSID_THISMAV (ArduPilot) or MAV_SYS_ID (PX4); waiting for system %d",
                            self.config.sysid, msg.get_srcSystem(), self.config.sysid, self.config.sysid)
            return ignored("other_system")
        kind = msg.get_type()
        if kind == "COMMAND_ACK" and self.safe_stop is not None:
            refusal = self.safe_stop.ack(msg.command, msg.result, now_s)
            if refusal is not None:
                log.warning("agent %d: stop: the autopilot refused %s (%s); asking again", self.config.sysid,
                            self.safe_stop.stop_mode.name, refusal)
            return USED
        handler = self._autopilot_handlers.get(kind)
        try:
            if handler is not None:
                if kind in NEEDS_AUTOPILOT_CLOCK and self.fix.boot_to_mission_s is None:
                    return ignored("no_clock_yet")
                return handler(msg, now_s) or USED
            if kind in Startup.TAKES:  # (the start-up's: readiness, acks, STATUSTEXT, parameters)
                reason = self.startup.take(msg, now_s)
                return USED if reason is None else ignored(reason)
        except Rejected as refusal:
            return rejected(refusal.reason)
        return ignored("unused_type")

    def _on_heartbeat(self, msg, now_s: float) -> None:
        request = self.ladder_request
        if request is not None and self.status.phase in (Phase.TARGET_LOST_HOLD, Phase.TARGET_LOST_RTL):
            was_confirmed = request.confirmed
            if request.heartbeat(msg.custom_mode, now_s):
                self._say(mavlink2.MAV_SEVERITY_NOTICE, f"{request.stop_mode.name} confirmed")
            elif was_confirmed and msg.custom_mode != request.stop_mode.custom_mode:
                self.ladder_request = None  # a mode we did not ask for: the pilot's (never fight it)
                self.startup.take(msg, now_s)
                self.startup.yield_to_pilot(now_s, "while the target was lost")
                self._autopilot_heard_s = now_s
                return
        if self.safe_stop is not None:  # (stopping: the mode changes are ours, not a pilot's)
            self._autopilot_heard_s = now_s
            if self.safe_stop.heartbeat(msg.custom_mode, now_s):
                result = self.safe_stop.result()
                self._say(mavlink2.MAV_SEVERITY_NOTICE,
                          f"stop: {result['mode']} confirmed after {result['after_wall_s']:.1f} s")
            return
        if self.status.phase == Phase.LINK_LOST:
            self._autopilot_back(now_s)
        self.startup.take(msg, now_s)
        self._autopilot_heard_s = now_s
        if self.status.phase == Phase.WAITING_FOR_AUTOPILOT:
            self.status.phase = Phase.CONFIGURING
            log.info("agent %d: autopilot found (type %d, autopilot %d)", self.config.sysid, msg.type, msg.autopilot)

    def _on_system_time(self, msg, now_s: float) -> Verdict | None:
        fix = self.fix
        if self.clock_sync is not None and msg.time_unix_usec:
            # The autopilot's time as a wall clock (our SITL's SYSTEM_TIME is the mission clock:
            # epoch + mission s; a real autopilot's is UTC, and flies at speed-up 1).
            epoch_s = self.clock.epoch_unix_s
            reference_s = epoch_s + (msg.time_unix_usec / 1e6 - epoch_s) / self.clock.speedup
            self.clock_sync.observe(reference_s, self.clock_sync.host())
            now_s = self.clock.now_s()
        if self.config.profile.clock_from_arrival:
            # The boot clock placed by arrival: the latest estimate that makes the link's
            # latency smallest (a real SITL's UTC is not a clock: ArduPilot's ran 0.66 s behind).
            candidate = now_s - msg.time_boot_ms / 1e3
            if fix.boot_to_mission_s is None or candidate > fix.boot_to_mission_s:
                fix.boot_to_mission_s = candidate
            return None
        if msg.time_unix_usec == 0:
            return ignored("no_time")
        autopilot_now_s = msg.time_unix_usec / 1e6 - self.clock.epoch_unix_s
        check_stamp(autopilot_now_s, now_s, self.clock_limits)
        fix.boot_to_mission_s = autopilot_now_s - msg.time_boot_ms / 1e3
        return None

    def _on_gps_global_origin(self, msg, now_s: float) -> None:
        origin = complex(frames.global_to_local(msg.latitude / 1e7, msg.longitude / 1e7,
                                                self.mission.home.lat_deg, self.mission.home.lon_deg))
        check_position(origin, self.limits)
        self.fix.origin_m = origin
        self.startup.view.origin_known = True

    def _on_attitude(self, msg, now_s: float) -> None:
        if not (math.isfinite(msg.yaw) and math.isfinite(msg.yawspeed)):
            raise Rejected("non_finite")
        yaw_rate = msg.yawspeed
        if self.config.profile.body_rates:  # body rates -> the Euler (heading) rate
            if not (math.isfinite(msg.roll) and math.isfinite(msg.pitch) and math.isfinite(msg.pitchspeed)):
                raise Rejected("non_finite")
            yaw_rate = (msg.pitchspeed * math.sin(msg.roll) + msg.yawspeed * math.cos(msg.roll)) / \
                max(math.cos(msg.pitch), 0.1)
        turn_rate = frames.yaw_rate_to_turn_rate_one(yaw_rate)
        check_turn_rate(turn_rate, self.limits)
        self.fix.heading_rad, self.fix.turn_rate_rad_s = frames.yaw_to_heading_one(msg.yaw), turn_rate

    def _on_local_position_ned(self, msg, now_s: float) -> Verdict | None:
        fix = self.fix
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
            raise Rejected("non_finite")
        check_position(complex(msg.x, msg.y), self.limits)  # (from its origin: near home too)
        fix.local_ned_m = (msg.x, msg.y)
        if fix.origin_m is None:
            return ignored("no_origin_yet")
        position = fix.origin_m + frames.ned_to_mission_one(msg.x, msg.y)
        check_position(position, self.limits)
        stamp = msg.time_boot_ms / 1e3 + fix.boot_to_mission_s
        check_stamp(stamp, now_s, self.limits)
        fix.position_m, fix.stamp_s = position, stamp
        return None

    def _on_global_position_int(self, msg, now_s: float) -> None:
        # Checked always (an absurd fix gives no altitude either), used as the position only
        # until the origin is known; then LOCAL_POSITION_NED's float metres.
        fix = self.fix
        position = complex(frames.global_to_local(msg.lat / 1e7, msg.lon / 1e7,
                                                  self.mission.home.lat_deg, self.mission.home.lon_deg))
        check_position(position, self.limits)
        stamp = msg.time_boot_ms / 1e3 + fix.boot_to_mission_s
        check_stamp(stamp, now_s, self.limits)
        if fix.origin_m is None:
            fix.position_m, fix.stamp_s = position, stamp
        self.relative_altitude_m = msg.relative_alt / 1000.0
        self.startup.position_seen(self.relative_altitude_m, msg.alt / 1000.0)

    @staticmethod
    def _take(link, classify, now_s: float) -> int:
        """Hand each message waiting on ``link`` to ``classify``, count its verdict on the link;
        returns how many were used (fresh inputs)."""
        fresh = 0
        for msg in link.receive():
            verdict = classify(msg, now_s)
            link.stats.count(verdict)
            fresh += verdict is USED
        return fresh

    def _read_swarm(self, now_s: float) -> int:
        """Take peer states from the swarm link; returns how many updated the table."""
        return self._take(self.swarm, self._swarm_message, now_s)

    def _swarm_message(self, msg, now_s: float) -> Verdict:
        if msg.get_type() not in STATE_TYPES:
            return ignored("unused_type")
        if msg.get_srcComponent() != AGENT_COMPONENT_ID:
            return ignored("other_component")
        try:
            state = read_odometry(msg, self.clock.epoch_unix_s, now_s, self.limits)
        except Rejected as refusal:
            self.status.counters.peer_rejected += 1
            return rejected(refusal.reason)
        if state.sysid == self.config.sysid:
            # The relay never echoes our own frames back: someone else flies under our sysid.
            if self.status.counters.own_sysid_heard == 0:
                log.warning("agent %d: another system broadcasts its state under this agent's sysid %d "
                            "(a duplicate sysid?)", self.config.sysid, state.sysid)
            self.status.counters.own_sysid_heard += 1
            return ignored("own_sysid")
        if not self.table.update(state, now_s):
            return ignored("not_newer")
        self.status.counters.peer_states += 1
        self._last_delay_s = delay_s = now_s - state.stamp_s
        if delay_s < self.peer_delay_min_s.get(state.sysid, math.inf):
            self.peer_delay_min_s[state.sysid] = delay_s
        return USED

    def _read_target(self, now_s: float) -> int:
        """Take target samples from the sensor link; returns how many were newer."""
        return self._take(self.target_link, self._target_message, now_s)

    def _target_message(self, msg, now_s: float) -> Verdict:
        if msg.get_type() != "FOLLOW_TARGET":
            return ignored("unused_type")
        try:
            sample = read_follow_target(msg, self.mission.home.lat_deg, self.mission.home.lon_deg, now_s, self.limits)
        except Rejected as refusal:
            self.status.counters.target_rejected += 1
            return rejected(refusal.reason)
        if sample.stamp_s < self.target_sample.stamp_s:
            return ignored("not_newer")
        self.target_sample = sample
        self.status.counters.target_samples += 1
        return USED

    # ------------------------------------------------------------ state and control

    def own_state(self, at_s: float) -> PeerState | None:
        """Own state carried forward from the latest fix to ``at_s`` along its arc."""
        fix = self.fix
        if fix.position_m is None or fix.heading_rad is None or fix.stamp_s is None:
            return None
        # The aircraft moves only when armed and at mission time >= 0 (it holds still before);
        # carry the fix over the moving part of [stamp, at_s], backwards too if the fix is newer.
        age = (max(at_s, 0.0) - max(fix.stamp_s, 0.0)) if self.status.armed else 0.0
        position, heading = propagate_arc_one(fix.position_m, fix.heading_rad, fix.turn_rate_rad_s, self.speed_m_s, age)
        return PeerState(self.config.sysid, position, heading, fix.turn_rate_rad_s, self.speed_m_s, at_s)

    def compute_command(self, now_s: float, own: PeerState) -> float:
        law = self.control.law
        position_sum, direction_sum, sysids, own_index, headings = self.table.believed_sums(
            now_s, own, self.control.estimator, with_headings=law == "klein")
        if sysids is not self._believed_sysids:  # (the same list: the same peers as at the last command)
            self._believed_sysids = sysids
            self._peers_changed(set(sysids) - {self.config.sysid}, now_s)
        if law == "klein" and len(sysids) != 3:
            law = "beacon"  # Klein's term needs all three; without them, fall back (and say so once)
        sample = self.target_sample
        if self.ladder_step == Step.ORBIT:  # the target held still where it was last believed to be
            orbit_s = sample.stamp_s + self.mission.safety.target_lost.orbit_after_s
            target, target_velocity = estimate_target(sample, orbit_s, self.control.estimator), 0j
        else:
            target, target_velocity = estimate_target(sample, now_s, self.control.estimator), sample.velocity_m_s
        control = self.control
        return turn_rate_command_one(law, own_index, own.position_m, own.heading_rad, position_sum, direction_sum,
                                     len(sysids), headings, target, target_velocity, self.speed_m_s,
                                     control.K, control.alpha, control.omega0, control.Ks)

    def _peers_changed(self, peers: set[int], now_s: float) -> None:
        """The peers in the centroid are now ``peers``: count and log who dropped out and who rejoined."""
        for gone in sorted(self.active_peers - peers):
            self.status.counters.peers_dropped += 1
            self._peer_event(gone, "dropped", now_s)
            log.warning("agent %d: peer %d silent for over %.1f s, dropped from the centroid",
                        self.config.sysid, gone, self.config.silence_timeout_s)
        for back in sorted(peers - self.active_peers):
            self.status.counters.peers_rejoined += 1
            self._peer_event(back, "rejoined", now_s)
            log.warning("agent %d: peer %d heard again, back in the centroid", self.config.sysid, back)
        if self.mission.vehicle_count > 1:
            if not peers and self.active_peers:
                self.alone_since_s = now_s
                self._say(mavlink2.MAV_SEVERITY_WARNING, "flying alone: every peer silent (the law for one)")
            elif peers and not self.active_peers and self.alone_since_s is not None:
                self.alone_s += now_s - self.alone_since_s
                self.alone_since_s = None
                self._say(mavlink2.MAV_SEVERITY_NOTICE, f"back with the team: {len(peers)} of "
                          f"{self.mission.vehicle_count - 1} peers heard")
        self.active_peers = peers

    def alone_total_s(self, now_s: float) -> float:
        """Mission seconds flown alone (every peer silent) so far."""
        return self.alone_s + (0.0 if self.alone_since_s is None else max(now_s - self.alone_since_s, 0.0))

    def _peer_event(self, sysid: int, event: str, now_s: float) -> None:
        self.peer_events.append({"peer": sysid, "event": event, "mission_s": round(now_s, 3)})
        del self.peer_events[:-PEER_EVENTS_KEPT]

    def _announce(self, severity: int, text: str, swarm: bool) -> None:
        """An event for the log and the logger, and with ``swarm`` for the peers too (STATUSTEXT)."""
        self._say(severity, text)
        if swarm:
            self._send(self.swarm, mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _say(self, severity: int, text: str) -> None:
        """An event worth a line in the log and (as STATUSTEXT) in the mission's record."""
        log.warning("agent %d: %s", self.config.sysid, text)
        if self.log_link is not None:
            self._send(self.log_link, mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _check_autopilot_link(self, now_s: float) -> None:
        """No HEARTBEAT from our autopilot for the timeout (wall time): the link is lost."""
        if self.status.phase in (Phase.WAITING_FOR_AUTOPILOT, Phase.LINK_LOST) or self._autopilot_heard_s == -math.inf:
            return
        silent_wall_s = self.clock.wall_delay_s(now_s - self._autopilot_heard_s)
        if silent_wall_s < self.config.autopilot_timeout_wall_s:
            return
        self._phase_before_loss = self.status.phase
        self.status.phase = Phase.LINK_LOST
        self.status.counters.autopilot_link_losses += 1
        # A rebooted autopilot has another boot time and may have another EKF origin.
        self.fix.boot_to_mission_s = None
        self.fix.origin_m = None
        self.fix.local_ned_m = None  # (and its local frame: a hold must not anchor to the old one)
        self._say(mavlink2.MAV_SEVERITY_WARNING, f"{Phase.LINK_LOST}, no HEARTBEAT for {silent_wall_s:.1f} s: setpoints stop")

    def _autopilot_back(self, now_s: float) -> None:
        """A HEARTBEAT after the link was lost: start up again (rates, clock, origin, arm, mode)."""
        self.status.counters.autopilot_link_recoveries += 1
        self.startup.restart(was_flying=self._phase_before_loss in (Phase.FLYING, Phase.PILOT))
        self._origin_requested_s = -math.inf
        silent_wall_s = self.clock.wall_delay_s(now_s - self._autopilot_heard_s)
        self._say(mavlink2.MAV_SEVERITY_NOTICE, f"autopilot link back after {silent_wall_s:.1f} s: restarting")

    def _request_origin(self, now_s: float) -> None:
        """Ask for GPS_GLOBAL_ORIGIN (again each second of wall time until it comes: an
        autopilot without a position fix has no origin yet)."""
        if self.clock.wall_delay_s(now_s - self._origin_requested_s) < COMMAND_RETRY_S:
            return
        self._origin_requested_s = now_s
        self._send(self.autopilot, mavlink2.MAVLink_command_long_message(
            self.config.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
            0, 0, 0, 0, 0, 0))

    def step(self, readable_fds: list[int] | None = None) -> float:
        """Do everything due now; return the mission time of the next thing to do.
        ``readable_fds``: the links' descriptors the wait found readable (``wake_fds``, of which
        the swarm and target links are read only if there; None: read every link).  The
        autopilot's is read every step (its telemetry does not wake a flying agent)."""
        cpu_started_s = time.thread_time()  # (a tick's cost: reading its inputs to sending its setpoint)
        now = self.clock.now_s()
        self._read_autopilot(now)
        self._check_autopilot_link(now)
        fresh_inputs = 0
        if readable_fds is None or self.swarm.fileno() in readable_fds:
            fresh_inputs += self._read_swarm(now)
        if readable_fds is None or self.target_link.fileno() in readable_fds:
            fresh_inputs += self._read_target(now)
        if self.status.phase not in (Phase.WAITING_FOR_AUTOPILOT, Phase.FLYING, Phase.LINK_LOST, Phase.PILOT,
                                     Phase.TARGET_LOST_HOLD, Phase.TARGET_LOST_RTL):
            self.startup.advance(now)
            if self.status.phase == Phase.FLYING and self.flying_since_s is None:
                self.flying_since_s = now  # the first time (not again after a lost autopilot link)
        if self.ladder_request is not None and (request := self.ladder_request.request_due(now)) is not None:
            self._send(self.autopilot, request)
            self.status.counters.commands_sent += 1
        if self.fix.origin_m is None and self.status.phase not in (Phase.WAITING_FOR_AUTOPILOT, Phase.LINK_LOST):
            self._request_origin(now)
        self._broadcast_due(now)
        if now >= self.next_tick_s:
            tick = self.next_tick_s
            self.next_tick_s = max(tick + self.control_period_s, math.floor(now / self.control_period_s) * self.control_period_s + self.control_period_s)
            self.tick_timing.record(tick, self.clock.now_s(), self.next_tick_s)
            self._revise_until_s = tick + self.input_guard_s
            self._control(now, revision=False)
            self.tick_timing.record_cost(tick, time.thread_time() - cpu_started_s)
            if self.log_link is not None and now >= self._next_report_s:
                self._report(now)
                self._next_report_s = now + REPORT_PERIOD_S
        elif fresh_inputs and now <= self._revise_until_s:
            # A message due at the tick's instant that the network handed over just after it
            # (a tie): recompute the tick's command with it, as the simulator would have.
            self._control(now, revision=True)
        if self.clock.wall_delay_s(now - self._next_heartbeat_s) >= 0.0:
            # A component's 1 Hz HEARTBEAT: also lets the relay learn this agent before t = 0.
            # Once a mission second, at whole seconds (as the simulator's radio model counts it),
            # and at least once a wall second when the mission runs slower than real time.
            self._send(self.swarm, swarm_heartbeat())
            period_s = SWARM_HEARTBEAT_PERIOD_S * min(1.0, self.clock.speedup)
            self._next_heartbeat_s = (math.floor(now / period_s + 1e-9) + 1) * period_s
        return min(self.next_tick_s, self.next_broadcast_s(), self._next_heartbeat_s)

    def _fence_event(self, fencing: bool, own: PeerState, now_s: float) -> None:
        """Count each time the fence takes over; say so (log, STATUSTEXT to the logger) at most
        every ``FENCE_ANNOUNCE_PERIOD_S`` of mission time."""
        if fencing and not self._fencing:
            counters = self.status.counters
            counters.fence_turns += 1
            if now_s - self._fence_announced_s >= FENCE_ANNOUNCE_PERIOD_S:
                self._fence_announced_s = now_s
                self._say(mavlink2.MAV_SEVERITY_NOTICE, f"fence: turning back at {abs(own.position_m):.0f} m "
                          f"({counters.fence_turns} times)")
        self._fencing = fencing

    def begin_stop(self, action: str | None = None) -> SafeStop:
        """Stop flying the law and ask the autopilot for ``action``'s mode (default: the config's
        ``on_stop``), unless the pilot has the vehicle, it is disarmed, or the action is ``none``;
        then :meth:`step_stopping` until ``safe_stop.done``.  (``status.phase`` stays what it was
        when the stop began: the stats' ``phase`` says how the flight ended, ``stop`` the stop.)"""
        action = action or self.config.on_stop
        now = self.clock.now_s()
        stop_mode = self.config.profile.stop_modes.get(action)
        skipped = ("--on-stop none" if action == "none"
                   else f"{self.config.profile.name} has no {action} mode" if stop_mode is None
                   else "the pilot has the vehicle" if self.status.phase == Phase.PILOT
                   else "returning to launch (target lost)" if self.status.phase == Phase.TARGET_LOST_RTL
                   else "disarmed" if not self.status.armed
                   else None)
        self.safe_stop = SafeStop(action, stop_mode, self.config.sysid, now, self.clock.wall_delay_s,
                                  self.config.stop_timeout_wall_s, skipped=skipped)
        if skipped is None:
            self._say(mavlink2.MAV_SEVERITY_NOTICE, f"stop: asking for {stop_mode.name} ({action})")
        else:
            log.info("agent %d: stop: nothing asked (%s)", self.config.sysid, skipped)
        return self.safe_stop

    def step_stopping(self) -> float:
        """One step of the stop: read the autopilot, send the mode request if due; the mission
        time of the next request (inf when done)."""
        now = self.clock.now_s()
        self._read_autopilot(now)
        request = self.safe_stop.request_due(now)
        if request is not None:
            self._send(self.autopilot, request)
            self.status.counters.commands_sent += 1
        if self.safe_stop.take_timeout():
            self._say(mavlink2.MAV_SEVERITY_WARNING, f"stop: {self.safe_stop.stop_mode.name} not confirmed in "
                      f"{self.config.stop_timeout_wall_s:g} s")
        return self.safe_stop.next_s()

    def next_broadcast_s(self) -> float:
        if self.status.phase == Phase.LINK_LOST:
            return math.inf  # (no broadcasts until the autopilot is back)
        period = self.mission.comms.period_s
        return self.broadcasts * period if period > 0 else self.next_tick_s

    def _climb_ladder(self, now_s: float) -> None:
        """The target-loss ladder (``vehicle_agent.target_loss``) at a control tick: its step for
        the time since the last target sample, and what a change of step does."""
        ladder = self.mission.safety.target_lost
        lost_s = now_s - self.target_sample.stamp_s
        step = ladder_step(lost_s, ladder, self.ladder_step, alone=self.alone_since_s is not None)
        if step == self.ladder_step:
            return
        before, self.ladder_step = self.ladder_step, step
        self.ladder_events.append({"step": step.name.lower(), "mission_s": round(now_s, 3), "lost_s": round(lost_s, 3)})
        del self.ladder_events[:-PEER_EVENTS_KEPT]  # (a sensor that flaps for hours: the latest kept)
        if step == Step.ORBIT:
            self._say(mavlink2.MAV_SEVERITY_WARNING, f"target lost {lost_s:.0f} s: orbiting its last estimate")
        elif step == Step.TRACK:
            self._say(mavlink2.MAV_SEVERITY_NOTICE, "target back: tracking")
            if before >= Step.HOLD:  # (resume_after_hold) the guided mode again, through the start-up
                self.ladder_request = None
                self.startup.resume_at_mode(now_s)
        else:
            action = "hold" if step == Step.HOLD else "rtl"
            stop_mode = self.config.profile.stop_modes.get(action)
            self.ladder_request = SafeStop(action, stop_mode, self.config.sysid, now_s, self.clock.wall_delay_s,
                                           self.config.stop_timeout_wall_s)
            self.status.phase = Phase.TARGET_LOST_HOLD if step == Step.HOLD else Phase.TARGET_LOST_RTL
            alone = " and the team" if self.alone_since_s is not None else ""
            self._say(mavlink2.MAV_SEVERITY_WARNING, f"target{alone} lost {lost_s:.0f} s: "
                      f"{stop_mode.name if stop_mode else action}")

    def _control(self, now_s: float, revision: bool) -> None:
        """Compute the turn-rate command from the state at ``now_s`` and send the setpoint."""
        if not revision and now_s >= 0.0 and self.status.phase in LADDER_PHASES:
            self._climb_ladder(now_s)
        own = self.own_state(now_s)
        if own is not None:
            if revision:
                self.status.counters.tick_revisions += 1
            else:
                self.status.counters.ticks += 1
            command = self.compute_command(now_s, own)
            fence = self.mission.safety.fence
            if fence is not None and self.config.soft_fence:
                if not revision:  # (a revision recomputes the same tick: from the same previous state)
                    self._fenced_last_tick = self._fencing
                command, fencing = fence_turn_rate_one(command, own.position_m, own.heading_rad, fence.radius_m,
                                                       fence.margin_m, self.speed_m_s, self._fenced_last_tick)
                self._fence_event(fencing, own, now_s)
            if math.isfinite(command):
                self.command_rad_s = command
            else:  # never send it: hold the last good command
                self.status.counters.bad_commands += 1
        if self.status.phase == Phase.LINK_LOST:
            self.status.counters.setpoints_withheld += 1
            return
        stream = self.startup.stream()  # (none while waiting for the autopilot or the pilot has it)
        if stream == "law" and now_s < 0.0 and self.config.profile.holds_before_start:
            stream = "hold"  # (a real aircraft waits for mission time 0 where it is: Profile.holds_before_start)
        heading = own.heading_rad if own else (self.fix.heading_rad or 0.0)
        profile = self.config.profile
        if stream != "hold":
            self._hold_anchor = None
        elif self._hold_anchor is None and self.fix.local_ned_m is not None:
            # It waits over where the hold began; before mission time 0 facing the file's start
            # heading (PX4 SIH spawns every quad facing north: its team started at 1.56 rad
            # whatever the file said), after it the way it faces.
            self._hold_anchor = (self.fix.local_ned_m, self.start_heading_rad if now_s < 0.0 else heading)
        if stream == "law":
            requested = self.command_rad_s
            if self.turn_ratio is not None:
                requested = self.turn_ratio.request(requested, self.fix.turn_rate_rad_s,
                                                    self.clock.wall_delay_s(now_s - self._last_law_setpoint_s))
                self._last_law_setpoint_s = now_s
            setpoint = profile.setpoint(requested, heading, self.speed_m_s, self.config.sysid,
                                        altitude_m=self.config.altitude_m, measured_altitude_m=self.relative_altitude_m)
        elif stream == "hold" and profile.hold_setpoint is not None:
            hold_ned_m, hold_heading = self._hold_anchor if self._hold_anchor else (None, heading)
            setpoint = profile.hold_setpoint(hold_heading, self.config.altitude_m, self.config.sysid,
                                             speed_m_s=self.speed_m_s, measured_altitude_m=self.relative_altitude_m,
                                             hold_ned_m=hold_ned_m)
        else:
            return
        self._send(self.autopilot, setpoint)
        self.startup.setpoint_sent(now_s)
        self.status.counters.setpoints += 1
        if self.first_setpoint_s is None and stream == "law":
            self.first_setpoint_s = now_s

    def _broadcast_due(self, now_s: float) -> None:
        period = self.mission.comms.period_s
        if now_s < 0.0 or self.status.phase == Phase.LINK_LOST:
            return
        if period > 0:
            if now_s < self.broadcasts * period:
                return
            # The state at the broadcast instant (we may be a little late): stamp = k P.
            latest = math.floor(now_s / period + 1e-9)
            stamp = latest * period
            self.broadcasts = latest + 1
        else:
            stamp = now_s
            self.broadcasts += 1
        own = self.own_state(stamp)
        if own is None:
            return
        self._send(self.swarm, encode_state(own, self.clock.epoch_unix_s, self.mission.comms.state_message,
                                            self.config.altitude_m))
        self.status.counters.broadcasts += 1

    def _report(self, now_s: float) -> None:
        """NAMED_VALUE_FLOAT to the logger, stamped with mission milliseconds (our "boot" is
        mission time 0), and once a second SYSTEM_TIME, so the logger places each value at the
        instant it describes rather than at its arrival."""
        if now_s >= 0.0 and self.clock.wall_delay_s(now_s - self._next_log_clock_s) >= 0.0:
            self._send(self.log_link, mavlink2.MAVLink_system_time_message(
                int(self.clock.unix_time_s(now_s) * 1e6), int(now_s * 1000) & 0xFFFFFFFF))
            self._next_log_clock_s = now_s + self.clock.speedup * 1.0
        values = [("cmd_rate", self.command_rad_s), ("msg_delay", self._last_delay_s)]
        stamp_ms = int(max(now_s, 0.0) * 1000) & 0xFFFFFFFF
        frames = [self.log_encoder.pack(mavlink2.MAVLink_named_value_float_message(stamp_ms, name.encode()[:10], float(value)))
                  for name, value in values if math.isfinite(value)]
        frames += [self.log_encoder.pack(message) for message in encode_neighbour_ages(
            {sysid: now_s - entry.state.stamp_s for sysid, entry in self.table.entries.items()},
            self.mission.vehicle_count, int(max(now_s, 0.0) * 1e6))]
        send_frames(self.log_link, frames)  # one datagram

    def wake_fds(self) -> list[int]:
        """The links whose input wakes the loop: every link until flying; then all but the
        autopilot's, whose telemetry (stamped with the instant it describes) is read at the next
        control tick, when it is used: that halves the wake-ups of a flying agent.  (Two lists,
        made once: every link keeps its descriptor number, ``vehicle_agent.links``; do not change
        them.)"""
        flying = self.status.phase == Phase.FLYING
        fds = self._wake_fds.get(flying)
        if fds is None:
            fds = self._wake_fds[flying] = [link.fileno() for link in self.links()
                                            if link is not self.autopilot or not flying]
        return fds

    def links(self) -> list:
        return [link for link in (self.autopilot, self.swarm, self.target_link, self.log_link) if link is not None]

    def counters(self) -> dict:
        """Everything the agent reports (its exit line and ``--stats-file``)."""
        target = self.target_sample
        key = self.config.signing_key
        return {"sysid": self.config.sysid, "phase": self.status.phase, **self.status.counters.as_dict(),
                **self.tick_timing.counters(), "first_setpoint_s": self.first_setpoint_s,
                "flying_since_s": self.flying_since_s, "pilot_since_s": self.startup.pilot_since_s,
                "stop": None if self.safe_stop is None else self.safe_stop.result(),
                "alone_s": round(self.alone_total_s(self.clock.now_s()), 3), "alone_since_s": self.alone_since_s,
                "target_lost": {"step": self.ladder_step.name.lower(), "events": list(self.ladder_events),
                                "mode": None if self.ladder_request is None else self.ladder_request.result()},
                "turn_rate_ratio": self.turn_ratio.ratio if self.turn_ratio else None,
                "signing": {"key_file": key.path, "key_id": key.key_id} if key else None,
                "clock": self.clock_report(),
                "peer_events": list(self.peer_events),
                "stale_peer_states": self.table.stale, "command_rad_s": self.command_rad_s,
                "neighbours": {str(sysid): {"position_m": [entry.state.position_m.real, entry.state.position_m.imag],
                                            "heading_rad": entry.state.heading_rad,
                                            "turn_rate_rad_s": entry.state.turn_rate_rad_s,
                                            "speed_m_s": entry.state.speed_m_s, "stamp_s": entry.state.stamp_s,
                                            "heard_s": entry.heard_s}
                               for sysid, entry in sorted(self.table.entries.items())},
                "target": {"position_m": [target.position_m.real, target.position_m.imag],
                           "velocity_m_s": [target.velocity_m_s.real, target.velocity_m_s.imag],
                           "stamp_s": target.stamp_s},
                "input": input_summary(link.stats for link in self.links()),
                "links": {str(link.endpoint): link.stats.totals() for link in self.links()}}

    def clock_report(self) -> dict:
        """Where mission time comes from and what the clocks showed: ``source`` (autopilot: the
        host's clock corrected to the autopilot's SYSTEM_TIME; host: as it is), ``correction_s``
        (added to the host's clock, wall s), the readings it followed and refused and whether it
        locked (``vehicle_agent.clock.CorrectedWall``), ``host_offset_s`` (a
        test's deliberate error of this host's clock), and each peer's ``peer_delay_min_s``."""
        sync = self.clock_sync
        return {"source": "host" if sync is None else "autopilot",
                "correction_s": None if sync is None else round(sync.offset_s, 6),
                "readings": 0 if sync is None else sync.samples,
                "refused": 0 if sync is None else sync.refused, "locked": None if sync is None else sync.locked,
                "host_offset_s": self.config.host_clock_offset_s,
                "peer_delay_min_s": {str(k): round(v, 6) for k, v in sorted(self.peer_delay_min_s.items())}}

    def close(self) -> dict:
        """Close the links; the final counters."""
        for link in self.links():
            link.close()
        return self.counters()


def run_agent(config: AgentConfig, clock: MissionClock, stop, duration_s: float | None = None,
              stats_file: str | None = None, clock_sync: CorrectedWall | None = None) -> dict:
    """Fly until ``stop.stopped`` (or mission time passes ``duration_s``); the final counters.
    ``clock_sync``: the corrected wall ``clock`` runs on (``--clock autopilot``), or None."""
    agent = Agent(config, clock, open_agent_links(config), clock_sync)
    key = config.signing_key
    with ProcessLoop(f"agent {config.sysid}", agent.counters, clock=clock, stats_file=stats_file, stop=stop,
                     duration_s=duration_s, close=agent.close, log=log) as loop:
        log.info("agent %d: autopilot %s, swarm %s (%s), target %s, law %s, estimator %s, profile %s", config.sysid,
                 config.autopilot, config.swarm, f"signed, key {key.path} id {key.key_id}" if key else "unsigned",
                 config.target, agent.control.law, agent.control.estimator, config.profile.name)
        readable_fds = None  # (the first step reads every link)
        while loop.running():
            next_s = agent.step(readable_fds)
            loop.write_stats_if_due()
            # Broadcasts go out on time (the radio's delay starts at k P, as in the simulator).
            # (a tick due at the same instant may come out 1e-16 s earlier: that wake-up is the broadcast's)
            on_time = config.mission.comms.period_s > 0 and agent.next_broadcast_s() - next_s < 1e-6
            readable_fds = wait_for_input_or(clock, next_s, agent.wake_fds(), on_time=on_time)
        agent.begin_stop()
        while not agent.safe_stop.done:
            next_s = agent.step_stopping()
            wait_for_input_or(clock, next_s, [agent.autopilot.fileno()])
    return loop.final
