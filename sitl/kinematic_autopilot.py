"""The kinematic autopilot emulator: one simulated constant-speed aircraft that speaks MAVLink 2
like a PX4 autopilot.  This module is the logic (no sockets); ``sitl.vehicle_process`` runs it.

Identity: sysid = ``--sysid``, compid 1 (MAV_COMP_ID_AUTOPILOT1), HEARTBEAT type
MAV_TYPE_FIXED_WING, autopilot MAV_AUTOPILOT_PX4, PX4's custom-mode encoding
(``main_mode << 16 | sub_mode << 24``) so that MAVSDK, MAVProxy and QGroundControl name its modes.

What it sends, per link, at rates in mission time (changed per link by MAV_CMD_SET_MESSAGE_INTERVAL):

    HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, SYSTEM_TIME 1 Hz, ATTITUDE 10 Hz,
    LOCAL_POSITION_NED 10 Hz, GLOBAL_POSITION_INT 10 Hz, POSITION_TARGET_LOCAL_NED 10 Hz (the
    setpoint being flown: velocity along the heading, yaw_rate = the commanded turn, NED, after
    the turn-rate limit; as PX4 reports it); STATUSTEXT on events.

What it answers (anything for another sysid/compid is ignored):

    COMMAND_LONG / COMMAND_INT -> COMMAND_ACK, always:
        COMPONENT_ARM_DISARM (400)          arm / disarm
        DO_SET_MODE (176)                   OFFBOARD (6), AUTO_LOITER (4, 3) or AUTO_RTL (4, 5)
        SET_MESSAGE_INTERVAL (511)          per-link rate; -1 stops, 0 restores the default
        GET_MESSAGE_INTERVAL (510)          + MESSAGE_INTERVAL
        REQUEST_MESSAGE (512)               HOME_POSITION, GPS_GLOBAL_ORIGIN, AUTOPILOT_VERSION, any
                                            telemetry above
        GET_HOME_POSITION (410), REQUEST_AUTOPILOT_CAPABILITIES (520)
        anything else                       MAV_RESULT_UNSUPPORTED
    SET_MODE                                as DO_SET_MODE
    PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE (REAL32 parameters)
    MISSION_REQUEST_LIST -> MISSION_COUNT 0 (no mission: ground stations don't stall)
    SET_POSITION_TARGET_LOCAL_NED           yaw_rate (any type_mask with bit 11 clear, LOCAL_NED
                                            or BODY_NED frames); without yaw_rate, a velocity
                                            setpoint steers onto the velocity's course
    SET_ATTITUDE_TARGET                     bank phi from the quaternion -> yaw rate g tan(phi)/V
                                            (coordinated turn); also ArduPlane's roll-only form
                                            (type_mask 198: bit 7 set, bit 0 clear, bits 1-2 set,
                                            which ArduPlane reads as "the quaternion's roll
                                            alone"); or the body yaw rate if the attitude is ignored

The aircraft flies at constant speed ``SIM_SPEED``: setpoint velocities set the course, never the
speed.  Disarmed, it sits at its start.  Armed, it loiters (a clockwise circle of radius
``NAV_LOITER_RAD``) until switched to OFFBOARD, where it turns at the commanded rate (clipped to
``SIM_TURN_MAX``, through the first-order lag ``SIM_TAU``).  If setpoints stop for longer than
``COM_OF_LOSS_T`` (default 3 s), it falls back to loiter, says so in HEARTBEAT and STATUSTEXT, and
resumes OFFBOARD when setpoints return.  In AUTO_RTL it flies to its HOME_POSITION (the mission
frame's origin) and circles it clockwise at ``NAV_LOITER_RAD``.

Bad input.  :meth:`KinematicAutopilot.handle_counted` says what it did with each message (a
``vehicle_agent.links.Verdict``: used, ignored, or rejected with a reason) and nothing it
refuses reaches the state: a command whose parameters are not finite or out of their range is
DENIED (ARM_DISARM takes param1 0 or 1; modes 0-255; message ids 0-2^24; a message interval is
-1, 0, or 1 us to an hour), a PARAM_SET outside the parameter's range (NaN and infinities
included) leaves it unchanged, and a setpoint with a non-finite value, or a turn rate or velocity
beyond ``ABSURD_SETPOINT`` (no aircraft turns at 10^4 rad/s), or an attitude quaternion that is
not a unit one (``QUATERNION_NORM_TOLERANCE``), is refused rather than clipped or normalised;
within that, turn rates are clipped to ``SIM_TURN_MAX``.  STATUSTEXT warnings caused by input
(unknown or read-only parameter, out of range, OFFBOARD refused) are sent at most once per
``INPUT_WARNING_PERIOD_S`` of mission time per kind (the rest are counted), so a flood of bad
requests is not echoed to every link.

Frames: the physics runs in the mission frame (``vehicle_agent.frames``); LOCAL_POSITION_NED is
relative to the vehicle's "EKF origin", its start point rounded to the 1e-7 degree grid of
GPS_GLOBAL_ORIGIN (sent on REQUEST_MESSAGE), as a real autopilot's local frame is: origin plus
local position is then exact, while GLOBAL_POSITION_INT (from the mission home, flat earth) is
quantised to 1e-7 degree (about 1.1 cm north, 0.75 cm east at 47 degrees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl.dynamics import LagCoefficients, step
from sitl.guidance import COURSE_GAIN_1_S, LOITER_RADIUS_M, loiter_turn_rate, orbit_turn_rate
from vehicle_agent import frames
from vehicle_agent.links import USED, Verdict, ignored, rejected
from vehicle_agent.conventions import GRAVITY_M_S2
from vehicle_agent.flight_modes import PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MODE_NAMES, PX4_SUB_AUTO_LOITER, \
    PX4_SUB_AUTO_RTL



#: Default telemetry: message id -> rate (Hz, mission time).
DEFAULT_RATES_HZ = {
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
}

YAW_RATE_IGNORE = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
VELOCITY_IGNORE = (
    mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
BODY_FRAMES = {mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED, mavlink2.MAV_FRAME_BODY_FRD}
LOCAL_FRAMES = {mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_OFFSET_NED, mavlink2.MAV_FRAME_LOCAL_FRD}
#: Setpoint turn rates (rad/s) and velocities (m/s) beyond this magnitude are refused, not clipped.
ABSURD_SETPOINT = 1e4
#: An attitude quaternion is a unit quaternion: one whose norm is further from 1 is refused.
QUATERNION_NORM_TOLERANCE = 0.1
#: Longest message interval accepted (us): an hour.
MAX_INTERVAL_US = 3.6e9
#: Input-caused STATUSTEXT warnings: at most one per kind per this many mission seconds.
INPUT_WARNING_PERIOD_S = 1.0

#: ArduPlane's reading of SET_ATTITUDE_TARGET's type_mask: with bit 7 set, bits 0-2 clear mean "use
#: this axis of the quaternion"; 0b10000110 of bits 7 and 0-2 is the roll alone (type_mask 198).
ARDUPLANE_AXES_MASK = 0b10000111
ARDUPLANE_ROLL_ONLY = 0b10000110


@dataclass
class Parameter:
    value: float
    minimum: float
    maximum: float
    description: str
    writable: bool = True


@dataclass
class VehicleConfig:
    """Everything a simulated aircraft starts with (from flags or a mission file)."""

    sysid: int = 1
    speed_m_s: float = 1.0
    tau_s: float = 0.0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    altitude_m: float = 50.0
    start_position_m: complex = 0j
    start_heading_rad: float = 0.0
    physics_rate_hz: float = 100.0
    max_turn_rate_rad_s: float = 3.0
    setpoint_timeout_s: float = 3.0
    loiter_radius_m: float = LOITER_RADIUS_M


@dataclass
class LinkSession:
    """Per-link telemetry schedule: message id -> interval (mission s; None = off) and next due."""

    interval_s: dict[int, float | None] = field(default_factory=lambda: {k: 1.0 / v for k, v in DEFAULT_RATES_HZ.items()})
    next_due_s: dict[int, float] = field(default_factory=dict)

    def due(self, now_s: float) -> list[int]:
        ready = []
        for msg_id, interval in self.interval_s.items():
            if interval is None:
                continue
            nxt = self.next_due_s.get(msg_id, -math.inf)
            if now_s >= nxt:
                ready.append(msg_id)
                # Keep the phase unless we fell far behind (e.g. after a pause).
                self.next_due_s[msg_id] = nxt + interval if now_s - nxt < interval else now_s + interval
        return ready

    def next_event_s(self) -> float:
        times = [t for k, t in self.next_due_s.items() if self.interval_s.get(k) is not None]
        return min(times) if times else math.inf


class KinematicAutopilot:
    """State machine + physics of one aircraft.  Feed it messages with :meth:`handle`, move its
    world with :meth:`advance_to`, and ask :meth:`telemetry` for what a link is due."""

    def __init__(self, config: VehicleConfig, boot_time_s: float, epoch_unix_s: float = 0.0) -> None:
        self.config = config
        self.sysid = config.sysid
        self.boot_time_s = boot_time_s
        self.epoch_unix_s = epoch_unix_s  # UNIX time of mission time 0 (SYSTEM_TIME, HOME_POSITION)
        self.params: dict[str, Parameter] = {
            "SIM_SPEED": Parameter(config.speed_m_s, 0.01, 100.0, "airspeed, m/s (constant)"),
            "SIM_TAU": Parameter(config.tau_s, 0.0, 30.0, "steering lag time constant, s (0 = ideal)"),
            "SIM_TURN_MAX": Parameter(config.max_turn_rate_rad_s, 0.01, 20.0, "turn-rate limit, rad/s"),
            "COM_OF_LOSS_T": Parameter(config.setpoint_timeout_s, 0.1, 60.0, "setpoint timeout before loiter, s"),
            "NAV_LOITER_RAD": Parameter(config.loiter_radius_m, 1.0, 1000.0, "loiter radius, m"),
            "SIM_RATE_HZ": Parameter(config.physics_rate_hz, 100.0, 1000.0, "physics rate, Hz of mission time", False),
            "MAV_SYS_ID": Parameter(float(config.sysid), 1.0, 255.0, "system id", False),
        }
        self.position_m = complex(config.start_position_m)
        #: The EKF origin: the start point on GPS_GLOBAL_ORIGIN's 1e-7 degree grid, and where
        #: that is in the mission frame (LOCAL_POSITION_NED is relative to it).
        origin_lat, origin_lon = frames.local_to_global(self.position_m, config.home_lat_deg, config.home_lon_deg)
        self.origin_lat_e7, self.origin_lon_e7 = int(round(float(origin_lat) * 1e7)), int(round(float(origin_lon) * 1e7))
        self.origin_m = complex(frames.global_to_local(self.origin_lat_e7 / 1e7, self.origin_lon_e7 / 1e7,
                                                       config.home_lat_deg, config.home_lon_deg))
        self.heading_rad = float(config.start_heading_rad)
        self.turn_rate_rad_s = 0.0
        self.time_s = boot_time_s
        self.armed = False
        self.mode = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
        self.resume_offboard = False
        self.setpoint_turn_rate_rad_s: float | None = None
        self.setpoint_course_rad: float | None = None
        self.last_setpoint_s = -math.inf
        self.counters: dict[str, int] = {"setpoints": 0, "setpoints_unsupported": 0, "commands": 0,
                                         "commands_unsupported": 0, "commands_denied": 0, "params_refused": 0,
                                         "ignored_other_target": 0, "unhandled": 0, "setpoint_timeouts": 0,
                                         "warnings_suppressed": 0}
        self.pending_statustext: list[tuple[int, str]] = []
        self._last_warning_s: dict[str, float] = {}
        self._lag = LagCoefficients(config.tau_s, 1.0 / config.physics_rate_hz)
        self._lag_tau = config.tau_s

    # ---------------------------------------------------------------- physics

    @property
    def speed_m_s(self) -> float:
        return self.params["SIM_SPEED"].value

    @property
    def dt_s(self) -> float:
        return 1.0 / self.params["SIM_RATE_HZ"].value

    @property
    def mode_name(self) -> str:
        return PX4_MODE_NAMES.get(self.mode, f"MODE_{self.mode[0]}_{self.mode[1]}")

    def commanded_turn_rate_rad_s(self) -> float:
        """What the physics is asked to turn at now (mission frame, left positive)."""
        if not self.armed:
            return 0.0
        if self.mode == (PX4_MAIN_OFFBOARD, 0):
            if self.setpoint_turn_rate_rad_s is not None:
                command = self.setpoint_turn_rate_rad_s
            elif self.setpoint_course_rad is not None:
                command = COURSE_GAIN_1_S * float(frames.wrap_pi(self.setpoint_course_rad - self.heading_rad))
            else:
                command = 0.0
        elif self.mode == (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL):
            # HOME_POSITION: the mission frame's origin
            command = float(orbit_turn_rate(self.position_m, self.heading_rad, 0j, self.speed_m_s,
                                            self.params["NAV_LOITER_RAD"].value))
        else:
            command = float(loiter_turn_rate(self.speed_m_s, self.params["NAV_LOITER_RAD"].value))
        limit = self.params["SIM_TURN_MAX"].value
        return min(max(command, -limit), limit)

    def advance_to(self, now_s: float) -> None:
        """Integrate exactly up to ``now_s`` (mission time): whole physics steps, then the partial
        step that ends at ``now_s``, so a setpoint takes effect at the instant it arrives (not at
        the next step boundary, which would add up to one step of actuation delay).  Motion starts
        at mission time 0 exactly; before it, and while disarmed, the aircraft holds its state."""
        tau = self.params["SIM_TAU"].value
        if tau != self._lag_tau:
            self._lag, self._lag_tau = LagCoefficients(tau, self.dt_s), tau
        dt = self.dt_s
        while self.time_s < now_s:
            start = self.time_s
            end = 0.0 if start < 0.0 < min(start + dt, now_s) else min(start + dt, now_s)
            if start >= 0.0 and self.armed:
                self._check_setpoint_timeout(start)
                lag = self._lag if end == start + dt else LagCoefficients(tau, end - start)
                position, heading, turn_rate = step(
                    np.asarray(self.position_m), np.asarray(self.heading_rad), np.asarray(self.turn_rate_rad_s),
                    self.commanded_turn_rate_rad_s(), self.speed_m_s, lag,
                )
                self.position_m, self.heading_rad, self.turn_rate_rad_s = complex(position), float(heading), float(turn_rate)
            self.time_s = end

    def _check_setpoint_timeout(self, now_s: float) -> None:
        timeout = self.params["COM_OF_LOSS_T"].value
        if self.mode == (PX4_MAIN_OFFBOARD, 0) and now_s - self.last_setpoint_s > timeout:
            self.mode = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
            self.resume_offboard = True
            self.counters["setpoint_timeouts"] += 1
            self._say(mavlink2.MAV_SEVERITY_WARNING, f"Setpoints lost for {timeout:g} s: loitering")

    def _say(self, severity: int, text: str) -> None:
        self.pending_statustext.append((severity, text[:50]))

    def _warn_input(self, kind: str, text: str, now_s: float) -> None:
        """A warning caused by input: sent at most once per ``INPUT_WARNING_PERIOD_S`` per kind."""
        if now_s - self._last_warning_s.get(kind, -math.inf) < INPUT_WARNING_PERIOD_S:
            self.counters["warnings_suppressed"] += 1
            return
        self._last_warning_s[kind] = now_s
        self._say(mavlink2.MAV_SEVERITY_WARNING, text)

    # ---------------------------------------------------------------- messages in

    def handle(self, msg, session: LinkSession, now_s: float) -> list:
        """React to one received message; returns the replies for the link it came on."""
        return self.handle_counted(msg, session, now_s)[0]

    def handle_counted(self, msg, session: LinkSession, now_s: float) -> tuple[list, Verdict]:
        """React to one received message: ``(replies for the link it came on, what was done
        with it)``.  Handlers return their replies and raise :class:`_Refused` to reject (the
        replies it carries, e.g. a DENIED ack, are still sent)."""
        kind = msg.get_type()
        target_system = getattr(msg, "target_system", None)
        if target_system not in (None, 0, self.sysid):
            self.counters["ignored_other_target"] += 1
            return [], ignored("other_target")
        target_component = getattr(msg, "target_component", None)
        if target_component not in (None, 0, mavlink2.MAV_COMP_ID_AUTOPILOT1):
            self.counters["ignored_other_target"] += 1
            return [], ignored("other_target")
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            self.counters["unhandled"] += 1
            return [], ignored("unhandled")
        try:
            return handler(msg, session, now_s), USED
        except _Refused as refusal:
            if refusal.reason == "bad_setpoint":
                self.counters["setpoints_unsupported"] += 1
            return refusal.replies, rejected(refusal.reason)

    def _on_command_long(self, msg, session: LinkSession, now_s: float) -> list:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg.command, params, session, now_s)

    def _on_command_int(self, msg, session: LinkSession, now_s: float) -> list:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        return self._command(msg.command, params, session, now_s)

    def _command(self, command: int, p: list[float], session: LinkSession, now_s: float) -> list:
        self.counters["commands"] += 1
        extra: list = []
        result = mavlink2.MAV_RESULT_ACCEPTED
        try:
            if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                if p[0] not in (0.0, 1.0):
                    raise _Refused("bad_params")
                self._set_armed(p[0] == 1.0)
            elif command == mavlink2.MAV_CMD_DO_SET_MODE:
                modes = [_integer(value, 0, 255) for value in p[:3]]
                result = self._set_mode(*modes, now_s)
            elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(session, _integer(p[0], 0, 0xFFFFFF), _interval_us(p[1]), now_s)
            elif command == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
                msg_id = _integer(p[0], 0, 0xFFFFFF)
                interval = session.interval_s.get(msg_id)
                extra.append(mavlink2.MAVLink_message_interval_message(msg_id, -1 if interval is None else int(interval * 1e6)))
            elif command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
                reply = self.message(_integer(p[0], 0, 0xFFFFFF), now_s)
                if reply is None:
                    result = mavlink2.MAV_RESULT_DENIED
                else:
                    extra.append(reply)
            elif command == mavlink2.MAV_CMD_GET_HOME_POSITION:
                extra.append(self.message(mavlink2.MAVLINK_MSG_ID_HOME_POSITION, now_s))
            elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                extra.append(self.message(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now_s))
            else:
                self.counters["commands_unsupported"] += 1
                raise _Refused("unsupported_command", mavlink2.MAV_RESULT_UNSUPPORTED)
        except _Refused as refusal:
            if refusal.result == mavlink2.MAV_RESULT_DENIED:
                self.counters["commands_denied"] += 1
            refusal.replies = [mavlink2.MAVLink_command_ack_message(command, refusal.result, 0, 0, 0, 0)]
            raise
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, 0, 0)
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            self.counters["commands_denied"] += 1
            raise _Refused("command_refused", result, [ack] + extra)
        return [ack] + extra

    def _set_armed(self, armed: bool) -> None:
        if armed != self.armed:
            self.armed = armed
            if not armed:
                self.turn_rate_rad_s = 0.0
            self._say(mavlink2.MAV_SEVERITY_INFO, "Armed" if armed else "Disarmed")

    def _set_mode(self, base_mode: int, main_mode: int, sub_mode: int, now_s: float) -> int:
        if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink2.MAV_RESULT_DENIED
        if main_mode == PX4_MAIN_OFFBOARD:
            if now_s - self.last_setpoint_s > self.params["COM_OF_LOSS_T"].value:
                self._warn_input("offboard", "Offboard refused: no setpoint stream", now_s)
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            new = (PX4_MAIN_OFFBOARD, 0)
        elif main_mode == PX4_MAIN_AUTO and sub_mode in (0, PX4_SUB_AUTO_LOITER):
            new = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
        elif main_mode == PX4_MAIN_AUTO and sub_mode == PX4_SUB_AUTO_RTL:
            new = (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL)
        else:
            return mavlink2.MAV_RESULT_DENIED
        self.resume_offboard = False
        if new != self.mode:
            self.mode = new
            self._say(mavlink2.MAV_SEVERITY_INFO, f"Mode {self.mode_name}")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _set_interval(self, session: LinkSession, msg_id: int, interval_us: float, now_s: float) -> int:
        if msg_id not in DEFAULT_RATES_HZ:
            return mavlink2.MAV_RESULT_DENIED
        if interval_us < 0:
            session.interval_s[msg_id] = None
        elif interval_us == 0:
            session.interval_s[msg_id] = 1.0 / DEFAULT_RATES_HZ[msg_id]
        else:
            session.interval_s[msg_id] = max(interval_us * 1e-6, 1e-3)
        session.next_due_s[msg_id] = now_s
        return mavlink2.MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg, session: LinkSession, now_s: float) -> list:
        main_mode = (msg.custom_mode >> 16) & 0xFF
        sub_mode = (msg.custom_mode >> 24) & 0xFF
        if self._set_mode(msg.base_mode | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode, sub_mode,
                          now_s) != mavlink2.MAV_RESULT_ACCEPTED:
            raise _Refused("mode_refused")
        return []

    def _on_param_request_list(self, msg, session: LinkSession, now_s: float) -> list:
        return [self._param_value(name) for name in self.params]

    def _on_param_request_read(self, msg, session: LinkSession, now_s: float) -> list:
        name = _param_name(msg.param_id)
        names = list(self.params)
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                raise _Refused("unknown_param")
            name = names[msg.param_index]
        if name not in self.params:
            raise _Refused("unknown_param")
        return [self._param_value(name)]

    def _on_param_set(self, msg, session: LinkSession, now_s: float) -> list:
        name = _param_name(msg.param_id)
        param = self.params.get(name)
        if param is None:
            self.counters["params_refused"] += 1
            self._warn_input("unknown_param", f"Unknown parameter {name}", now_s)
            raise _Refused("unknown_param")
        value = float(msg.param_value)
        reason = None
        if not param.writable:
            reason = "read_only"
            self._warn_input(f"read_only {name}", f"{name} is read-only", now_s)
        elif not (math.isfinite(value) and param.minimum <= value <= param.maximum):
            reason = "param_out_of_range"
            self._warn_input(f"range {name}", f"{name} must be in [{param.minimum:g}, {param.maximum:g}]", now_s)
        else:
            param.value = value
            return [self._param_value(name)]
        self.counters["params_refused"] += 1
        raise _Refused(reason, replies=[self._param_value(name)])  # the unchanged value, as PX4 does

    def _param_value(self, name: str):
        names = list(self.params)
        return mavlink2.MAVLink_param_value_message(
            name.encode(), self.params[name].value, mavlink2.MAV_PARAM_TYPE_REAL32, len(names), names.index(name)
        )

    def _on_mission_request_list(self, msg, session: LinkSession, now_s: float) -> list:
        return [mavlink2.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                       getattr(msg, "mission_type", 0))]

    def _on_set_position_target_local_ned(self, msg, session: LinkSession, now_s: float) -> list:
        mask = msg.type_mask
        if not mask & YAW_RATE_IGNORE:
            self._accept_setpoint(now_s, turn_rate=float(frames.yaw_rate_to_turn_rate(_sane(msg.yaw_rate))))
        elif not mask & VELOCITY_IGNORE and (msg.vx or msg.vy):
            course_yaw = math.atan2(_sane(msg.vy), _sane(msg.vx))
            if msg.coordinate_frame in BODY_FRAMES:
                course_yaw += float(frames.heading_to_yaw(self.heading_rad))
            elif msg.coordinate_frame not in LOCAL_FRAMES:
                self._bad_setpoint()
            self._accept_setpoint(now_s, course=float(frames.yaw_to_heading(course_yaw)))
        else:
            self._bad_setpoint()
        return []

    def _on_set_attitude_target(self, msg, session: LinkSession, now_s: float) -> list:
        mask = msg.type_mask
        speed = self.speed_m_s
        if not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE or mask & ARDUPLANE_AXES_MASK == ARDUPLANE_ROLL_ONLY:
            norm = math.hypot(*msg.q)  # (no overflow for huge components)
            if not abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE:  # (NaN fails too)
                self._bad_setpoint()
            w, x, y, z = (v / norm for v in msg.q)
            roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
            roll = max(min(roll, math.radians(89.0)), math.radians(-89.0))
            yaw_rate = GRAVITY_M_S2 * math.tan(roll) / speed  # coordinated turn
        elif not mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            yaw_rate = _sane(msg.body_yaw_rate)
        else:
            self._bad_setpoint()
        self._accept_setpoint(now_s, turn_rate=float(frames.yaw_rate_to_turn_rate(yaw_rate)))
        return []

    def _accept_setpoint(self, now_s: float, turn_rate: float | None = None, course: float | None = None) -> None:
        self.counters["setpoints"] += 1
        self.setpoint_turn_rate_rad_s = turn_rate
        self.setpoint_course_rad = course
        self.last_setpoint_s = now_s
        if self.resume_offboard and self.mode != (PX4_MAIN_OFFBOARD, 0):
            self.mode = (PX4_MAIN_OFFBOARD, 0)
            self.resume_offboard = False
            self._say(mavlink2.MAV_SEVERITY_INFO, "Setpoints resumed: OFFBOARD")

    @staticmethod
    def _bad_setpoint() -> None:
        raise _Refused("bad_setpoint")

    # ---------------------------------------------------------------- messages out

    def telemetry(self, session: LinkSession, now_s: float) -> list:
        """Messages due on a link now, then any pending STATUSTEXT (the caller sends those to
        every link and clears them)."""
        return [m for m in (self.message(msg_id, now_s) for msg_id in session.due(now_s)) if m is not None]

    def take_statustexts(self) -> list:
        texts = [mavlink2.MAVLink_statustext_message(severity, text.encode()) for severity, text in self.pending_statustext]
        self.pending_statustext.clear()
        return texts

    def boot_ms(self, now_s: float) -> int:
        """Milliseconds since boot of a mission instant.  State messages (ATTITUDE, positions)
        are stamped with the physics time of the state they carry, so that a receiver that maps
        boot time to mission time with SYSTEM_TIME knows exactly when the state was true."""
        return max(0, int(round((now_s - self.boot_time_s) * 1000.0))) & 0xFFFFFFFF

    def message(self, msg_id: int, now_s: float):
        """Build telemetry message ``msg_id`` from the current state (None if we don't have it)."""
        builder: Callable | None = {
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }.get(msg_id)
        return builder(now_s) if builder else None

    def _heartbeat(self, now_s: float):
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED if self.mode[0] == PX4_MAIN_OFFBOARD else mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        custom = (self.mode[0] << 16) | (self.mode[1] << 24)
        status = mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_PX4,
                                                  base, custom, status, 3)

    def _sys_status(self, now_s: float):
        sensors = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
        # No fence here: its bit neither present nor enabled, but healthy, as ArduPilot reports a fence
        # that has not failed (ground stations announce "fence breach" when the health bit is clear:
        # MAVProxy did, the moment it connected to this SITL).
        health = sensors | mavlink2.MAV_SYS_STATUS_GEOFENCE
        return mavlink2.MAVLink_sys_status_message(sensors, sensors, health, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0)

    def _system_time(self, now_s: float):
        return mavlink2.MAVLink_system_time_message(self.clock_unix_us(now_s), self.boot_ms(now_s))

    def _ned_velocity(self) -> tuple[float, float]:
        velocity = self.speed_m_s * np.exp(1j * self.heading_rad) if self.armed and self.time_s >= 0 else 0j
        return float(velocity.imag), float(velocity.real)  # north, east

    def _attitude(self, now_s: float):
        yaw_rate = float(frames.turn_rate_to_yaw_rate(self.turn_rate_rad_s))
        roll = math.atan(self.speed_m_s * yaw_rate / GRAVITY_M_S2) if self.armed else 0.0
        return mavlink2.MAVLink_attitude_message(self.boot_ms(self.time_s), roll, 0.0, float(frames.heading_to_yaw(self.heading_rad)),
                                                 0.0, 0.0, yaw_rate)

    def _local_position(self, now_s: float):
        north, east = frames.mission_to_ned(self.position_m - self.origin_m)
        vn, ve = self._ned_velocity()
        return mavlink2.MAVLink_local_position_ned_message(self.boot_ms(self.time_s), float(north), float(east),
                                                           -self.config.altitude_m, vn, ve, 0.0)

    def _global_position(self, now_s: float):
        lat, lon = frames.local_to_global(self.position_m, self.config.home_lat_deg, self.config.home_lon_deg)
        vn, ve = self._ned_velocity()
        hdg = int(round(math.degrees(float(frames.heading_to_yaw(self.heading_rad))) * 100)) % 36000
        return mavlink2.MAVLink_global_position_int_message(
            self.boot_ms(self.time_s), int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
            int(round((self.config.home_alt_m + self.config.altitude_m) * 1000)), int(round(self.config.altitude_m * 1000)),
            int(round(vn * 100)), int(round(ve * 100)), 0, hdg)

    def _position_target(self, now_s: float):
        vn, ve = self._ned_velocity()
        yaw_rate = float(frames.turn_rate_to_yaw_rate(self.commanded_turn_rate_rad_s()))
        return mavlink2.MAVLink_position_target_local_ned_message(
            self.boot_ms(now_s), mavlink2.MAV_FRAME_LOCAL_NED, 1479, 0.0, 0.0, 0.0, vn, ve, 0.0, 0.0, 0.0, 0.0,
            0.0, yaw_rate)

    def _home_position(self, now_s: float):
        north, east = frames.mission_to_ned(-self.origin_m)  # home in the local frame
        return mavlink2.MAVLink_home_position_message(
            int(round(self.config.home_lat_deg * 1e7)), int(round(self.config.home_lon_deg * 1e7)),
            int(round(self.config.home_alt_m * 1000)), float(north), float(east), 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(self.clock_unix_us(now_s)))

    def _gps_global_origin(self, now_s: float):
        return mavlink2.MAVLink_gps_global_origin_message(self.origin_lat_e7, self.origin_lon_e7,
                                                          int(round(self.config.home_alt_m * 1000)),
                                                          int(self.clock_unix_us(now_s)))

    def clock_unix_us(self, now_s: float) -> int:
        return int((self.epoch_unix_s + now_s) * 1e6)

    def _autopilot_version(self, now_s: float):
        caps = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        version = (0 << 24) | (1 << 16) | (0 << 8) | 255  # swarmtrack SITL 0.1.0, release
        return mavlink2.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)


class _Refused(Exception):
    """A message the autopilot refuses: ``reason`` (its counter), the COMMAND_ACK ``result`` it
    earns if it is a command, and the ``replies`` still sent."""

    def __init__(self, reason: str, result: int = mavlink2.MAV_RESULT_DENIED, replies: list | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.result = result
        self.replies = replies or []


def _integer(value: float, low: int, high: int) -> int:
    """A command parameter that must be an integer in [low, high]; else the command is DENIED."""
    if not (math.isfinite(value) and low <= value <= high and value == int(value)):
        raise _Refused("bad_params")
    return int(value)


def _interval_us(value: float) -> float:
    """SET_MESSAGE_INTERVAL's param2: -1 (off), 0 (default) or 1 us ... ``MAX_INTERVAL_US``."""
    if not (value in (-1.0, 0.0) or 1.0 <= value <= MAX_INTERVAL_US):
        raise _Refused("bad_params")
    return value


def _sane(value) -> float:
    """A setpoint value: finite and within ``ABSURD_SETPOINT``, else the setpoint is refused."""
    value = float(value)
    if not abs(value) <= ABSURD_SETPOINT:
        raise _Refused("bad_setpoint")
    return value


def _param_name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0].strip()
