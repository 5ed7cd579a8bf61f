"""Start-up: from an autopilot's first HEARTBEAT to flying the law, as an explicit sequence of steps
per autopilot profile, and what the agent does when the vehicle leaves its guided mode afterwards.

Each :class:`Step` names the phase it shows in the agent's stats, what it sends, the message that
proves it done, what it does on a refusal, and which setpoints flow meanwhile (``law``: the turn-rate
setpoint of the control law; ``hold``: the profile's hold setpoint, zero horizontal velocity at the
flight altitude, for autopilots that need a stream before the mode switch; ``none``). Every command
is resent once a second of wall time (``COMMAND_RETRY_S``) until its proof comes; nothing gives up
before flying (an autopilot still initialising refuses, says why in STATUSTEXT, and accepts later).

=================  ==========================================  ============================================
step (phase)       sends                                       done when
=================  ==========================================  ============================================
configuring        SET_MESSAGE_INTERVAL: ATTITUDE and          at once (no answer awaited: the telemetry
                   LOCAL_POSITION_NED at the control rate       shows whether it took)
                   (at most the profile's telemetry cap),
                   GLOBAL_POSITION_INT 5 Hz, SYSTEM_TIME 1 Hz;
                   real autopilots also SYS_STATUS and
                   GPS_RAW_INT at 1 Hz
waiting for ready  nothing                                     ArduPilot: SYS_STATUS pre-arm check healthy
                                                               (MAV_SYS_STATUS_PREARM_CHECK), GPS_RAW_INT
                                                               fix >= 3D, GPS_GLOBAL_ORIGIN known (its
                                                               EKF uses the GPS: EKF_STATUS_REPORT is
                                                               not in the common dialect);
                                                               PX4: SYS_STATUS pre-arm check healthy and
                                                               GLOBAL_POSITION_INT with a position
parameter          PARAM_SET (ArduPlane: TKOFF_ALT = --alt-m)  PARAM_VALUE with that value
takeoff-mode       DO_SET_MODE (ArduPlane TAKEOFF, 13)         HEARTBEAT custom_mode 13 (or its ACK)
mode               DO_SET_MODE (the guided/offboard mode);     HEARTBEAT custom_mode = the mode (or its
                   with ``stream_first`` only after 1 s of      ACK ACCEPTED; a later HEARTBEAT confirms
                   setpoints (PX4 refuses OFFBOARD without)    or undoes it)
arming             COMPONENT_ARM_DISARM(1)                     HEARTBEAT armed bit (or its ACK)
takeoff            NAV_TAKEOFF to --alt-m (ArduCopter, GUIDED  its COMMAND_ACK ACCEPTED, or already at
                   and armed only)                             95 % of --alt-m
climbing           nothing (the autopilot climbs)              GLOBAL_POSITION_INT relative_alt >= 95 %
                                                               of --alt-m (ArduPlane's TAKEOFF mode:
                                                               90 %, it levels off just below)
flying             the law's setpoints                         (the end)
=================  ==========================================  ============================================

A refused command (COMMAND_ACK other than ACCEPTED/IN_PROGRESS) is logged with the command's and
the result's names; the autopilot's STATUSTEXT (its reasons) goes to the log, one line each with
its severity (the same line again within 10 s only as a count on its next appearance).  A HEARTBEAT that undoes an earlier step before flying (disarmed, out of the mode)
sends the sequence back to that step (and redoes the steps after it).

In flight, a HEARTBEAT in another mode than the profile's guided mode that the agent did not ask
for, or disarmed, means someone else (a pilot, a ground station) took the vehicle: the phase
becomes ``pilot in charge``, setpoints stop, and the agent says "pilot took over" (its log, a
STATUSTEXT to its swarm link and its logger, ``pilot_takeovers`` in its stats).  It does not
switch back by itself; if the vehicle comes back to the guided mode (the pilot hands it back) it
flies the law again (PX4 refuses OFFBOARD without a setpoint stream, so there a ground station cannot
hand it back: use ``retake_after_pilot_s``), and with ``retake_after_pilot_s`` it redoes its start-up
from the mode step once the pilot's mode has lasted that long.  Two exceptions, both the agent's own doing: within
``MODE_SETTLE_WALL_S`` of its own mode command a HEARTBEAT in the old mode may still be in flight
(ignored), and a mode change while its own setpoints had stopped for over ``STALL_WALL_S`` (the
agent was stalled: the autopilot's offboard-loss failsafe) sends it back to the mode step instead.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from enum import StrEnum
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.flight_modes import mode_name

log = logging.getLogger("swarmtrack.agent")

COMMAND_RETRY_S = 1.0  # wall seconds between two sends of the same command
PRE_SWITCH_STREAM_S = 1.0  # wall seconds of setpoints before asking for a mode that needs them
MODE_SETTLE_WALL_S = 2.0  # a HEARTBEAT this soon after our mode command may predate it
STALL_WALL_S = 1.0  # our setpoints stopped this long: a mode change is the autopilot's failsafe
CLIMB_FRACTION = 0.95
PILOT_TOOK_OVER = "pilot took over"


class Phase(StrEnum):
    """Where the agent is, as its stats' ``phase`` shows it (a str: the stats, logs and tests read
    the value).  The start-up steps' phases in their order, then the agent's own."""

    WAITING_FOR_AUTOPILOT = "waiting for autopilot"  # no HEARTBEAT from the autopilot yet
    CONFIGURING = "configuring"
    WAITING_FOR_READY = "waiting for ready"
    PARAMETER = "parameter"
    FENCE = "fence"  # the autopilot's own fence and ceiling, from the mission's safety section
    TAKEOFF_MODE = "takeoff-mode"
    MODE = "mode"
    ARMING = "arming"
    ARMING_AFTER_MODE = "arming-after-mode"
    TAKEOFF = "takeoff"
    CLIMBING = "climbing"
    FLYING = "flying"
    PILOT = "pilot in charge"  # someone else took the vehicle: setpoints stopped
    LINK_LOST = "autopilot link lost"  # no HEARTBEAT for --autopilot-timeout-s: setpoints withheld
    TARGET_LOST_HOLD = "holding: target lost"  # the target-loss ladder's hold (vehicle_agent.target_loss)
    TARGET_LOST_RTL = "returning: target lost"  # and its return to launch


PILOT = Phase.PILOT
FLYING = Phase.FLYING
PREARM_CHECK_BIT = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK (common.xml MAV_SYS_STATUS_SENSOR)
ACK_OK = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_IN_PROGRESS)
#: Messages asked for at 1 Hz on a real autopilot (the readiness signals).
#: PARAM_VALUE types that a byte-wise autopilot (PX4) sends as the integer's own bytes.
INTEGER_PARAM_TYPES = frozenset({mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_UINT8, mavlink2.MAV_PARAM_TYPE_INT16,
                                 mavlink2.MAV_PARAM_TYPE_UINT16, mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_UINT32})
READINESS_MESSAGES = (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT)


class RepeatFilter:
    """Logs a line, but the same line again within ``window_s`` of wall time only as a count (an
    autopilot still initialising refuses the arming once a second for 20 s, with the same reason)."""

    def __init__(self, wall_now: Callable[[], float], window_s: float = 10.0) -> None:
        self.wall_now = wall_now
        self.window_s = window_s
        self._last: dict[str, tuple[float, int]] = {}  # line -> (wall time logged, repeats since)

    def warning(self, line: str) -> None:
        now = self.wall_now()
        logged, repeats = self._last.get(line, (-math.inf, 0))
        if now - logged < self.window_s:
            self._last[line] = (logged, repeats + 1)
            return
        suffix = f" (and {repeats} more times in the last {now - logged:.0f} s)" if repeats else ""
        log.warning("%s%s", line, suffix)
        self._last[line] = (now, 0)


def enum_name(enum: str, value: int) -> str:
    """``MAV_CMD_NAV_TAKEOFF`` for (``MAV_CMD``, 22); the number if the dialect does not know it."""
    entry = mavlink2.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}({value})"


@dataclass
class AutopilotView:
    """What the autopilot has told the start-up so far (updated by :meth:`Startup.take`)."""

    armed: bool = False
    custom_mode: int | None = None
    prearm_ok: bool = False
    origin_known: bool = False
    gps_fix_type: int = 0
    position_valid: bool = False
    relative_altitude_m: float = 0.0
    home_amsl_m: float | None = None
    params: dict | None = None

    def __post_init__(self) -> None:
        self.params = {}


@dataclass(frozen=True)
class Step:
    """One start-up step: ``phase`` (shown in the stats), ``proof`` and ``on_refusal`` (what proves
    it done, what a refusal does: documentation, listed by :func:`explain`),
    ``stream`` (setpoints meanwhile: ``law``, ``hold`` or ``none``), ``act(startup, now_s)`` (send
    what the step sends, at most once per retry period), ``done(startup)`` and ``holds(startup)``
    (None: a one-off step; else the condition that must still hold for the steps after it, e.g.
    armed)."""

    phase: Phase
    proof: str
    on_refusal: str
    stream: str
    act: Callable[["Startup", float], None]
    done: Callable[["Startup"], bool]
    holds: Callable[["Startup"], bool] | None = None


# ------------------------------------------------------------------ the steps


def configure_step(real_autopilot: bool, stream: str) -> Step:
    def act(s: Startup, now_s: float) -> None:
        s.configure(real_autopilot)

    return Step(Phase.CONFIGURING, "at once (the telemetry shows whether it took)", "none (nothing to refuse)", stream,
                act, lambda s: s.configured)


def ready_step(autopilot: str, stream: str = "none") -> Step:
    if autopilot == "ardupilot":
        def ready(s: Startup) -> bool:
            v = s.view
            return v.prearm_ok and v.origin_known and v.gps_fix_type >= 3
        proof = ("SYS_STATUS pre-arm check healthy, GPS_RAW_INT fix >= 3D and GPS_GLOBAL_ORIGIN (the EKF "
                 "has set its origin: it uses the GPS)")
    else:
        def ready(s: Startup) -> bool:
            return s.view.prearm_ok and s.view.position_valid
        proof = "SYS_STATUS pre-arm check healthy and GLOBAL_POSITION_INT with a position"
    return Step(Phase.WAITING_FOR_READY, proof, "waits (the autopilot's STATUSTEXT says what it waits for)", stream,
                lambda s, now_s: None, ready)


def param_step(name: str, value: Callable[["Startup"], float]) -> Step:
    def act(s: Startup, now_s: float) -> None:
        s.param_set(name, value(s), now_s)

    def done(s: Startup) -> bool:
        got = s.view.params.get(name)
        return got is not None and math.isclose(got, value(s), rel_tol=1e-5, abs_tol=1e-3)

    return Step(Phase.PARAMETER, f"PARAM_VALUE {name} with the value set", "resent every second", "none", act, done)


def fence_step(params: tuple[tuple[str, float, bool], ...]) -> Step:
    """Set the autopilot's own fence (``Profile.fence_params``: ``(name, value, integer)``), each
    parameter resent every second until its PARAM_VALUE echoes the value (the read-back)."""
    def pending(s: Startup) -> list[tuple[str, float, bool]]:
        return [(name, value, integer) for name, value, integer in params
                if not math.isclose(s.view.params.get(name, math.nan), value, rel_tol=1e-5, abs_tol=1e-3)]

    def act(s: Startup, now_s: float) -> None:
        s.params_set(pending(s), now_s)

    names = ", ".join(f"{name} {value:g}" for name, value, _ in params)
    return Step(Phase.FENCE, f"PARAM_VALUE of each of {names}", "resent every second", "none", act,
                lambda s: not pending(s))


def mode_step(phase: Phase, custom_mode: int, mode_params: tuple[float, float, float], stream: str,
              stream_first: bool, persistent: bool = True) -> Step:
    def act(s: Startup, now_s: float) -> None:
        if stream_first and s.clock_wall_s(now_s - s.step_started_s) < PRE_SWITCH_STREAM_S:
            return
        s.request_mode(custom_mode, mode_params, now_s)

    def in_mode(s: Startup) -> bool:
        return s.view.custom_mode == custom_mode

    return Step(phase, f"HEARTBEAT custom_mode {custom_mode} (or DO_SET_MODE's ACK ACCEPTED)",
                "resent every second (the ACK's result and the autopilot's STATUSTEXT are logged)", stream,
                act, in_mode, in_mode if persistent else None)


def arm_step(phase: Phase, stream: str) -> Step:
    def act(s: Startup, now_s: float) -> None:
        s.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], now_s)

    return Step(phase, "HEARTBEAT armed bit (or COMPONENT_ARM_DISARM's ACK ACCEPTED)",
                "resent every second (pre-arm failures come as STATUSTEXT)", stream, act,
                lambda s: s.view.armed, lambda s: s.view.armed)


def takeoff_command_step(amsl: bool = False) -> Step:
    """NAV_TAKEOFF to --alt-m above home: ArduCopter reads param7 as that; PX4 (``amsl``) as the
    altitude above mean sea level (home's, from GLOBAL_POSITION_INT alt - relative_alt, plus --alt-m)."""
    def act(s: Startup, now_s: float) -> None:
        if amsl and s.view.home_amsl_m is None:
            return
        altitude = s.altitude_m + (s.view.home_amsl_m if amsl else 0.0)
        s.command(mavlink2.MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude], now_s)

    def done(s: Startup) -> bool:
        return (s.accepted(mavlink2.MAV_CMD_NAV_TAKEOFF)
                or s.view.relative_altitude_m >= CLIMB_FRACTION * s.altitude_m)

    return Step(Phase.TAKEOFF, "NAV_TAKEOFF's COMMAND_ACK ACCEPTED (or already at 95 % of --alt-m)",
                "resent every second (ArduCopter refuses it outside GUIDED or disarmed)", "none", act, done)


def climb_step(stream: str, fraction: float = CLIMB_FRACTION) -> Step:
    return Step(Phase.CLIMBING, f"GLOBAL_POSITION_INT relative_alt >= {fraction:.0%} of --alt-m",
                "waits (a disarm on the way sends the sequence back to arming)", stream,
                lambda s, now_s: None, lambda s: s.view.relative_altitude_m >= fraction * s.altitude_m)


def flying_step() -> Step:
    """The last step of every sequence: the law's setpoints, for good."""
    return Step(FLYING, "(the end)", "", "law", lambda s, now_s: None, lambda s: False)


# ------------------------------------------------------------------ the machine


class Startup:
    """Runs a profile's sequence (``profile.start_up_steps()``) on the agent's status (``status.phase`` is the current step's
    phase; ``status.armed`` / ``status.in_mode`` what the HEARTBEAT or an ACK said last).

    ``send(message)`` sends to the autopilot; ``say(severity, text, swarm)`` is the agent's event
    line (its log, STATUSTEXT to the logger, and with ``swarm`` to the swarm link);
    ``wall_s(mission_s)`` converts a mission duration to wall seconds."""

    def __init__(self, profile, status, sysid: int, altitude_m: float, control_period_s: float,
                 send: Callable[[object], None], say: Callable[[int, str, bool], None],
                 wall_s: Callable[[float], float], retake_after_pilot_s: float | None = None,
                 fence: tuple[tuple[str, float, bool], ...] = ()) -> None:
        self.profile = profile
        steps = profile.start_up_steps()
        # The autopilot's own fence (``fence``: ``Profile.fence_params``) right after configuring:
        # before arming, so that no vehicle of the team flies without it.
        self.steps = (steps[0], fence_step(fence), *steps[1:]) if fence else steps
        self.index_of = {step.phase: k for k, step in enumerate(self.steps)}
        self.status = status
        self.sysid = sysid
        self.altitude_m = altitude_m
        self.control_period_s = control_period_s
        self._send = send
        self._say = say
        self.clock_wall_s = wall_s
        self.retake_after_pilot_s = retake_after_pilot_s
        self.view = AutopilotView()
        self.heartbeat = None  # the latest HEARTBEAT
        self._lines = RepeatFilter(time.monotonic)
        self.configured = False
        self.step_started_s = -math.inf
        self._pending: tuple[int, list[float]] | None = None
        self._sent_s = -math.inf
        self._mode_asked_s = -math.inf
        self._requested_mode: int | None = None
        self._accepted: set[int] = set()
        self._param_sent_s = -math.inf
        self._last_phase: Phase | None = None
        self.last_setpoint_s = -math.inf
        self.pilot_since_s: float | None = None
        self.pilot_mode: int | None = None
        # A vehicle found armed, at start, in a mode the agent did not ask for is someone else's
        # (the agent was restarted while a pilot had it, or after a team stop): it yields.  Except
        # where the autopilot leaves the guided mode by itself when the setpoints stop (PX4's
        # offboard-loss failsafe, our SITL's loiter): there a restarted agent cannot tell the
        # failsafe's mode from a pilot's, and takes the vehicle back.
        self._resume_check = not profile.leaves_mode_without_stream
        self._link_came_back = False

    # ---------------------------------------------------------- commands

    def command(self, command: int, params: list[float], now_s: float) -> None:
        """Send one COMMAND_LONG; the same again only after ``COMMAND_RETRY_S`` of wall time."""
        if self._pending != (command, params) or self.clock_wall_s(now_s - self._sent_s) >= COMMAND_RETRY_S:
            p = params + [0.0] * (7 - len(params))
            self._send(mavlink2.MAVLink_command_long_message(self.sysid, 1, command, 0, *p))
            self._pending, self._sent_s = (command, params), now_s
            self.status.counters.commands_sent += 1
            if command == mavlink2.MAV_CMD_DO_SET_MODE:
                self._mode_asked_s = now_s

    def request_mode(self, custom_mode: int, mode_params: tuple[float, float, float], now_s: float) -> None:
        """DO_SET_MODE for the HEARTBEAT ``custom_mode`` (its ACK ACCEPTED counts as in that mode)."""
        self._requested_mode = custom_mode
        self.command(mavlink2.MAV_CMD_DO_SET_MODE, list(mode_params), now_s)

    def accepted(self, command: int) -> bool:
        return command in self._accepted

    def param_set(self, name: str, value: float, now_s: float) -> None:
        if self.clock_wall_s(now_s - self._param_sent_s) < COMMAND_RETRY_S:
            return
        self._param_sent_s = now_s
        self._send(mavlink2.MAVLink_param_set_message(self.sysid, 1, name.encode(), float(value),
                                                      mavlink2.MAV_PARAM_TYPE_REAL32))

    def params_set(self, params: list[tuple[str, float, bool]], now_s: float) -> None:
        """PARAM_SET of each ``(name, value, integer)``, all again only after ``COMMAND_RETRY_S``
        of wall time.  An integer goes as MAV_PARAM_TYPE_INT32, in PX4 byte-wise (its four bytes
        in the float field: ``Profile.bytewise_params``), in ArduPilot as the number."""
        if not params or self.clock_wall_s(now_s - self._param_sent_s) < COMMAND_RETRY_S:
            return
        self._param_sent_s = now_s
        for name, value, integer in params:
            if integer and self.profile.bytewise_params:
                wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            else:
                wire = float(value)
            self._send(mavlink2.MAVLink_param_set_message(
                self.sysid, 1, name.encode(), wire,
                mavlink2.MAV_PARAM_TYPE_INT32 if integer else mavlink2.MAV_PARAM_TYPE_REAL32))

    def configure(self, real_autopilot: bool) -> None:
        rate_us = int(1e6 * max(self.control_period_s, 1.0 / self.profile.max_telemetry_hz))
        requests = [(mavlink2.MAVLINK_MSG_ID_ATTITUDE, rate_us), (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate_us),
                    (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, int(1e6 / GLOBAL_POSITION_RATE_HZ)),
                    (mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME, 1_000_000)]
        if real_autopilot:
            requests += [(msg_id, 1_000_000) for msg_id in READINESS_MESSAGES]
        for msg_id, interval in requests:
            self._send(mavlink2.MAVLink_command_long_message(
                self.sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0))
        self.configured = True

    # ---------------------------------------------------------- what the autopilot says

    TAKES = ("HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE")

    def take(self, msg, now_s: float) -> str | None:
        """Take one message of a kind in ``TAKES`` from our autopilot; None if used, else the
        reason it was ignored (``not_pending``)."""
        kind = msg.get_type()
        view = self.view
        if kind == "HEARTBEAT":
            view.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            view.custom_mode = msg.custom_mode
            self.heartbeat = msg
            self.status.armed = view.armed
            self.status.in_mode = msg.custom_mode == self.profile.custom_mode
            self._watch_flight(now_s)
        elif kind == "SYS_STATUS":
            # (the health bit alone: PX4 sets it without the "present" bit; ArduPilot sets both)
            view.prearm_ok = bool(msg.onboard_control_sensors_health & PREARM_CHECK_BIT)
        elif kind == "GPS_RAW_INT":
            view.gps_fix_type = msg.fix_type
        elif kind == "PARAM_VALUE":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
            value = msg.param_value
            if self.profile.bytewise_params and msg.param_type in INTEGER_PARAM_TYPES:
                value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # (PX4: the int's own bytes)
            view.params[name] = value
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self._lines.warning(f"agent {self.sysid}: autopilot says "
                                f"[{enum_name('MAV_SEVERITY', msg.severity).removeprefix('MAV_SEVERITY_')}]: "
                                f"{text.rstrip(chr(0))}")
        elif kind == "COMMAND_ACK":
            if not self._pending or msg.command != self._pending[0]:
                return "not_pending"
            self.status.counters.acks += 1
            if msg.result in ACK_OK:
                self._accepted.add(msg.command)
                # Take the ACK as done; the next HEARTBEAT confirms (or undoes) it.
                if msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                    view.armed = self.status.armed = True
                elif msg.command == mavlink2.MAV_CMD_DO_SET_MODE and self._requested_mode is not None:
                    view.custom_mode = self._requested_mode
                    self.status.in_mode = view.custom_mode == self.profile.custom_mode
            else:
                self.status.counters.commands_refused += 1
                self._lines.warning(f"agent {self.sysid}: autopilot refused {enum_name('MAV_CMD', msg.command)}: "
                                    f"{enum_name('MAV_RESULT', msg.result)}")
        return None

    def position_seen(self, relative_altitude_m: float, amsl_m: float | None = None) -> None:
        """A GLOBAL_POSITION_INT with a position: its altitude above home (and above mean sea level)."""
        self.view.position_valid = True
        self.view.relative_altitude_m = relative_altitude_m
        if amsl_m is not None:
            self.view.home_amsl_m = amsl_m - relative_altitude_m

    # ---------------------------------------------------------- the sequence

    @property
    def phase(self) -> str:
        return self.status.phase

    def restart(self, was_flying: bool = False) -> None:
        """From the first step again (the autopilot link came back: it may have rebooted).  With
        ``was_flying`` (the link went while flying the law or while a pilot had the vehicle), an
        autopilot found armed in a mode we did not ask for is the pilot's: the agent yields
        instead of asking for its mode again."""
        self._resume_check = was_flying
        self._link_came_back = True
        self.heartbeat = None
        self.view = AutopilotView()
        self.configured = False
        self._pending = None
        self._accepted.clear()
        self._enter(0, None)

    def _enter(self, index: int, now_s: float | None) -> None:
        self.status.phase = self.steps[index].phase
        self.step_started_s = now_s if now_s is not None else -math.inf
        for later in self.steps[index:]:
            if later.phase == Phase.TAKEOFF:
                self._accepted.discard(mavlink2.MAV_CMD_NAV_TAKEOFF)

    def stream(self) -> str:
        """What setpoints to send now: ``law``, ``hold`` or ``none``."""
        index = self.index_of.get(self.status.phase)
        return "none" if index is None else self.steps[index].stream

    def advance(self, now_s: float) -> None:
        """Do the current step; go on while steps are done (several in one call), or back to a step
        a HEARTBEAT undid.  Call while the phase is a step other than ``flying``."""
        if self.status.phase != self._last_phase:
            self.step_started_s = now_s
            self._last_phase = self.status.phase
        index = self.index_of.get(self.status.phase)
        if index is None or self.steps[index].phase == FLYING:
            return
        if self._resume_check and self.heartbeat is not None:
            self._resume_check = False
            if self.view.armed and self.view.custom_mode != self.profile.custom_mode:
                self._yield(now_s, "after the link came back" if self._link_came_back else "before the agent started")
                return
        for earlier in range(index):
            holds = self.steps[earlier].holds
            if holds is not None and not holds(self):
                log.warning("agent %d: %s undone (HEARTBEAT armed %s, custom_mode %s): back to that step",
                            self.sysid, self.steps[earlier].phase, self.view.armed, self.view.custom_mode)
                index = earlier
                self._enter(index, now_s)
                self._last_phase = self.status.phase
                break
        while True:
            step = self.steps[index]
            if step.phase == FLYING:
                return
            if step.done(self):
                index += 1
                self._enter(index, now_s)
                self._last_phase = self.status.phase
                log.info("agent %d: %s done; now %s", self.sysid, step.phase, self.status.phase)
                continue
            step.act(self, now_s)
            if not step.done(self):
                return

    def setpoint_sent(self, now_s: float) -> None:
        self.last_setpoint_s = now_s

    # ---------------------------------------------------------- in flight: the pilot stays in charge

    def resume_at_mode(self, now_s: float) -> None:
        """Back to the mode step (and what follows it): the agent takes the vehicle again."""
        self._resume_check = False  # (deliberately: the pilot's mode has lasted retake_after_pilot_s)
        self._enter(self.index_of[Phase.MODE], now_s)

    def yield_to_pilot(self, now_s: float, when: str = "") -> None:
        """Someone else has the vehicle (a mode we did not ask for): setpoints stop, the pilot's now."""
        self._yield(now_s, when)

    def _yield(self, now_s: float, when: str = "") -> None:
        self._resume_check = False
        view = self.view
        self.status.phase = PILOT
        self.pilot_since_s = now_s
        self.pilot_mode = view.custom_mode
        self.status.counters.pilot_takeovers += 1
        what = mode_name(self.heartbeat) if view.armed else "disarmed"
        self._say(mavlink2.MAV_SEVERITY_WARNING,
                  f"{PILOT_TOOK_OVER}: {what}{f' {when}' if when else ''}; setpoints stop", True)

    def _watch_flight(self, now_s: float) -> None:
        view = self.view
        ours = view.custom_mode == self.profile.custom_mode
        if self.status.phase == FLYING:
            if ours and view.armed:
                return
            if self.clock_wall_s(now_s - self._mode_asked_s) < MODE_SETTLE_WALL_S:
                return  # (a HEARTBEAT sent before our own mode change took)
            if (view.armed and self.profile.leaves_mode_without_stream
                    and self.clock_wall_s(now_s - self.last_setpoint_s) > STALL_WALL_S):
                self._say(mavlink2.MAV_SEVERITY_WARNING,
                          f"autopilot left {self.profile.name}'s mode (now {mode_name(self.heartbeat)}) after our "
                          "setpoints stopped: asking again", False)
                self._enter(self.index_of[Phase.MODE], now_s)
                return
            self._yield(now_s)
        elif self.status.phase == PILOT:
            if ours and view.armed:
                self.status.phase = FLYING
                self.pilot_since_s = None
                self._say(mavlink2.MAV_SEVERITY_NOTICE, "pilot handed back: flying the law again", True)
            elif (self.retake_after_pilot_s is not None and self.pilot_since_s is not None
                  and self.clock_wall_s(now_s - self.pilot_since_s) >= self.retake_after_pilot_s):
                self._say(mavlink2.MAV_SEVERITY_NOTICE,
                          f"retaking after {self.retake_after_pilot_s:g} s of the pilot's mode", True)
                self.pilot_since_s = None
                self._enter(self.index_of[Phase.MODE], now_s)


GLOBAL_POSITION_RATE_HZ = 5.0


def explain(profile) -> str:
    """The profile's start-up as text: one line per step (phase, proof, on refusal, setpoints)."""
    lines = [f"start-up of profile {profile.name}:"]
    for k, step in enumerate(profile.start_up_steps(), 1):
        lines.append(f"  {k}. {step.phase}: done when {step.proof}; refusal: {step.on_refusal or '-'}; "
                     f"setpoints: {step.stream}")
    return "\n".join(lines)
