"""Autopilot profiles: how a turn-rate command becomes what a given autopilot takes.

A profile (one :class:`Profile` subclass per autopilot, one registry ``PROFILES``) says which mode
to ask for, which start-up steps bring the vehicle there (built from ``vehicle_agent.startup``'s
steps), how to read its telemetry, and how to encode a turn-rate setpoint (mission frame, rad/s,
left positive) at the vehicle's speed V:

    kinematic         our SITL (PX4 custom modes): SET_POSITION_TARGET_LOCAL_NED, BODY_NED,
                      type_mask 1479 (velocity + yaw rate), forward speed V, yaw_rate = -u;
                      OFFBOARD via DO_SET_MODE(custom, 6)
    px4-copter (px4)  PX4 multicopter OFFBOARD: LOCAL_NED, type_mask 1475: velocity V along the
                      heading, yaw rate, and the altitude as position z = -altitude_m (velocity-only
                      setpoints let PX4's altitude drift: 3.6 m in 20 s); a hold setpoint (a
                      hover over where the hold began, at the altitude) streams before the mode
                      switch, through the climb and until mission time 0
    px4-plane         PX4 fixed-wing OFFBOARD: SET_ATTITUDE_TARGET, type_mask 7: the coordinated
                      bank, the agent's pitch altitude hold and a fixed throttle (PX4's fixed-wing
                      attitude setpoint bypasses its TECS); measured: 20 deg of roll turned at 97 %
                      of the coordinated rate
    ardupilot-copter  GUIDED (custom mode 4), take-off to the altitude first;
                      SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, velocity V along the heading
                      (north = V cos yaw, east = V sin yaw) plus yaw_rate, type_mask 1479
    ardupilot-plane   GUIDED (custom mode 15) after its TAKEOFF mode; SET_ATTITUDE_TARGET with the
                      bank phi = atan(V * r / g) as the quaternion's roll alone (type_mask 198:
                      ArduPlane keeps pitch, throttle and rudder, so its TECS holds altitude and
                      airspeed), r = u / (the airframe's measured ratio of flown to coordinated
                      turn rate: ArduPlane SITL's plane slips, 0.62-0.71; ``TurnRateRatio``)

Measurements and the reasons are in docs/autopilots.md.  Encoders are pure:
``setpoint(turn_rate_rad_s, heading_rad, speed_m_s, target_system, altitude_m=..., measured_altitude_m=...)``
returns one pymavlink message; tests decode each profile's bytes back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent import frames
from vehicle_agent.conventions import AUTOPILOT_COMPID, GRAVITY_M_S2
from vehicle_agent.flight_modes import ARDUCOPTER_GUIDED, ARDUCOPTER_LAND, ARDUCOPTER_LOITER, ARDUCOPTER_RTL, \
    ARDUPLANE_GUIDED, ARDUPLANE_LOITER, ARDUPLANE_RTL, ARDUPLANE_TAKEOFF, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_RTL, \
    PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_OFFBOARD, PX4_SUB_AUTO_LAND, PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_RTL, \
    set_mode_params
from vehicle_agent.startup import Phase, Step, arm_step, climb_step, configure_step, flying_step, mode_step, param_step, \
    ready_step, takeoff_command_step

VELOCITY_YAW_RATE_MASK = 1479  # use vx, vy, vz and yaw_rate; ignore position, acceleration, yaw
#: use z, vx, vy, vz (0: feed-forward) and yaw_rate; ignore x, y, acceleration, yaw
VELOCITY_ALTITUDE_YAW_RATE_MASK = 1475
#: use x, y, z and yaw; ignore velocity, acceleration and yaw rate (a hover over a point)
POSITION_YAW_MASK = 2552
#: SET_ATTITUDE_TARGET type_mask 198 = 0b11000110: ArduPlane takes the quaternion's roll alone
#: (pitch, yaw and throttle stay the autopilot's); see ``_bank_attitude``.
ARDUPLANE_ROLL_ONLY_MASK = 198


def _body_velocity_yaw_rate(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int,
                            altitude_m: float = 0.0, **_):
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_BODY_NED, VELOCITY_YAW_RATE_MASK,
        0.0, 0.0, 0.0, speed_m_s, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, frames.turn_rate_to_yaw_rate_one(turn_rate_rad_s))


def _local_velocity_yaw_rate(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int,
                             altitude_m: float = 0.0, **_):
    yaw = frames.heading_to_yaw_one(heading_rad)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED, VELOCITY_YAW_RATE_MASK,
        0.0, 0.0, 0.0, speed_m_s * math.cos(yaw), speed_m_s * math.sin(yaw), 0.0, 0.0, 0.0, 0.0, 0.0,
        frames.turn_rate_to_yaw_rate_one(turn_rate_rad_s))


def bank_angle_rad(turn_rate_rad_s: float, speed_m_s: float) -> float:
    """Coordinated-turn bank for a mission-frame turn rate: phi = atan(V * yaw_rate / g),
    positive (right wing down) for a right turn."""
    return math.atan(speed_m_s * frames.turn_rate_to_yaw_rate_one(turn_rate_rad_s) / GRAVITY_M_S2)


def _local_velocity_altitude_yaw_rate(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float,
                                      target_system: int, altitude_m: float = 0.0, **_):
    """LOCAL_NED velocity V along the heading, yaw rate, and the altitude as position z = -altitude_m
    (PX4's local frame: z down from its origin, on the ground at home)."""
    yaw = frames.heading_to_yaw_one(heading_rad)
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED, VELOCITY_ALTITUDE_YAW_RATE_MASK,
        0.0, 0.0, -altitude_m, speed_m_s * math.cos(yaw), speed_m_s * math.sin(yaw), 0.0, 0.0, 0.0, 0.0, 0.0,
        frames.turn_rate_to_yaw_rate_one(turn_rate_rad_s))


def _hover_at_altitude(heading_rad: float, altitude_m: float, target_system: int,
                       hold_ned_m: tuple[float, float] | None = None, **_):
    """The hold setpoint at ``altitude_m``: over the point ``hold_ned_m`` (north, east in metres in the
    autopilot's LOCAL_NED: where the hold began) facing ``heading_rad`` (type_mask 2552, position and
    yaw), or, while that point is unknown, with no horizontal velocity and no turn (type_mask 1475:
    PX4 SIH hovering that way drifted 3.4-4.4 m in the 20-40 s before mission time 0)."""
    if hold_ned_m is None:
        return _local_velocity_altitude_yaw_rate(0.0, heading_rad, 0.0, target_system, altitude_m)
    north_m, east_m = hold_ned_m
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target_system, AUTOPILOT_COMPID, mavlink2.MAV_FRAME_LOCAL_NED, POSITION_YAW_MASK,
        float(north_m), float(east_m), -altitude_m, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        frames.heading_to_yaw_one(heading_rad), 0.0)


def _bank_attitude(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int,
                   altitude_m: float = 0.0, **_):
    """ArduPlane GUIDED: the coordinated-turn bank as the quaternion's roll, type_mask 198 (ArduPlane
    reads the low bits as "ignore this axis of the quaternion": roll used, pitch and yaw ignored,
    throttle ignored), so pitch, throttle, altitude and airspeed stay with the autopilot's TECS."""
    roll = bank_angle_rad(turn_rate_rad_s, speed_m_s)
    q = [math.cos(roll / 2.0), math.sin(roll / 2.0), 0.0, 0.0]
    return mavlink2.MAVLink_set_attitude_target_message(0, target_system, AUTOPILOT_COMPID,
                                                        ARDUPLANE_ROLL_ONLY_MASK, q, 0.0, 0.0, 0.0, 0.0)


class TurnRateRatio:
    """An airframe that turns slower than its bank says: the ratio r of the turn rate it flies to
    the coordinated-turn rate g tan(phi) / V of the bank it was given, estimated online (a first-order
    low-pass of measured / requested over ``time_constant_s`` of samples where both are clearly
    turning), and the rate to request so that it flies the commanded one: u / r.

    ArduPlane SITL's plane flew 0.62 of the coordinated rate (its bank followed the request within a
    degree; it slips: 14.8 deg of bank at 21-27 m/s gave 0.077 rad/s for 0.125 asked), so without this
    the law's commands came out at 60 % (``docs/autopilots.md``).  r stays in [0.3, 1.5]; 1 until
    measured."""

    MIN_RATE_RAD_S = 0.05

    def __init__(self, time_constant_s: float = 10.0) -> None:
        self.time_constant_s = time_constant_s
        self.ratio = 1.0
        self._last_request = 0.0

    def request(self, command_rad_s: float, measured_rad_s: float, dt_s: float) -> float:
        """The rate to ask for now, given the command, the rate measured now (both mission frame, rad/s)
        and the time since the last call (s)."""
        last = self._last_request
        if abs(last) > self.MIN_RATE_RAD_S and abs(measured_rad_s) > 0.5 * self.MIN_RATE_RAD_S \
                and last * measured_rad_s > 0 and 0.0 < dt_s < 1.0:
            weight = dt_s / self.time_constant_s
            self.ratio += weight * (min(max(measured_rad_s / last, 0.3), 1.5) - self.ratio)
        self._last_request = command_rad_s / self.ratio
        return self._last_request


#: PX4 fixed-wing offboard: SET_ATTITUDE_TARGET drives its attitude controller directly (no TECS),
#: so the agent gives the throttle and holds the altitude with the pitch (measured on PX4 SIH's
#: airplane: 0.6 kept 9.3-10.1 m/s level; 20 deg of bank then turned at 0.368 rad/s, 97 % of the
#: coordinated rate).  (Throttle / cos(bank) plus 0.02 per metre below, tried too, flew it into the
#: ground in a steep turn of the law: the fixed throttle stays.)
PX4_PLANE_THRUST = 0.6
PX4_PLANE_PITCH_PER_M = math.radians(3.0)  # pitch up per metre below the flight altitude
PX4_PLANE_PITCH_MAX_RAD = math.radians(15.0)
#: Before mission time 0 the PX4 plane circles left at this rate where it is (its "hold").
PX4_PLANE_HOLD_RATE_RAD_S = 0.15


def _px4_plane_attitude(turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int,
                        altitude_m: float = 0.0, measured_altitude_m: float | None = None, **_):
    """PX4 fixed-wing offboard: the coordinated-turn bank, the pitch of a proportional altitude hold
    (``PX4_PLANE_PITCH_PER_M``, clipped to +-15 deg) and a fixed throttle; type_mask 7 (body rates
    ignored: attitude and thrust used)."""
    roll = bank_angle_rad(turn_rate_rad_s, speed_m_s)
    error_m = 0.0 if measured_altitude_m is None else altitude_m - measured_altitude_m
    pitch = max(-PX4_PLANE_PITCH_MAX_RAD, min(PX4_PLANE_PITCH_MAX_RAD, PX4_PLANE_PITCH_PER_M * error_m))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    q = [cr * cp, sr * cp, cr * sp, -sr * sp]  # roll, then pitch, yaw 0 (ZYX Euler)
    return mavlink2.MAVLink_set_attitude_target_message(0, target_system, AUTOPILOT_COMPID, 0b111, q,
                                                        0.0, 0.0, 0.0, PX4_PLANE_THRUST)


def _px4_plane_circle(heading_rad: float, altitude_m: float, target_system: int, speed_m_s: float = 10.0,
                      measured_altitude_m: float | None = None, **_):
    return _px4_plane_attitude(PX4_PLANE_HOLD_RATE_RAD_S, heading_rad, speed_m_s, target_system, altitude_m,
                               measured_altitude_m)


@dataclass(frozen=True)
class StopMode:
    """A mode the agent leaves its vehicle in when it stops (``vehicle_agent.safe_stop``): the
    autopilot's name of it, the HEARTBEAT ``custom_mode`` that shows it, and DO_SET_MODE's params."""

    name: str
    custom_mode: int
    mode_params: tuple[float, float, float]


def _ardupilot_stop_mode(name: str, number: int) -> StopMode:
    return StopMode(name, number, set_mode_params(number))


def _px4_stop_mode(name: str, custom_mode: int, sub_mode: int) -> StopMode:
    return StopMode(name, custom_mode, set_mode_params(PX4_MAIN_AUTO, sub_mode))


_PX4_HOLD = _px4_stop_mode("AUTO.LOITER", PX4_AUTO_LOITER, PX4_SUB_AUTO_LOITER)
_PX4_RTL = _px4_stop_mode("AUTO.RTL", PX4_AUTO_RTL, PX4_SUB_AUTO_RTL)


#: ArduPilot's FENCE_TYPE bits (AC_Fence): maximum altitude, circle about home.
ARDUPILOT_FENCE_ALT_MAX, ARDUPILOT_FENCE_CIRCLE = 1, 2
ARDUPILOT_FENCE_ACTION_RTL = 1  # FENCE_ACTION: RTL (ArduCopter: RTL, or land where RTL cannot be done)
PX4_GEOFENCE_ACTION_RETURN = 3  # GF_ACTION: Return mode
#: The autopilot's own fence lies this far beyond the mission's ceiling and circle: the last line
#: of defence, for an agent that is dead or wrong, not a limit the team flies to.
AUTOPILOT_FENCE_SLACK_M = 10.0


def autopilot_fence(profile: "Profile", safety, start_distance_m: float) -> tuple[tuple[str, float, bool], ...]:
    """The parameters of ``profile``'s own fence for a vehicle that starts (takes off: the
    autopilot's home) ``start_distance_m`` from the mission's home: the mission's ceiling and
    (``safety.fence``) its circle, as a circle about the vehicle's own home that contains it, each
    ``AUTOPILOT_FENCE_SLACK_M`` further out."""
    radius_m = None if safety.fence is None else safety.fence.radius_m + start_distance_m + AUTOPILOT_FENCE_SLACK_M
    return profile.fence_params(safety.ceiling_m + AUTOPILOT_FENCE_SLACK_M, radius_m)


def _ardupilot_fence(ceiling_m: float, radius_m: float | None) -> tuple[tuple[str, float, bool], ...]:
    circle = () if radius_m is None else (("FENCE_RADIUS", radius_m, False),)
    kinds = ARDUPILOT_FENCE_ALT_MAX | (0 if radius_m is None else ARDUPILOT_FENCE_CIRCLE)
    return (("FENCE_ALT_MAX", ceiling_m, False), *circle, ("FENCE_TYPE", kinds, True),
            ("FENCE_ACTION", ARDUPILOT_FENCE_ACTION_RTL, True), ("FENCE_ENABLE", 1, True))


def _px4_fence(ceiling_m: float, radius_m: float | None) -> tuple[tuple[str, float, bool], ...]:
    return (("GF_MAX_VER_DIST", ceiling_m, False), ("GF_MAX_HOR_DIST", 0.0 if radius_m is None else radius_m, False),
            ("GF_ACTION", PX4_GEOFENCE_ACTION_RETURN, True))


class Profile:
    """One autopilot: its guided/offboard mode, the start-up steps that take it there
    (:meth:`start_up_steps`), how the agent reads its telemetry, and how it encodes a turn-rate
    setpoint (:meth:`setpoint`).  One subclass per autopilot, one instance of each in ``PROFILES``."""

    name: str = ""
    #: The HEARTBEAT custom_mode value that means we are in its guided/offboard mode.
    custom_mode: int = 0
    #: DO_SET_MODE params (base mode, custom mode, custom sub mode) of that mode.
    mode_params: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: The fastest telemetry it takes (ArduPlane refuses ATTITUDE above 25 Hz).
    max_telemetry_hz: float = math.inf
    #: ATTITUDE's rates are body rates (a real autopilot's gyros): the heading rate is
    #: (q sin(roll) + r cos(roll)) / cos(pitch), not ``yawspeed`` (cos 30 deg of it at 30 deg bank).
    body_rates: bool = False
    #: Place the autopilot's boot clock by the arrival of SYSTEM_TIME (the smallest latency seen)
    #: rather than by its UTC: ArduPilot SITL's UTC ran 0.66 s behind the host's, and a real
    #: autopilot's UTC is unknown until its GPS has time.
    clock_from_arrival: bool = False
    #: Where the agent takes mission time from by default (``--clock``): ``autopilot``, our SITL's
    #: SYSTEM_TIME, which is the mission clock itself; ``host``, the companion's clock (NTP
    #: assumed) for the real autopilots, whose SITL UTC lags the host's (ArduPilot's by 0.66 s)
    #: while the ground side keeps the host's time.  On real vehicles, ``--clock autopilot``
    #: takes their GPS time.
    mission_clock: str = "autopilot"
    #: Request the turn rate through a :class:`TurnRateRatio` (an airframe that slips in turns).
    adapt_turn_ratio: bool = False
    #: The autopilot leaves the guided mode by itself when the setpoints stop (PX4's offboard-loss
    #: failsafe; our SITL's loiter): a mode change while the agent's own stream had stopped is
    #: then the agent's doing, not a pilot's (ArduPilot's GUIDED stays without setpoints).
    leaves_mode_without_stream: bool = False
    #: A real aircraft flying before mission time 0 waits for it where it is (the hold setpoint
    #: where its autopilot needs a stream, else none: GUIDED holds or loiters); our SITL's vehicles
    #: stand at their starts until then and take the law's setpoints from the first step.
    holds_before_start: bool = True
    #: The setpoint of the start-up's ``hold`` steps and of the wait for mission time 0,
    #: ``(heading_rad, altitude_m, target_system, speed_m_s=, measured_altitude_m=, hold_ned_m=)``;
    #: None: the profile has no hold setpoint (it sends none while holding).
    hold_setpoint: Callable[..., object] | None = None
    #: ``--on-stop`` action (``vehicle_agent.safe_stop.STOP_ACTIONS``) -> the mode it asks for; an
    #: action missing here is one this autopilot cannot do (a fixed wing cannot land in place).
    stop_modes: dict[str, StopMode] = {}
    #: PX4 sends and takes an integer parameter as its four bytes in PARAM_VALUE's float
    #: (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot as the number.
    bytewise_params: bool = False

    def fence_params(self, ceiling_m: float, radius_m: float | None) -> tuple[tuple[str, float, bool], ...]:
        """The autopilot's own fence as parameters ``(name, value, integer)``: a ceiling
        ``ceiling_m`` above home and (``radius_m``, None: none) a circle about home, breached ->
        return to launch.  None here: our kinematic SITL has no fence."""
        return ()

    def setpoint(self, turn_rate_rad_s: float, heading_rad: float, speed_m_s: float, target_system: int,
                 altitude_m: float = 0.0, measured_altitude_m: float | None = None, **_):
        """The pymavlink message that asks for ``turn_rate_rad_s`` (mission frame, rad/s, left
        positive) at ``heading_rad`` (mission frame) and ``speed_m_s``, flying at ``altitude_m``."""
        raise NotImplementedError

    def start_up_steps(self) -> tuple[Step, ...]:
        """Its start-up, from the first HEARTBEAT to ``flying`` (``vehicle_agent.startup``)."""
        raise NotImplementedError

    @property
    def takeoff_first(self) -> bool:
        return Phase.TAKEOFF in self.sequence_phases

    @property
    def sequence_phases(self) -> tuple[str, ...]:
        return tuple(step.phase for step in self.start_up_steps())

    def __repr__(self) -> str:
        return f"<profile {self.name}>"


class Kinematic(Profile):
    """Our kinematic SITL (``sitl.kinematic_autopilot``, PX4's custom modes): arm, then OFFBOARD after a second
    of setpoints; the law's setpoints from the start."""

    name = "kinematic"
    custom_mode = PX4_OFFBOARD
    mode_params = set_mode_params(PX4_MAIN_OFFBOARD)
    leaves_mode_without_stream = True
    holds_before_start = False
    setpoint = staticmethod(_body_velocity_yaw_rate)
    stop_modes = {"hold": _px4_stop_mode("AUTO_LOITER", PX4_AUTO_LOITER, PX4_SUB_AUTO_LOITER),
                  "rtl": _px4_stop_mode("AUTO_RTL", PX4_AUTO_RTL, PX4_SUB_AUTO_RTL)}

    def start_up_steps(self) -> tuple[Step, ...]:
        return (configure_step(False, "law"), arm_step(Phase.ARMING, "law"),
                mode_step(Phase.MODE, self.custom_mode, self.mode_params, "law", stream_first=True),
                arm_step(Phase.ARMING_AFTER_MODE, "law"), flying_step())


class Px4Copter(Profile):
    """PX4 multicopter OFFBOARD.  Offboard needs a setpoint stream before the switch: the hold
    setpoint (zero horizontal velocity, z at --alt-m) from the first step; once armed in OFFBOARD it
    climbs on it."""

    name = "px4-copter"
    fence_params = staticmethod(_px4_fence)
    bytewise_params = True
    custom_mode = PX4_OFFBOARD
    mode_params = set_mode_params(PX4_MAIN_OFFBOARD)
    body_rates = True
    clock_from_arrival = True
    mission_clock = "host"
    leaves_mode_without_stream = True
    setpoint = staticmethod(_local_velocity_altitude_yaw_rate)
    hold_setpoint = staticmethod(_hover_at_altitude)
    stop_modes = {"hold": _PX4_HOLD, "rtl": _PX4_RTL,
                  "land": _px4_stop_mode("AUTO.LAND", PX4_AUTO_LAND, PX4_SUB_AUTO_LAND)}

    def start_up_steps(self) -> tuple[Step, ...]:
        return (configure_step(True, "hold"), ready_step("px4", "hold"),
                mode_step(Phase.MODE, self.custom_mode, self.mode_params, "hold", stream_first=True),
                arm_step(Phase.ARMING, "hold"), climb_step("hold"), flying_step())


class ArduCopter(Profile):
    """ArduCopter GUIDED: GUIDED, arm, NAV_TAKEOFF; no setpoint before the climb is over (a velocity
    setpoint would end ArduCopter's take-off)."""

    name = "ardupilot-copter"
    fence_params = staticmethod(_ardupilot_fence)
    custom_mode = ARDUCOPTER_GUIDED
    mode_params = set_mode_params(ARDUCOPTER_GUIDED)
    body_rates = True
    clock_from_arrival = True
    mission_clock = "host"
    setpoint = staticmethod(_local_velocity_yaw_rate)
    stop_modes = {"hold": _ardupilot_stop_mode("LOITER", ARDUCOPTER_LOITER),
                  "rtl": _ardupilot_stop_mode("RTL", ARDUCOPTER_RTL),
                  "land": _ardupilot_stop_mode("LAND", ARDUCOPTER_LAND)}

    def start_up_steps(self) -> tuple[Step, ...]:
        return (configure_step(True, "none"), ready_step("ardupilot"),
                mode_step(Phase.MODE, self.custom_mode, self.mode_params, "none", stream_first=False),
                arm_step(Phase.ARMING, "none"), takeoff_command_step(), climb_step("none"), flying_step())


class Px4Plane(Profile):
    """PX4 fixed-wing OFFBOARD: NAV_TAKEOFF (with its altitude: AUTO.TAKEOFF by a mode change leaves
    it undefined in this PX4), arm, climb (PX4 then loiters by itself), then OFFBOARD after a second
    of setpoints."""

    name = "px4-plane"
    fence_params = staticmethod(_px4_fence)
    bytewise_params = True
    custom_mode = PX4_OFFBOARD
    mode_params = set_mode_params(PX4_MAIN_OFFBOARD)
    body_rates = True
    clock_from_arrival = True
    mission_clock = "host"
    adapt_turn_ratio = True
    leaves_mode_without_stream = True
    setpoint = staticmethod(_px4_plane_attitude)
    hold_setpoint = staticmethod(_px4_plane_circle)
    stop_modes = {"hold": _PX4_HOLD, "rtl": _PX4_RTL}

    def start_up_steps(self) -> tuple[Step, ...]:
        return (configure_step(True, "none"), ready_step("px4"), takeoff_command_step(amsl=True),
                arm_step(Phase.ARMING, "none"), climb_step("none", fraction=0.9),
                mode_step(Phase.MODE, self.custom_mode, self.mode_params, "hold", stream_first=True), flying_step())


class ArduPlane(Profile):
    """ArduPlane GUIDED: its TAKEOFF mode climbs to TKOFF_ALT by itself; then GUIDED, which loiters
    until setpoints come."""

    name = "ardupilot-plane"
    fence_params = staticmethod(_ardupilot_fence)
    custom_mode = ARDUPLANE_GUIDED
    mode_params = set_mode_params(ARDUPLANE_GUIDED)
    max_telemetry_hz = 25.0
    body_rates = True
    clock_from_arrival = True
    mission_clock = "host"
    adapt_turn_ratio = True
    setpoint = staticmethod(_bank_attitude)
    stop_modes = {"hold": _ardupilot_stop_mode("LOITER", ARDUPLANE_LOITER),
                  "rtl": _ardupilot_stop_mode("RTL", ARDUPLANE_RTL)}

    def start_up_steps(self) -> tuple[Step, ...]:
        return (configure_step(True, "none"), ready_step("ardupilot"),
                param_step("TKOFF_ALT", lambda s: s.altitude_m),
                mode_step(Phase.TAKEOFF_MODE, ARDUPLANE_TAKEOFF, set_mode_params(ARDUPLANE_TAKEOFF), "none",
                          stream_first=False, persistent=False),
                arm_step(Phase.ARMING, "none"), climb_step("none", fraction=0.9),
                mode_step(Phase.MODE, self.custom_mode, self.mode_params, "law", stream_first=False), flying_step())


_PX4_COPTER = Px4Copter()

#: The registry: profile name -> its one instance (``px4`` is px4-copter's name from before
#: px4-plane existed).
PROFILES: dict[str, Profile] = {
    "kinematic": Kinematic(),
    "px4-copter": _PX4_COPTER,
    "px4": _PX4_COPTER,
    "ardupilot-copter": ArduCopter(),
    "px4-plane": Px4Plane(),
    "ardupilot-plane": ArduPlane(),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; expected one of {', '.join(PROFILES)}") from None
