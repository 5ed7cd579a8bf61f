"""Turn-rate step response of real autopilots (ArduPilot and PX4 SITL) against eq. (31)'s lag.

The paper (*Target Tracking Control with Limited Communication and Steering Dynamics*) models a
vehicle's steering as the first-order lag of eq. (31), ``tau_omega * d(omega)/dt = u - omega``.
This bench measures which ``tau`` fits real autopilots: it starts each SITL with
``sitl.real_autopilots`` (binaries from ``SWARMTRACK_ARDUPILOT_DIR`` / ``SWARMTRACK_PX4_DIR``), takes
the vehicle to flight in its guided/offboard mode, holds straight flight, then commands turn-rate
steps (``0 -> +a -> -a -> 0 -> -a -> +a -> 0`` rad/s, ``--step-s`` each) at the vehicle's natural
speed, and fits a first-order lag with gain and dead time (``sitl/response_fit.py``) to the
turn rate flown, measured as the derivative of the heading (ATTITUDE.yaw) and, separately, of the
ground course (LOCAL_POSITION_NED velocity): never ATTITUDE.yawspeed, a body rate that reads
cos(bank) of the heading rate in a banked turn.

How each airframe is commanded (what the setpoint stream is, per airframe):

    ardupilot-copter  GUIDED (custom 4), arm, MAV_CMD_NAV_TAKEOFF; SET_POSITION_TARGET_LOCAL_NED,
                      LOCAL_NED, type_mask 1479: velocity V along the current yaw + yaw_rate = -u
    ardupilot-plane   TAKEOFF mode (custom 13), arm, climb; GUIDED (15); SET_ATTITUDE_TARGET
                      type_mask 198 (roll only: ArduPlane keeps pitch and throttle, i.e. altitude
                      and airspeed), bank phi = atan(V yaw_rate / g), quaternion yaw 0
    px4-copter        stream first, DO_SET_MODE(1, 6) OFFBOARD, arm; SET_POSITION_TARGET_LOCAL_NED,
                      LOCAL_NED, type_mask 1475: vx, vy along the current yaw, vz 0 and a position
                      z (the altitude anchor: velocity alone drifts) + yaw_rate = -u
    px4-plane         MAV_CMD_NAV_TAKEOFF (explicit altitude), arm, climb; then OFFBOARD with
                      SET_ATTITUDE_TARGET type_mask 7 (attitude quaternion + thrust, the
                      combination PX4's offboard documentation lists for fixed-wing): the setpoint
                      carries pitch and thrust, so in this mode the autopilot does not hold
                      altitude or airspeed, and this bench does (pitch from a PD on altitude, thrust
                      from a P on airspeed, around FW_PSP_OFF and FW_THR_TRIM, at the airspeed PX4
                      flew in its own loiter); bank phi = atan(V yaw_rate / g), yaw = current yaw

    python bench/autopilot_turn_response.py [--airframes ardupilot-copter,ardupilot-plane,px4-copter,px4-plane]
        [--step-rad-s 0.2] [--step-s 8] [--rate-hz 10] [--copter-velocity yaw|integrated] [--instance I]
        [--png DIR] [--data DIR | --from-data DIR] [--window-s 0.2] [-v]

It prints, per airframe, the wall time from launch to flying in the guided mode at altitude, the
CPU share of one core the SITL process used over the steps (/proc/PID/stat utime + stime), the
SITL's clock rate against wall time, speed and bank flown, the load average, and a table: per
turn-rate source (heading, course; for PX4 SIH also the simulator truth, HIL_STATE_QUATERNION)
the steady-state gain K, tau and dead time with tau's 1-sigma, the RMS residual, tau with the dead
time fixed at 0 (eq. (31) as written), model-free t63 / t90 / overshoot, and tau of each step
fitted alone. Times are on the autopilot's clock (the physics' time: a loaded SITL runs slow).
``--data`` keeps each flight's record, ``--from-data`` fits kept records again without flying.
Needs a few minutes (ArduCopter's EKF takes ~40 s to use GPS) and about a quarter of a core.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from arguments import comma_separated  # noqa: E402
from sitl.response_fit import Fit, fit_first_order, step_metrics  # noqa: E402
from relay_delay import cpu_seconds  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from sitl.real_autopilots import SitlInstance, SitlNotFound, free_instance, start_ardupilot, start_px4  # noqa: E402
from vehicle_agent import frames  # noqa: E402
from vehicle_agent.conventions import AUTOPILOT_COMPID  # noqa: E402
from vehicle_agent.flight_modes import ARDUCOPTER_GUIDED, ARDUPLANE_GUIDED, ARDUPLANE_TAKEOFF  # noqa: E402
from vehicle_agent.flight_modes import PX4_MAIN_OFFBOARD as PX4_OFFBOARD_MAIN_MODE, PX4_OFFBOARD  # noqa: E402
from vehicle_agent.profiles import ARDUPLANE_ROLL_ONLY_MASK, PROFILES, VELOCITY_ALTITUDE_YAW_RATE_MASK, \
    VELOCITY_YAW_RATE_MASK, bank_angle_rad  # noqa: E402

AIRFRAMES = ("ardupilot-copter", "ardupilot-plane", "px4-copter", "px4-plane")
GCS_SYSID = 250  # (not a mission's ground station, 255: this bench is another observer)
#: SET_ATTITUDE_TARGET type_mask of this bench's own PX4-plane encoder: body rates ignored,
#: attitude quaternion + thrust (the other airframes' setpoints are the agent's, ``PROFILES``).
PX4_ATTITUDE_THRUST_MASK = 7
PLANE_ALT_GAIN_RAD_M = 0.03
PLANE_CLIMB_GAIN_RAD_S_M = 0.08
PLANE_SPEED_GAIN_PER_M_S = 0.05
PLANE_PITCH_LIMIT_RAD = math.radians(15.0)


class FlightError(RuntimeError):
    """The vehicle did not reach the state the bench needs (one line)."""


@dataclass
class Telemetry:
    """What the bench records: per message, (receive monotonic s, autopilot boot s, values...)."""

    attitude: list[tuple[float, float, float, float]] = field(default_factory=list)  # recv, boot, yaw, roll
    velocity: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # recv, boot, vn, ve, z
    hud: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # recv, airspeed, ground, alt, climb
    relative_alt_m: float = float("nan")
    custom_mode: int = -1
    armed: bool = False
    acks: dict[int, int] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    #: PX4 SIH's simulator truth (HIL_STATE_QUATERNION): recv, time_usec (0 in SIH: dated on arrival), yaw,
    #: v north, v east
    truth: list[tuple[float, float, float, float, float]] = field(default_factory=list)

    def yaw_rad(self) -> float:
        return self.attitude[-1][2] if self.attitude else 0.0

    def climb_m_s(self) -> float:
        return self.hud[-1][4] if self.hud else 0.0


class Link:
    """One pymavlink connection to the autopilot, read without blocking; STATUSTEXT shown."""

    def __init__(self, connection: str, target_system: int, verbose: bool, t0_s: float,
                 alive: Callable[[], bool], truth_connection: str | None = None) -> None:
        self.mav = mavutil.mavlink_connection(connection, source_system=GCS_SYSID, source_component=190,
                                              dialect="common", autoreconnect=False)
        self.truth = None if truth_connection is None else mavutil.mavlink_connection(truth_connection,
                                                                                       dialect="common")
        self.target = target_system
        self.verbose = verbose
        self.t0 = t0_s
        self.tm = Telemetry()
        self._last_heartbeat_s = 0.0
        self._alive = alive

    def log(self, text: str) -> None:
        if self.verbose:
            print(f"  [{time.monotonic() - self.t0:6.1f} s] {text}", file=sys.stderr)

    def pump(self, duration_s: float = 0.0) -> None:
        """Read every message that arrives within ``duration_s`` (at least what is queued now)."""
        end = time.monotonic() + duration_s
        while True:
            now = time.monotonic()
            if now - self._last_heartbeat_s > 1.0:
                if not self._alive():
                    raise FlightError("the SITL process exited (see its sitl.log)")
                self.mav.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._last_heartbeat_s = now
            while self.truth is not None:
                truth = self.truth.recv_match(type="HIL_STATE_QUATERNION", blocking=False)
                if truth is None:
                    break
                w, x, y, z = truth.attitude_quaternion
                self.tm.truth.append((now, truth.time_usec / 1e6, math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
                                      truth.vx / 100.0, truth.vy / 100.0))
            message = self.mav.recv_match(blocking=True, timeout=max(0.0, min(0.02, end - now)))
            if message is None:
                if time.monotonic() >= end:
                    return
                continue
            self._record(message, time.monotonic())

    def _record(self, m, now: float) -> None:
        kind = m.get_type()
        if m.get_srcSystem() != self.target:
            return
        if kind == "ATTITUDE":
            self.tm.attitude.append((now, m.time_boot_ms / 1e3, m.yaw, m.roll))
        elif kind == "LOCAL_POSITION_NED":
            self.tm.velocity.append((now, m.time_boot_ms / 1e3, m.vx, m.vy, m.z))
        elif kind == "VFR_HUD":
            self.tm.hud.append((now, m.airspeed, m.groundspeed, m.alt, m.climb))
        elif kind == "GLOBAL_POSITION_INT":
            self.tm.relative_alt_m = m.relative_alt / 1e3
        elif kind == "HEARTBEAT" and m.get_srcComponent() == AUTOPILOT_COMPID:
            armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            if (m.custom_mode, armed) != (self.tm.custom_mode, self.tm.armed):
                self.log(f"mode {m.custom_mode} {'armed' if armed else 'disarmed'}")
            self.tm.custom_mode, self.tm.armed = m.custom_mode, armed
        elif kind == "COMMAND_ACK":
            self.tm.acks[m.command] = m.result
            if m.result != mavlink2.MAV_RESULT_ACCEPTED:
                self.log(f"command {m.command} refused: result {m.result}")
        elif kind == "STATUSTEXT":
            self.log(f"STATUSTEXT {m.text}")
        elif kind == "PARAM_VALUE":
            self.tm.params[m.param_id] = m.param_value

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.tm.acks.pop(command, None)
        self.mav.mav.command_long_send(self.target, AUTOPILOT_COMPID, command, 0, *p)

    def command_until(self, command: int, params: tuple[float, ...], done: Callable[[], bool], timeout_s: float,
                      what: str, every_s: float = 2.0) -> None:
        """Send ``command`` every ``every_s`` until ``done()``; FlightError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > deadline:
                raise FlightError(f"{what} not done after {timeout_s:.0f} s (last ack {self.tm.acks.get(command)})")
            self.command(command, *params)
            self.pump(every_s)

    def stream(self, message_id: int, rate_hz: float) -> None:
        self.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz)

    def read_param(self, name: str, timeout_s: float = 5.0) -> float:
        deadline = time.monotonic() + timeout_s
        while name not in self.tm.params:
            if time.monotonic() > deadline:
                raise FlightError(f"parameter {name} not read in {timeout_s:.0f} s")
            self.mav.mav.param_request_read_send(self.target, AUTOPILOT_COMPID, name.encode(), -1)
            self.pump(0.5)
        return self.tm.params[name]

    def close(self) -> None:
        self.mav.close()
        if self.truth is not None:
            self.truth.close()


# --- Airframes: take-off and setpoint encoders -------------------------------------------------

@dataclass
class Airframe:
    """How the bench flies one airframe."""

    name: str
    #: (instance number or None for the first free one from 8, run directory) -> the running SITL
    start: Callable[[int | None, Path], SitlInstance]
    #: (link, args, state) takes the vehicle to flight in its guided mode, filling ``state`` (what the
    #: setpoint encoder needs); returns the nominal speed (m/s), NaN to measure it in straight flight.
    take_off: Callable[[Link, argparse.Namespace, dict], float]
    #: (link, turn rate rad/s mission frame, speed m/s, state) -> the setpoint message.
    setpoint: Callable[[Link, float, float, dict], object]
    guided_mode: int
    how: str
    attitude_rate_hz: float = 50.0


def _velocity_yaw_rad(link: Link, yaw_rate_rad_s: float, state: dict) -> float:
    """Direction (yaw, rad) of a copter's velocity setpoint: the current yaw (``--copter-velocity yaw``,
    as the agent's profiles do), or the command integrated on this side from the yaw at the first
    setpoint (``integrated``: the velocity turns at the commanded rate whatever the nose does)."""
    if state.get("velocity") != "integrated":
        return link.tm.yaw_rad()
    now = link.tm.attitude[-1][1] if link.tm.attitude else 0.0  # the autopilot's clock: SITL may run slow
    if "velocity_yaw_rad" not in state:
        state["velocity_yaw_rad"] = link.tm.yaw_rad()
    else:
        state["velocity_yaw_rad"] += yaw_rate_rad_s * (now - state["velocity_sent_s"])
    state["velocity_sent_s"] = now
    return state["velocity_yaw_rad"]


def _copter_setpoint(link: Link, turn_rate_rad_s: float, speed_m_s: float, state: dict):
    """The agent's own copter setpoint (``PROFILES[state["profile"]].setpoint``): velocity V along
    the direction of ``--copter-velocity`` + yaw rate (SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED), and
    for PX4 the altitude as position z (``state["z_m"]``, LOCAL_NED z: the anchor, as velocity alone
    drifts), which ArduCopter's mask leaves out (vz 0: it holds the altitude itself)."""
    direction = _velocity_yaw_rad(link, frames.turn_rate_to_yaw_rate_one(turn_rate_rad_s), state)
    return PROFILES[state["profile"]].setpoint(turn_rate_rad_s, frames.yaw_to_heading_one(direction), speed_m_s,
                                               link.target, altitude_m=-state.get("z_m", 0.0))


def _quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def _arduplane_setpoint(link: Link, turn_rate_rad_s: float, speed_m_s: float, state: dict):
    """The agent's own ArduPlane setpoint: the coordinated-turn bank as roll, the rest ArduPlane's."""
    return PROFILES["ardupilot-plane"].setpoint(turn_rate_rad_s, 0.0, speed_m_s, link.target)


def _px4_plane_setpoint(link: Link, turn_rate_rad_s: float, speed_m_s: float, state: dict):
    """Bank for the turn rate; pitch and thrust from this bench's own altitude/airspeed loops."""
    roll = bank_angle_rad(turn_rate_rad_s, speed_m_s)
    altitude = link.tm.hud[-1][3] if link.tm.hud else state["alt_m"]
    airspeed = link.tm.hud[-1][1] if link.tm.hud else speed_m_s
    pitch = state["pitch_trim_rad"] + PLANE_ALT_GAIN_RAD_M * (state["alt_m"] - altitude) \
        - PLANE_CLIMB_GAIN_RAD_S_M * link.tm.climb_m_s()
    pitch = min(max(pitch, -PLANE_PITCH_LIMIT_RAD), PLANE_PITCH_LIMIT_RAD)
    thrust = min(max(state["thrust_trim"] + PLANE_SPEED_GAIN_PER_M_S * (speed_m_s - airspeed), 0.1), 1.0)
    return mavlink2.MAVLink_set_attitude_target_message(0, link.target, AUTOPILOT_COMPID, PX4_ATTITUDE_THRUST_MASK,
                                                        _quaternion(roll, pitch, link.tm.yaw_rad()), 0.0, 0.0, 0.0,
                                                        thrust)


def _settle_speed(link: Link, send: Callable[[], None], seconds: float) -> float:
    """Stream straight-flight setpoints for ``seconds``; the mean ground speed over the last half (m/s)."""
    end = time.monotonic() + seconds
    half = time.monotonic() + seconds / 2
    speeds = []
    while time.monotonic() < end:
        send()
        link.pump(0.1)
        if time.monotonic() > half and link.tm.hud:
            speeds.append(link.tm.hud[-1][2])
    return float(np.mean(speeds)) if speeds else float("nan")


def _arducopter_take_off(link: Link, args: argparse.Namespace, state: dict) -> float:
    mode = lambda: link.tm.custom_mode == ARDUCOPTER_GUIDED  # noqa: E731
    deadline = time.monotonic() + args.ready_timeout_s
    while not link.tm.relative_alt_m >= 0.9 * args.copter_alt_m:  # (NaN until GLOBAL_POSITION_INT)
        if time.monotonic() > deadline:
            raise FlightError(f"ArduCopter not at {args.copter_alt_m} m after {args.ready_timeout_s:.0f} s")
        if not mode():
            link.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_GUIDED)
        elif not link.tm.armed:
            link.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        elif link.tm.acks.get(mavlink2.MAV_CMD_NAV_TAKEOFF) != mavlink2.MAV_RESULT_ACCEPTED:
            link.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, args.copter_alt_m)
        link.pump(1.0)
    return args.copter_speed_m_s


def _arduplane_take_off(link: Link, args: argparse.Namespace, state: dict) -> float:
    deadline = time.monotonic() + args.ready_timeout_s
    while not link.tm.relative_alt_m >= args.plane_alt_m:
        if time.monotonic() > deadline:
            raise FlightError(f"ArduPlane not at {args.plane_alt_m} m after {args.ready_timeout_s:.0f} s")
        if link.tm.custom_mode != ARDUPLANE_TAKEOFF and not link.tm.armed:
            link.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUPLANE_TAKEOFF)
        elif not link.tm.armed:
            link.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        link.pump(1.0)
    link.command_until(mavlink2.MAV_CMD_DO_SET_MODE, (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUPLANE_GUIDED),
                       lambda: link.tm.custom_mode == ARDUPLANE_GUIDED, 20.0, "GUIDED", 1.0)
    return float("nan")  # measured in straight flight


def _px4_copter_take_off(link: Link, args: argparse.Namespace, state: dict) -> float:
    link.pump(1.0)
    while not link.tm.velocity:
        link.pump(0.5)
    state["z_m"] = link.tm.velocity[-1][4] - args.copter_alt_m
    hover = lambda: link.mav.mav.send(_copter_setpoint(link, 0.0, 0.0, state))  # noqa: E731
    deadline = time.monotonic() + args.ready_timeout_s
    while not (link.tm.armed and link.tm.custom_mode == PX4_OFFBOARD):
        if time.monotonic() > deadline:
            raise FlightError(f"PX4 copter not armed in OFFBOARD after {args.ready_timeout_s:.0f} s")
        for _ in range(10):
            hover()
            link.pump(0.1)
        if link.tm.custom_mode != PX4_OFFBOARD:
            link.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                         PX4_OFFBOARD_MAIN_MODE)
        elif not link.tm.armed:
            link.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    while link.tm.velocity[-1][4] > state["z_m"] + 0.1 * args.copter_alt_m:
        if time.monotonic() > deadline:
            raise FlightError(f"PX4 copter not at {args.copter_alt_m} m after {args.ready_timeout_s:.0f} s")
        hover()
        link.pump(0.1)
    return args.copter_speed_m_s


def _px4_plane_take_off(link: Link, args: argparse.Namespace, state: dict) -> float:
    link.pump(1.0)
    while not link.tm.hud:
        link.pump(0.5)
    ground_amsl = link.tm.hud[-1][3]
    deadline = time.monotonic() + args.ready_timeout_s
    link.command_until(mavlink2.MAV_CMD_NAV_TAKEOFF, (-1, 0, 0, math.nan, math.nan, math.nan,
                                                      ground_amsl + args.plane_alt_m),
                       lambda: link.tm.acks.get(mavlink2.MAV_CMD_NAV_TAKEOFF) == mavlink2.MAV_RESULT_ACCEPTED,
                       args.ready_timeout_s, "PX4 NAV_TAKEOFF")
    link.command_until(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1,), lambda: link.tm.armed, args.ready_timeout_s,
                       "PX4 plane arm")
    while not link.tm.relative_alt_m >= 0.85 * args.plane_alt_m:
        if time.monotonic() > deadline:
            raise FlightError(f"PX4 plane not at {args.plane_alt_m} m after {args.ready_timeout_s:.0f} s")
        link.pump(0.5)
    settled = len(link.tm.hud)
    link.pump(4.0)  # its own loiter: the airspeed TECS holds there is the speed this bench flies
    trim_speed = float(np.mean([h[1] for h in link.tm.hud[settled:]]))
    state["trim_airspeed_param_m_s"] = link.read_param("FW_AIRSPD_TRIM")
    state.update(alt_m=link.tm.hud[-1][3], pitch_trim_rad=math.radians(link.read_param("FW_PSP_OFF")),
                 thrust_trim=link.read_param("FW_THR_TRIM"))
    link.log(f"PX4 plane: loiter airspeed {trim_speed:.1f} m/s (FW_AIRSPD_TRIM {state['trim_airspeed_param_m_s']:.1f}), FW_PSP_OFF {math.degrees(state['pitch_trim_rad']):.1f}"
             f" deg, FW_THR_TRIM {state['thrust_trim']:.2f}, holding {state['alt_m']:.1f} m AMSL")
    offboard = lambda: link.tm.custom_mode == PX4_OFFBOARD  # noqa: E731
    end = time.monotonic() + 20.0
    while not offboard():
        if time.monotonic() > end:
            raise FlightError("PX4 plane did not enter OFFBOARD with SET_ATTITUDE_TARGET streamed")
        for _ in range(10):
            link.mav.mav.send(_px4_plane_setpoint(link, 0.0, trim_speed, state))
            link.pump(0.1)
        link.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD_MAIN_MODE)
    return trim_speed


def _airframes(ardupilot_home, args: argparse.Namespace) -> dict[str, Airframe]:
    def ardupilot(vehicle):
        return lambda instance, run_dir: start_ardupilot(
            vehicle, free_instance("ardupilot", 8) if instance is None else instance, ardupilot_home, run_dir=run_dir)

    def px4(model):
        return lambda instance, run_dir: start_px4(
            model, free_instance("px4", 8) if instance is None else instance, run_dir=run_dir)

    rate = f"{args.rate_hz:g} Hz"
    velocity = "v along the current yaw" if args.copter_velocity == "yaw" else "v turned at the commanded rate"
    return {
        "ardupilot-copter": Airframe(
            "ardupilot-copter", ardupilot("copter"), _arducopter_take_off, _copter_setpoint,
            ARDUCOPTER_GUIDED, f"SET_POSITION_TARGET_LOCAL_NED LOCAL_NED mask {VELOCITY_YAW_RATE_MASK} "
                               f"({velocity} + yaw_rate), {rate}"),
        "ardupilot-plane": Airframe(
            "ardupilot-plane", ardupilot("plane"), _arduplane_take_off, _arduplane_setpoint, ARDUPLANE_GUIDED,
            f"SET_ATTITUDE_TARGET mask {ARDUPLANE_ROLL_ONLY_MASK} (roll = atan(V w/g)), {rate}", 25.0),
        "px4-copter": Airframe(
            "px4-copter", px4("quadx"), _px4_copter_take_off,
            _copter_setpoint, PX4_OFFBOARD,
            f"SET_POSITION_TARGET_LOCAL_NED LOCAL_NED mask {VELOCITY_ALTITUDE_YAW_RATE_MASK} "
            f"({velocity}, z held, yaw_rate), {rate}"),
        "px4-plane": Airframe(
            "px4-plane", px4("airplane"), _px4_plane_take_off,
            _px4_plane_setpoint, PX4_OFFBOARD,
            f"SET_ATTITUDE_TARGET mask {PX4_ATTITUDE_THRUST_MASK} (roll = atan(V w/g); pitch, thrust "
            f"from the bench's alt/speed loops), {rate}"),
    }


# --- The flight --------------------------------------------------------------------------------

@dataclass
class Flight:
    airframe: str
    how: str
    speed_m_s: float
    startup_s: float
    cpu_percent: float
    loadavg: str
    #: autopilot seconds per wall second over the steps (1: the SITL kept real time).
    realtime_factor: float
    #: on the autopilot's clock (boot s), as every time below
    switch_s: np.ndarray
    levels: np.ndarray
    t_s: np.ndarray
    heading_rad: np.ndarray
    course_t_s: np.ndarray
    course_rad: np.ndarray
    altitude_span_m: float
    #: mean VFR_HUD ground speed over the steps (m/s)
    speed_flown_m_s: float
    #: mean |roll| over the second half of the turning steps (deg)
    bank_flown_deg: float
    #: ATTITUDE as received: local monotonic arrival and autopilot boot time (s), for the clock map.
    attitude_recv_s: np.ndarray
    attitude_boot_s: np.ndarray
    #: simulator truth (PX4 SIH only; empty otherwise): heading, course (rad) and their local arrival
    #: times (SIH leaves time_usec 0: the analysis dates them on the boot clock with ``local_to_boot``)
    truth_t_s: np.ndarray
    truth_heading_rad: np.ndarray
    truth_course_rad: np.ndarray
    #: when the command changed, local monotonic s (``switch_s`` is the same on the boot clock)
    switch_local_s: np.ndarray


def local_to_boot(samples: list[tuple], local_s: np.ndarray) -> tuple[np.ndarray, float]:
    """Local monotonic times ``local_s`` (m,) on the autopilot's boot clock, from samples
    ``(arrival local s, boot s, ...)``, and the SITL's clock rate (autopilot s per wall s, over the
    whole record).

    The offset ``arrival - boot`` of the least-delayed sample of every 1 s of arrivals is
    interpolated (linearly, in arrival time): a SITL under load runs slow and stalls unevenly
    (ArduPilot at 0.85 x wall time on a load of 9 here), so one line for the whole record would
    misdate later steps, and dating each time by its nearest sample alone would jitter."""
    recv = np.array([s[0] for s in samples])
    boot = np.array([s[1] for s in samples])
    rate = float((boot[-1] - boot[0]) / (recv[-1] - recv[0])) if recv[-1] > recv[0] else 1.0
    chunk = np.floor((recv - recv[0]) / 1.0).astype(int)
    lows = np.array([int(np.argmin(np.where(chunk == c, recv - boot, np.inf))) for c in np.unique(chunk)])
    offset = np.interp(local_s, recv[lows], (recv - boot)[lows])
    return np.asarray(local_s) - offset, rate


def schedule(step_rad_s: float, step_s: float) -> list[tuple[float, float]]:
    """(duration s, turn rate rad/s) of the steps after the straight hold."""
    return [(step_s, level * step_rad_s) for level in (1.0, -1.0, 0.0, -1.0, 1.0, 0.0)]


def fly(airframe: Airframe, args: argparse.Namespace, run_dir: Path) -> Flight:
    launched = time.monotonic()
    sitl = airframe.start(args.instance, run_dir)
    link = None
    try:
        link = Link(sitl.agent_connection, sitl.sysid, args.verbose, launched, sitl.alive, sitl.truth_connection)
        link.pump(2.0)
        for message_id, rate_hz in ((mavlink2.MAVLINK_MSG_ID_ATTITUDE, airframe.attitude_rate_hz),
                                    (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 25.0),
                                    (mavlink2.MAVLINK_MSG_ID_VFR_HUD, 10.0),
                                    (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0)):
            link.stream(message_id, rate_hz)
            link.pump(0.1)
        state: dict = {"velocity": args.copter_velocity, "profile": airframe.name}
        speed = airframe.take_off(link, args, state)
        startup = time.monotonic() - launched  # in the guided/offboard mode, airborne at altitude
        send = lambda u=0.0: link.mav.mav.send(airframe.setpoint(link, u, speed, state))  # noqa: E731
        if math.isnan(speed):  # ArduPlane: measure its cruise on a straight line first (wings level
            # needs no speed; a NaN in the quaternion would stop ArduPilot SITL on a floating-point trap)
            speed = 1.0
            speed = _settle_speed(link, send, 6.0)
        if link.tm.custom_mode != airframe.guided_mode:
            raise FlightError(f"left the guided mode during take-off (mode {link.tm.custom_mode})")
        link.log(f"flying straight in the guided mode at {speed:.2f} m/s (in it {startup:.1f} s after launch)")
        cpu0, wall0 = cpu_seconds(sitl.pid), time.monotonic()
        load_start = Path("/proc/loadavg").read_text().split()[:3]

        period = 1.0 / args.rate_hz
        plan = [(args.hold_s, 0.0)] + schedule(args.step_rad_s, args.step_s)
        switches, levels = [], []
        first_sample = len(link.tm.attitude), len(link.tm.velocity), len(link.tm.hud), len(link.tm.truth)
        for index, (duration, level) in enumerate(plan):
            end = time.monotonic() + duration
            next_send = time.monotonic()
            while time.monotonic() < end:
                send(level)
                if index > 0 and len(switches) < index:
                    switches.append(time.monotonic())
                    levels.append(level)
                next_send += period
                link.pump(max(0.0, next_send - time.monotonic()))
                if link.tm.custom_mode != airframe.guided_mode:
                    raise FlightError(f"left the guided mode during the steps (mode {link.tm.custom_mode})")
        cpu = (cpu_seconds(sitl.pid) - cpu0) / (time.monotonic() - wall0) * 100.0
        load_end = Path("/proc/loadavg").read_text().split()[:3]
    finally:
        if link is not None:
            link.close()
        sitl.stop()

    attitude = link.tm.attitude[first_sample[0]:]
    velocity = link.tm.velocity[first_sample[1]:]
    truth = link.tm.truth[first_sample[3]:]
    if len(attitude) < 50 or len(velocity) < 50:
        raise FlightError(f"too little telemetry over the steps ({len(attitude)} ATTITUDE, {len(velocity)} "
                          "LOCAL_POSITION_NED)")
    t = np.array([a[1] for a in attitude])
    switch_boot_s, clock_rate = local_to_boot(attitude, np.array(switches))
    heading = frames.yaw_to_heading(np.unwrap([a[2] for a in attitude]))
    tc = np.array([v[1] for v in velocity])
    course = np.arctan2([v[2] for v in velocity], [v[3] for v in velocity])  # atan2(north, east)
    altitudes = [h[3] for h in link.tm.hud[first_sample[2]:]]
    return Flight(airframe.name, airframe.how, speed, startup, cpu,
                  f"{' '.join(load_start)} -> {' '.join(load_end)}", clock_rate, switch_boot_s, np.array(levels),
                  t, np.unwrap(heading), tc, np.unwrap(course), float(np.ptp(altitudes)) if altitudes else float("nan"),
                  float(np.mean([h[2] for h in link.tm.hud[first_sample[2]:]])), _bank_flown_deg(attitude, switch_boot_s, levels),
                  np.array([a[0] for a in attitude]), np.array([a[1] for a in attitude]),
                  np.array([x[0] for x in truth]),
                  np.unwrap(frames.yaw_to_heading([x[2] for x in truth])),
                  np.unwrap(np.arctan2([x[3] for x in truth], [x[4] for x in truth])), np.array(switches))


def _bank_flown_deg(attitude: list[tuple], switch_boot_s: np.ndarray, levels: list[float]) -> float:
    t = np.array([a[1] for a in attitude])
    roll = np.abs([a[3] for a in attitude])
    ends = np.concatenate([switch_boot_s[1:], [t[-1]]])
    turning = np.zeros(len(t), dtype=bool)
    for start, end, level in zip(switch_boot_s, ends, levels):
        if level != 0.0:
            turning |= (t >= (start + end) / 2) & (t < end)
    return float(np.degrees(np.mean(roll[turning]))) if turning.any() else float("nan")


def save_flight(flight: Flight, path: Path) -> None:
    """Write a flight's record (arrays and figures) to ``path`` (.npz) for a later ``--from-data``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **{k: (np.asarray(v) if isinstance(v, np.ndarray) else np.asarray(v)) for k, v in vars(flight).items()})


def load_flight(path: Path) -> Flight:
    with np.load(path) as data:
        values = {k: data[k] for k in data.files}
    values.setdefault("bank_flown_deg", np.asarray(np.nan))  # (records from before it was kept)
    arrays = {"switch_s", "levels", "t_s", "heading_rad", "course_t_s", "course_rad", "attitude_recv_s",
              "attitude_boot_s", "truth_t_s", "truth_heading_rad", "truth_course_rad", "switch_local_s"}
    values.setdefault("switch_local_s", np.full(len(values["switch_s"]), np.nan))
    for name in ("truth_t_s", "truth_heading_rad", "truth_course_rad"):
        values.setdefault(name, np.zeros(0))
    flight = Flight(**{k: (v if k in arrays else v.item()) for k, v in values.items()})
    if np.isfinite(flight.switch_local_s).all():  # (date them again: the clock map may have improved)
        flight.switch_s = local_to_boot(list(zip(flight.attitude_recv_s, flight.attitude_boot_s)),
                                        flight.switch_local_s)[0]
    return flight


def _plot(flight: Flight, fits: dict[str, Fit], windows: dict[str, int], out_dir: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sitl.response_fit import central_difference, model_rate

    fig, ax = plt.subplots(figsize=(10, 4.5))
    t0 = flight.switch_s[0]
    ax.set_xlim(-1.0, flight.t_s[-1] - t0)
    ax.set_ylim(-2.0 * np.abs(flight.levels).max(), 2.0 * np.abs(flight.levels).max())
    edges = np.concatenate([[flight.t_s[0]], flight.switch_s, [flight.t_s[-1]]])
    command = np.concatenate([[0.0], flight.levels, [flight.levels[-1]]])
    ax.step(edges - t0, command, where="post", color="k", lw=1.2, label="commanded u")
    for name, t, theta, style in (("heading", flight.t_s, flight.heading_rad, "C0"),
                                  ("course", flight.course_t_s, flight.course_rad, "C1")):
        h = windows[name]
        fit = fits[name]
        ax.plot(t - t0, central_difference(t, theta, h), style, lw=0.8, alpha=0.7, label=f"measured ({name} rate)")
        model = fit.gain * model_rate(t, flight.switch_s, flight.levels, fit.tau_s, fit.dead_time_s, h) + fit.bias_rad_s
        ax.plot(t - t0, model, style, ls="--", lw=1.2,
                label=f"fit ({name}): K {fit.gain:.3f}, tau {fit.tau_s:.3f} s, d {fit.dead_time_s:.3f} s")
    ax.set_xlabel("time from the first step (s)")
    ax.set_ylabel("turn rate, left positive (rad/s)")
    ax.set_title(f"{flight.airframe}: turn-rate steps at {flight.speed_m_s:.1f} m/s")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"turn_response_{flight.airframe}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


TABLE_HEADER = ("| airframe | turn rate from | gain K | τ (s) ± 1σ | dead time (s) | RMS (rad/s) | τ with d = 0 (s) ± 1σ "
                "| RMS d = 0 (rad/s) | t63 (s) | t90 (s) | overshoot | τ of each step (s) |\n"
                "|---|---|---|---|---|---|---|---|---|---|---|---|")


def _row(flight: Flight, name: str, fit: Fit, pure: Fit, metrics) -> str:
    t63 = np.nanmedian([m.t63_s for m in metrics]) if metrics else float("nan")
    t90 = np.nanmedian([m.t90_s for m in metrics]) if metrics else float("nan")
    overshoot = np.median([m.overshoot for m in metrics]) if metrics else float("nan")
    steps = ", ".join(f"{x:.2f}" for x in fit.tau_per_step_s)
    return (f"| {flight.airframe} | {name} | {fit.gain:.3f} | {fit.tau_s:.3f} ± {fit.tau_sigma_s:.3f} | "
            f"{fit.dead_time_s:.3f} | {fit.rms_rad_s:.4f} | {pure.tau_s:.3f} ± {pure.tau_sigma_s:.3f} | "
            f"{pure.rms_rad_s:.4f} | {t63:.2f} | {t90:.2f} | {overshoot * 100:.0f} % | {steps} |")


def _half_window(t_s: np.ndarray, window_s: float) -> int:
    """Samples each side for a central difference over ``window_s``, at the record's mean rate."""
    rate_hz = (len(t_s) - 1) / (t_s[-1] - t_s[0])
    return max(1, round(0.5 * window_s * rate_hz))


def _analyse(flight: Flight, window_s: float, png: Path | None) -> list[str]:
    """Print the airframe's figures; fit heading and course rates; the table rows."""
    commanded_bank = abs(math.degrees(bank_angle_rad(float(np.abs(flight.levels).max()), flight.speed_m_s)))
    print(f"{flight.airframe}: flying in its guided mode {flight.startup_s:.1f} s after launch; SITL CPU "
          f"{flight.cpu_percent:.1f} % of a core over the steps; SITL clock {flight.realtime_factor:.3f} x wall; "
          f"speed {flight.speed_m_s:.2f} m/s (flown {flight.speed_flown_m_s:.2f}); bank in the turns "
          f"{flight.bank_flown_deg:.1f} deg (coordinated at that speed: {commanded_bank:.1f}); altitude span "
          f"{flight.altitude_span_m:.1f} m; {len(flight.t_s) / (flight.t_s[-1] - flight.t_s[0]):.0f} Hz ATTITUDE, "
          f"{len(flight.course_t_s) / (flight.course_t_s[-1] - flight.course_t_s[0]):.0f} Hz LOCAL_POSITION_NED; "
          f"load {flight.loadavg}\n  setpoints: {flight.how}")
    rows, fits, windows = [], {}, {}
    records = [("heading", flight.t_s, flight.heading_rad), ("course", flight.course_t_s, flight.course_rad)]
    if len(flight.truth_t_s) > 50:
        truth_t = local_to_boot(list(zip(flight.attitude_recv_s, flight.attitude_boot_s)), flight.truth_t_s)[0]
        records += [("heading, SIH truth", truth_t, flight.truth_heading_rad),
                    ("course, SIH truth", truth_t, flight.truth_course_rad)]
    for name, t, theta in records:
        h = windows[name] = _half_window(t, window_s)
        fits[name] = fit_first_order(t, theta, flight.switch_s, flight.levels, h)
        pure = fit_first_order(t, theta, flight.switch_s, flight.levels, h, dead_time_s=0.0)
        rows.append(_row(flight, name, fits[name], pure, step_metrics(t, theta, flight.switch_s, flight.levels, h)))
    if png is not None:
        print(f"  plot: {_plot(flight, fits, windows, png)}")
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--airframes", type=comma_separated(str, "airframes", lambda a: a in AIRFRAMES,
                                                            f"among {', '.join(AIRFRAMES)}"),
                        default=AIRFRAMES)
    parser.add_argument("--step-rad-s", type=float, default=0.2, help="the step's turn rate (rad/s)")
    parser.add_argument("--step-s", type=float, default=8.0, help="how long each step is held (s)")
    parser.add_argument("--hold-s", type=float, default=8.0, help="straight flight before the first step (s)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="setpoint stream rate (Hz)")
    parser.add_argument("--copter-speed-m-s", type=float, default=3.0)
    parser.add_argument("--copter-alt-m", type=float, default=10.0)
    parser.add_argument("--copter-velocity", choices=("yaw", "integrated"), default="yaw",
                        help="copters' velocity setpoint along the current yaw (as the agent's profiles) or turned "
                             "at the commanded rate on this side")
    parser.add_argument("--plane-alt-m", type=float, default=35.0, help="altitude above home before GUIDED/OFFBOARD")
    parser.add_argument("--ready-timeout-s", type=float, default=180.0)
    parser.add_argument("--instance", type=int, default=None,
                        help="SITL instance number (its ports); default the first free one from 8")
    parser.add_argument("--png", type=Path, default=None, help="save commanded vs measured vs fitted plots here")
    parser.add_argument("--data", type=Path, default=None, help="save each flight's record here (AIRFRAME.npz)")
    parser.add_argument("--from-data", type=Path, default=None,
                        help="fit the records saved in this folder by --data instead of flying")
    parser.add_argument("--window-s", type=float, default=0.2,
                        help="central-difference window of the measured rate, applied to the model too (s)")
    parser.add_argument("-v", "--verbose", action="store_true", help="show modes, refusals and STATUSTEXT")
    args = parser.parse_args(argv)
    if args.step_rad_s <= 0 or args.step_s <= 2 or args.rate_hz < 2:
        parser.error("--step-rad-s must be > 0, --step-s > 2, --rate-hz >= 2 (autopilots drop slower streams)")

    from sitl.real_autopilots import DEFAULT_HOME, Home

    airframes = _airframes(Home(DEFAULT_HOME.lat_deg, DEFAULT_HOME.lon_deg, DEFAULT_HOME.alt_m, 0.0), args)
    print(f"turn-rate steps 0 -> +{args.step_rad_s:g} -> -{args.step_rad_s:g} -> 0 -> -{args.step_rad_s:g} -> "
          f"+{args.step_rad_s:g} -> 0 rad/s, {args.step_s:g} s each, after {args.hold_s:g} s straight; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    rows, failures = [], 0
    for name in args.airframes:
        if args.from_data is not None:
            record = args.from_data / f"{name}.npz"
            if not record.exists():
                print(f"{name}: no record {record}")
                failures += 1
                continue
            flight = load_flight(record)
        else:
            with tempfile.TemporaryDirectory(prefix=f"turn-response-{name}-") as run_dir:
                try:
                    flight = fly(airframes[name], args, Path(run_dir))
                except (FlightError, SitlNotFound, RuntimeError) as error:
                    print(f"{name}: {error}")
                    failures += 1
                    continue
            if args.data is not None:
                save_flight(flight, args.data / f"{name}.npz")
        rows.extend(_analyse(flight, args.window_s, args.png))
    print()
    print(TABLE_HEADER)
    for row in rows:
        print(row)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
