"""Mission files: the schema, its defaults, validation and loading.

A mission is a YAML mapping.  Every key below is understood; a key left out takes the default
shown (``vehicles.initial`` and ``control.law`` have none); an unknown key is an error that
names it and suggests the nearest known key.  Any problem raises :class:`MissionError`, whose
message is one line: ``FILE: KEY: what is wrong``.

The schema lives here, in ``vehicle_agent``, because the agent runs alone on a companion
computer and must read its mission (gains, law, periods) without the ground station; the GCS
and the SITL import it from here.

Key reference (units in the names; frames as in ``vehicle_agent.frames``)::

    name: mission               # free text, used for run folders
    duration_s: 300.0           # mission length
    dt_s: 0.01                  # integration step of the in-process simulator
    seed: 0                     # random initial states, message loss, jitter
    home: {lat_deg: 47.397742, lon_deg: 8.545594}   # origin of the mission frame
    target:
      start_m: [5.0, 5.0]       # mission frame: x east, y north
      speed_m_s: 0.3
      heading_rad: 0.0          # counter-clockwise from east
      turns: []                 # [{start_s, end_s, rate_rad_s}], piecewise-constant turn rate
      sensor_period_s: 1.0      # onboard target sensor; 0 = continuous
      sensor_outages: []        # [{start_s, end_s}]: the sensor sends nothing then (tests, studies)
    vehicles:
      speed_m_s: 1.0
      steering_tau_s: 1.0       # first-order steering lag (31); 0 = ideal unicycle (1)
      initial: REQUIRED         # [{position_m: [x, y], heading_rad}] or
                                # {random: {count: N, within_m: 5.0}} (uniform in a disc about
                                # the origin, uniform headings, drawn from seed)
      calibration: []           # per vehicle, how it really flies (the simulator's dynamics;
                                # `swarmtrack calibrate RUN` fits it from a flight, gcs.calibration);
                                # each entry's keys left out (or null) keep the mission's model:
        - sysid: 1              #   the vehicle (1..N), at most one entry each
          steering_tau_s: null  #   its lag (31), s (null: vehicles.steering_tau_s)
          turn_rate_gain: 1.0   #   K: it flies K u (+ bias) for the command u
          turn_rate_bias_rad_s: 0.0  # b, rad/s, added to what it flies
          dead_time_s: 0.0      #   d: it answers u(t - d); the simulator rounds d to whole dt_s
          speed_m_s: null       #   its ground speed, m/s (null: vehicles.speed_m_s; the laws still
                                #   run at vehicles.speed_m_s, as each agent does)
          speed_ramp_tau_s: 0.0 #   > 0: from rest at t = 0, speed V (1 - exp(-t / this)) (a hover start)
    control:
      law: REQUIRED             # klein (three vehicles only) | beacon
      K: 0.5                    # centroid matching gain, (4) and (14)
      alpha: 0.3                # tracking weight (11), per metre at unit speed
      omega0: 0.2               # beacon turn rate (34), rad/s; orbit radius V/omega0
      Ks: 0.1                   # beacon dissipation gain (34)
      rate_hz: 50.0             # agent control loop; 0 = every integration step
      estimator: hold           # hold (the paper) | predict (propagate held states to now)
    comms:
      period_s: 1.0             # each vehicle broadcasts its state this often; 0 = continuous
      delay_s: 0.0              # every message arrives this much later ...
      jitter_s: 0.0             # ... plus a uniform random extra in [0, jitter_s]
      loss: 0.0                 # probability that one message to one receiver is lost
      signing_key_file: null    # MAVLink 2 signing on the swarm links with this key file
                                # (relative to the mission file; see vehicle_agent.signing:
                                # 32 raw bytes or 64 hex digits, mode 0600); null = unsigned
      state_message: odometry   # odometry (ODOMETRY, 245 bytes on the wire) | compact
                                # (SWARM_STATE of the swarmtrack dialect, 40 bytes)
      radio: null               # null = no radio model (period, delay, jitter, loss only), or
                                # the shared channel of sitl.radio (a mapping; {} = defaults):
        air_rate_bps: 64000.0   #   channel bit rate; a frame's airtime is
        frame_overhead_bytes: 17  # (its bytes + this) * 8 / air_rate_bps
        queue_bytes: 1850       #   each radio's transmit buffer; a frame that does not fit is dropped
        range_m: null           #   distance at which half the frames are lost (null = no range loss)
        path_loss_exponent: 2.0 #   log-distance path loss exponent n
        shadowing_db: 4.0       #   log-normal shadowing, standard deviation
    cost:
      rho_t0_m: 10.0            # reference tracking distance of (30)
    safety:                     # where the team may fly (docs/safety.md)
      fence: null               # null = no fence, or {radius_m: R, margin_m: 10.0}: a circle about
                                # home; every start must be inside it; the agents turn back margin_m
                                # inside it (vehicle_agent.fence); real autopilots get it, further
                                # out, as their own fence
      ceiling_m: 120.0          # highest flight altitude above home: the team's altitude stack must
      floor_m: 5.0              # fit between floor and ceiling, or the mission is refused
      min_separation_m: 2.0     # the summary counts each pass of two vehicles closer than this (3D)
      target_lost:              # the target-loss ladder (vehicle_agent.target_loss), each step a
        orbit_after_s: 10.0     # time since the last target sample: orbit the last estimate,
        hold_after_s: 60.0      # then the autopilot's hold, then (null: never) return to launch;
        rtl_after_s: null       # samples back resume tracking from the orbit, and from hold or RTL
        resume_after_hold: false  # only with this; null instead of the mapping: no ladder
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
import re
from dataclasses import MISSING, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml


class MissionError(ValueError):
    """A mission file or mapping is malformed.  ``str()`` is one line: ``source: key: problem``."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}" if key else f"{source}: {problem}")


# --------------------------------------------------------------------------------------------
# Value parsers.  Each takes (value, source, key) and returns the parsed value or raises.


Parser = Callable[[Any, str, str], Any]


def describe(value: Any) -> str:
    """``repr(value)``, cut to 40 characters: for error messages."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def number(
    minimum: float | None = None,
    maximum: float | None = None,
    *,
    exclusive_minimum: bool = False,
    exclusive_maximum: bool = False,
) -> Parser:
    """A finite real number within the given bounds (ints accepted, bools refused)."""

    def parse(value: Any, source: str, key: str) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise MissionError(source, key, f"must be a number, got {describe(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise MissionError(source, key, f"must be finite, got {value}")
        if minimum is not None and (value <= minimum if exclusive_minimum else value < minimum):
            relation = ">" if exclusive_minimum else ">="
            raise MissionError(source, key, f"must be {relation} {minimum:g}, got {value:g}")
        if maximum is not None and (value >= maximum if exclusive_maximum else value > maximum):
            relation = "<" if exclusive_maximum else "<="
            raise MissionError(source, key, f"must be {relation} {maximum:g}, got {value:g}")
        return value

    return parse


def integer(minimum: int | None = None) -> Parser:
    def parse(value: Any, source: str, key: str) -> int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            raise MissionError(source, key, f"must be an integer, got {describe(value)}")
        if minimum is not None and value < minimum:
            raise MissionError(source, key, f"must be >= {minimum}, got {value}")
        return int(value)

    return parse


def choice(*options: str) -> Parser:
    def parse(value: Any, source: str, key: str) -> str:
        if value not in options:
            hint = difflib.get_close_matches(str(value), options, n=1)
            suggestion = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise MissionError(
                source, key, f"must be one of {', '.join(options)}, got {describe(value)}{suggestion}"
            )
        return str(value)

    return parse


def text(value: Any, source: str, key: str) -> str:
    if not isinstance(value, str) or not value:
        raise MissionError(source, key, f"must be a non-empty string, got {describe(value)}")
    return value


def xy(value: Any, source: str, key: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise MissionError(source, key, f"must be a pair [x, y] in metres, got {describe(value)}")
    parse = number()
    return (parse(value[0], source, f"{key}[0]"), parse(value[1], source, f"{key}[1]"))


def optional_path(value: Any, source: str, key: str) -> str | None:
    """A file path (a non-empty string), or None (YAML ``null``)."""
    return None if value is None else text(value, source, key)


def optional_number(minimum: float | None = None, **bounds: bool) -> Parser:
    """A number as :func:`number`, or None (YAML ``null``)."""
    parse_number = number(minimum, **bounds)

    def parse(value: Any, source: str, key: str) -> float | None:
        return None if value is None else parse_number(value, source, key)

    return parse


def boolean(value: Any, source: str, key: str) -> bool:
    if not isinstance(value, bool):
        raise MissionError(source, key, f"must be true or false, got {describe(value)}")
    return value


def optional_section(cls: type) -> Parser:
    """A section, or None (YAML ``null``): ``{}`` is the section with every default."""

    def parse(value: Any, source: str, key: str) -> Any:
        return None if value is None else _build(cls, value, source, key)

    return parse


def section(cls: type) -> Parser:
    def parse(value: Any, source: str, key: str) -> Any:
        return _build(cls, value, source, key)

    return parse


def list_of(cls: type) -> Parser:
    def parse(value: Any, source: str, key: str) -> tuple:
        if not isinstance(value, list):
            raise MissionError(source, key, f"must be a list, got {describe(value)}")
        return tuple(_build(cls, item, source, f"{key}[{i}]") for i, item in enumerate(value))

    return parse


def spec(parse: Parser, default: Any = ..., doc: str = "") -> Any:
    """A schema field: its parser, its default (``...`` = required) and its documentation."""
    if default is ...:
        return field(metadata={"parse": parse, "doc": doc})
    return field(default=default, metadata={"parse": parse, "doc": doc})


def _build(cls: type, data: Any, source: str, key: str) -> Any:
    """Build dataclass ``cls`` from mapping ``data``, checking every key."""
    if not isinstance(data, dict):
        raise MissionError(source, key or "(top level)", f"must be a mapping, got {describe(data)}")
    schema = [f for f in fields(cls) if "parse" in f.metadata]
    known = [f.name for f in schema]
    for name in data:
        if name not in known:
            hint = difflib.get_close_matches(str(name), known, n=1, cutoff=0.5)
            where = f"{key}.{name}" if key else str(name)
            suggestion = f"; did you mean {hint[0]!r}?" if hint else f"; known keys: {', '.join(known)}"
            raise MissionError(source, where, f"unknown key{suggestion}")
    values = {}
    for f in schema:
        where = f"{key}.{f.name}" if key else f.name
        if f.name in data:
            values[f.name] = f.metadata["parse"](data[f.name], source, where)
        elif f.default is not MISSING:
            continue  # the documented default applies
        else:
            raise MissionError(source, where, "is required")
    return cls(**values)


# --------------------------------------------------------------------------------------------
# The schema.


@dataclass(frozen=True)
class Home:
    lat_deg: float = spec(number(-90.0, 90.0), 47.397742, "latitude of the mission origin")
    lon_deg: float = spec(number(-180.0, 180.0), 8.545594, "longitude of the mission origin")


@dataclass(frozen=True)
class TurnSegment:
    start_s: float = spec(number(0.0), doc="segment start, mission time")
    end_s: float = spec(number(0.0), doc="segment end, mission time")
    rate_rad_s: float = spec(number(), doc="target turn rate during the segment, left positive")


@dataclass(frozen=True)
class Outage:
    start_s: float = spec(number(0.0), doc="the sensor goes quiet, mission time")
    end_s: float = spec(number(0.0), doc="and speaks again")


@dataclass(frozen=True)
class Target:
    start_m: tuple[float, float] = spec(xy, (5.0, 5.0), "initial position, mission frame")
    speed_m_s: float = spec(number(0.0), 0.3, "ground speed")
    heading_rad: float = spec(number(), 0.0, "initial heading, CCW from east")
    turns: tuple[TurnSegment, ...] = spec(list_of(TurnSegment), (), "turn-rate segments")
    sensor_period_s: float = spec(number(0.0), 1.0, "onboard target sensor period; 0 = continuous")
    sensor_outages: tuple[Outage, ...] = spec(list_of(Outage), (), "windows in which the sensor sends nothing")

    def sensing(self, time_s: float) -> bool:
        """Whether the sensor reports at ``time_s`` (outside every outage, ``[start_s, end_s)``)."""
        return not any(o.start_s <= time_s < o.end_s for o in self.sensor_outages)


@dataclass(frozen=True)
class InitialState:
    position_m: tuple[float, float] = spec(xy, doc="initial position, mission frame")
    heading_rad: float = spec(number(), doc="initial heading, CCW from east")


@dataclass(frozen=True)
class RandomInitial:
    count: int = spec(integer(1), doc="number of vehicles")
    within_m: float = spec(number(0.0), 5.0, "radius of the disc about the origin")


@dataclass(frozen=True)
class RandomInitialWrapper:
    random: RandomInitial = spec(section(RandomInitial), doc="draw initial states from seed")


def initial_states(value: Any, source: str, key: str) -> tuple[InitialState, ...] | RandomInitial:
    if isinstance(value, list):
        if not value:
            raise MissionError(source, key, "must list at least one vehicle")
        return list_of(InitialState)(value, source, key)
    if isinstance(value, dict):
        return _build(RandomInitialWrapper, value, source, key).random
    raise MissionError(
        source,
        key,
        "must be a list of {position_m, heading_rad} or {random: {count, within_m}}, "
        f"got {describe(value)}",
    )


@dataclass(frozen=True)
class VehicleCalibration:
    """How one vehicle really flies, for the simulator (``gcs.calibration`` fits it from a flight's
    tlog): it turns at ``omega`` with ``steering_tau_s * d(omega)/dt = turn_rate_gain *
    u(t - dead_time_s) + turn_rate_bias_rad_s - omega`` for its agent's command ``u``, at
    ``speed_m_s`` (ramped up from rest with ``speed_ramp_tau_s``).  A key left out or null keeps
    the mission's model (``vehicles.steering_tau_s``, ``vehicles.speed_m_s``)."""

    sysid: int = spec(integer(1), doc="the vehicle (1..N)")
    steering_tau_s: float | None = spec(optional_number(0.0), None, "its steering lag (31), s; null = the mission's")
    turn_rate_gain: float = spec(number(0.0, exclusive_minimum=True), 1.0, "flown / commanded turn rate")
    turn_rate_bias_rad_s: float = spec(number(), 0.0, "turn rate flown at zero command, rad/s")
    dead_time_s: float = spec(number(0.0), 0.0, "delay before it answers a command, s (whole dt_s steps)")
    speed_m_s: float | None = spec(optional_number(0.0, exclusive_minimum=True), None,
                                   "its ground speed, m/s; null = the mission's")
    speed_ramp_tau_s: float = spec(number(0.0), 0.0, "> 0: speed V (1 - exp(-t / this)) from rest at t = 0")


@dataclass(frozen=True)
class Vehicles:
    initial: tuple[InitialState, ...] | RandomInitial = spec(initial_states, doc="initial states")
    speed_m_s: float = spec(number(0.0, exclusive_minimum=True), 1.0, "constant airspeed")
    steering_tau_s: float = spec(number(0.0), 1.0, "steering lag (31); 0 = ideal unicycle")
    calibration: tuple[VehicleCalibration, ...] = spec(list_of(VehicleCalibration), (),
                                                       "per vehicle, how it really flies (simulator only)")

    def calibration_of(self, sysid: int) -> VehicleCalibration:
        """Vehicle ``sysid``'s calibration with the mission's values filled in (the defaults: the
        mission's model, unchanged, for a vehicle without an entry)."""
        entry = next((c for c in self.calibration if c.sysid == sysid), VehicleCalibration(sysid=sysid))
        return replace(entry, steering_tau_s=self.steering_tau_s if entry.steering_tau_s is None else entry.steering_tau_s,
                       speed_m_s=self.speed_m_s if entry.speed_m_s is None else entry.speed_m_s)


@dataclass(frozen=True)
class Control:
    law: str = spec(choice("klein", "beacon"), doc="spacing term: klein (28) or beacon (34)")
    K: float = spec(number(0.0, exclusive_minimum=True), 0.5, "centroid matching gain")
    alpha: float = spec(number(0.0, exclusive_minimum=True), 0.3, "tracking weight (11)")
    omega0: float = spec(number(0.0, exclusive_minimum=True), 0.2, "beacon turn rate (34), rad/s")
    Ks: float = spec(number(0.0), 0.1, "beacon dissipation gain (34)")
    rate_hz: float = spec(number(0.0), 50.0, "control loop rate; 0 = every integration step")
    estimator: str = spec(choice("hold", "predict"), "hold", "neighbour/target estimator")


@dataclass(frozen=True)
class Radio:
    """The shared radio channel (:mod:`sitl.radio`, which documents the model and where its
    defaults come from)."""

    air_rate_bps: float = spec(number(0.0, exclusive_minimum=True), 64000.0, "air bit rate of the channel")
    frame_overhead_bytes: float = spec(number(0.0), 17.0, "radio-layer bytes added to every frame on the air")
    queue_bytes: int = spec(integer(1), 1850, "each radio's transmit buffer (bytes)")
    range_m: float | None = spec(optional_number(0.0, exclusive_minimum=True), None,
                                 "distance at which half the frames are lost; null = no range loss")
    path_loss_exponent: float = spec(number(0.0, exclusive_minimum=True), 2.0, "log-distance path loss exponent")
    shadowing_db: float = spec(number(0.0, exclusive_minimum=True), 4.0, "log-normal shadowing sigma (dB)")


@dataclass(frozen=True)
class Comms:
    period_s: float = spec(number(0.0), 1.0, "broadcast period; 0 = continuous")
    delay_s: float = spec(number(0.0), 0.0, "delivery delay of every message")
    jitter_s: float = spec(number(0.0), 0.0, "extra uniform delay in [0, jitter_s]")
    loss: float = spec(number(0.0, 1.0, exclusive_maximum=True), 0.0, "loss probability per receiver")
    signing_key_file: str | None = spec(optional_path, None, "sign the swarm links with this key file (a path, "
                                        "relative to the mission file; never the key itself)")
    state_message: str = spec(choice("odometry", "compact"), "odometry",
                              "the state broadcast: ODOMETRY or the dialect's SWARM_STATE")
    radio: Radio | None = spec(optional_section(Radio), None, "the shared radio channel; null = none")


@dataclass(frozen=True)
class Cost:
    rho_t0_m: float = spec(number(0.0), 10.0, "reference tracking distance (30)")


@dataclass(frozen=True)
class Fence:
    radius_m: float = spec(number(0.0, exclusive_minimum=True), doc="a circle about home (the mission frame's origin)")
    margin_m: float = spec(number(0.0, exclusive_minimum=True), 10.0,
                           "the agent turns back this far inside the circle (vehicle_agent.fence)")


@dataclass(frozen=True)
class TargetLost:
    """The target-loss ladder (``vehicle_agent.target_loss``): each step a time since the last
    usable target sample; null = never that step."""

    orbit_after_s: float | None = spec(optional_number(0.0, exclusive_minimum=True), 10.0,
                                       "orbit the last estimate (the target held still there)")
    hold_after_s: float | None = spec(optional_number(0.0, exclusive_minimum=True), 60.0,
                                      "hand the vehicle to its autopilot's hold")
    rtl_after_s: float | None = spec(optional_number(0.0, exclusive_minimum=True), None, "then return to launch")
    resume_after_hold: bool = spec(boolean, False, "take the vehicle back from hold or RTL when samples return")


@dataclass(frozen=True)
class Safety:
    """Where the team may fly (``docs/safety.md``): checked before anything starts, and set on real
    autopilots as their own fence (``vehicle_agent.profiles.Profile.fence_params``)."""

    fence: Fence | None = spec(optional_section(Fence), None, "the horizontal fence; null = none")
    ceiling_m: float = spec(number(0.0, exclusive_minimum=True), 120.0, "highest flight altitude above home")
    floor_m: float = spec(number(0.0), 5.0, "lowest flight altitude above home (once airborne)")
    min_separation_m: float = spec(number(0.0), 2.0, "two vehicles closer than this (3D) count as a pass too close")
    target_lost: TargetLost | None = spec(optional_section(TargetLost), TargetLost(),
                                          "the target-loss ladder; null = track the last estimate for good")


@dataclass(frozen=True)
class Mission:
    vehicles: Vehicles = spec(section(Vehicles), doc="the team")
    control: Control = spec(section(Control), doc="the control law")
    name: str = spec(text, "mission", "free text, names run folders")
    duration_s: float = spec(number(0.0, exclusive_minimum=True), 300.0, "mission length")
    dt_s: float = spec(number(0.0, exclusive_minimum=True), 0.01, "in-process integration step")
    seed: int = spec(integer(0), 0, "seed of every random draw")
    home: Home = spec(section(Home), Home(), "mission origin")
    target: Target = spec(section(Target), Target(), "the ground target")
    comms: Comms = spec(section(Comms), Comms(), "the radio network")
    cost: Cost = spec(section(Cost), Cost(), "the cost (29)/(30)")
    safety: Safety = spec(section(Safety), Safety(), "fence, ceiling and floor")
    source: str = field(default="<mission>", compare=False, repr=False)

    @property
    def vehicle_count(self) -> int:
        initial = self.vehicles.initial
        return initial.count if isinstance(initial, RandomInitial) else len(initial)

    @property
    def vehicle_sysids(self) -> frozenset[int]:
        """The team's MAVLink system ids: vehicle k (1-based) flies, and its agent speaks, as sysid k."""
        return frozenset(range(1, self.vehicle_count + 1))

    def initial_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial ``(position_m, heading_rad)``: (N,) complex and (N,) float.

        Random initial states are uniform in the disc ``within_m`` about the origin with
        uniform headings, drawn from ``seed`` (stream 0; other streams are for the network).
        """
        initial = self.vehicles.initial
        if isinstance(initial, RandomInitial):
            rng = np.random.default_rng([self.seed, 0])
            radius = initial.within_m * np.sqrt(rng.uniform(size=initial.count))
            bearing = rng.uniform(0.0, 2.0 * np.pi, size=initial.count)
            heading = rng.uniform(-np.pi, np.pi, size=initial.count)
            return radius * np.exp(1j * bearing), heading
        position = np.array([s.position_m[0] + 1j * s.position_m[1] for s in initial])
        heading = np.array([s.heading_rad for s in initial], dtype=float)
        return position, heading

    def to_dict(self) -> dict[str, Any]:
        """The resolved mission (every default filled in) as plain YAML-ready data."""
        return _to_plain(self)


def _to_plain(value: Any) -> Any:
    if is_dataclass(value):
        if isinstance(value, RandomInitial):
            return {"random": {f.name: getattr(value, f.name) for f in fields(value)}}
        return {f.name: _to_plain(getattr(value, f.name)) for f in fields(value) if f.name != "source"}
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value


def _check_consistency(mission: Mission) -> None:
    """Checks that involve more than one key."""
    src = mission.source
    n = mission.vehicle_count
    if mission.control.law == "klein" and n != 3:
        raise MissionError(
            src, "control.law", f"klein's spacing law (28) needs exactly 3 vehicles, the mission has {n}"
        )
    comms = mission.comms
    if comms.period_s == 0.0 and (comms.delay_s > 0.0 or comms.jitter_s > 0.0 or comms.loss > 0.0):
        raise MissionError(
            src,
            "comms.period_s",
            "is 0 (continuous), which cannot be combined with a non-zero delay_s, jitter_s or loss",
        )
    if comms.period_s == 0.0 and comms.radio is not None:
        raise MissionError(src, "comms.radio", "needs broadcasts (comms.period_s > 0); continuous knowledge has no radio")
    seen: set[int] = set()
    for i, entry in enumerate(mission.vehicles.calibration):
        if entry.sysid > n:
            raise MissionError(src, f"vehicles.calibration[{i}].sysid", f"is {entry.sysid}, the team has vehicles 1..{n}")
        if entry.sysid in seen:
            raise MissionError(src, f"vehicles.calibration[{i}].sysid", f"vehicle {entry.sysid} is calibrated twice")
        seen.add(entry.sysid)
    for i, turn in enumerate(mission.target.turns):
        if turn.end_s <= turn.start_s:
            raise MissionError(src, f"target.turns[{i}]", "end_s must be after start_s")
    for i, outage in enumerate(mission.target.sensor_outages):
        if outage.end_s <= outage.start_s:
            raise MissionError(src, f"target.sensor_outages[{i}]", "end_s must be after start_s")
    _check_safety(mission)
    if mission.dt_s > mission.duration_s:
        raise MissionError(src, "dt_s", f"must not exceed duration_s ({mission.duration_s:g})")
    if mission.control.rate_hz > 0 and 1.0 / mission.control.rate_hz < mission.dt_s * (1 - 1e-9):
        raise MissionError(
            src, "control.rate_hz", f"control period is shorter than dt_s ({mission.dt_s:g} s)"
        )


def _check_safety(mission: Mission) -> None:
    """The safety section against itself and the starts: a ceiling above the floor, every start
    inside the fence (a random draw's whole disc)."""
    src, safety = mission.source, mission.safety
    ladder = safety.target_lost
    if ladder is not None:
        steps = [(name, getattr(ladder, name)) for name in ("orbit_after_s", "hold_after_s", "rtl_after_s")
                 if getattr(ladder, name) is not None]
        for (before, earlier), (name, later) in zip(steps, steps[1:]):
            if later <= earlier:
                raise MissionError(src, f"safety.target_lost.{name}", f"must come after {before} ({earlier:g} s), "
                                   f"got {later:g} s")
        period = mission.target.sensor_period_s
        if steps and steps[0][1] <= period:
            raise MissionError(src, f"safety.target_lost.{steps[0][0]}", f"must exceed target.sensor_period_s "
                               f"({period:g} s): every gap between samples would be a loss")
    if safety.ceiling_m <= safety.floor_m:
        raise MissionError(src, "safety.ceiling_m", f"must be above safety.floor_m ({safety.floor_m:g} m), "
                           f"got {safety.ceiling_m:g} m")
    if safety.fence is None:
        return
    radius_m = safety.fence.radius_m
    if safety.fence.margin_m >= radius_m:
        raise MissionError(src, "safety.fence.margin_m", f"must be less than safety.fence.radius_m ({radius_m:g} m), "
                           f"got {safety.fence.margin_m:g} m")
    initial = mission.vehicles.initial
    if isinstance(initial, RandomInitial):
        if initial.within_m > radius_m:
            raise MissionError(src, "vehicles.initial.random.within_m", f"{initial.within_m:g} m reaches outside "
                               f"safety.fence.radius_m ({radius_m:g} m)")
        return
    for k, start in enumerate(initial):
        distance_m = math.hypot(*start.position_m)
        if distance_m > radius_m:
            raise MissionError(src, f"vehicles.initial[{k}].position_m", f"starts {distance_m:.1f} m from home, "
                               f"outside safety.fence.radius_m ({radius_m:g} m)")


class _MissionLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats: ``1e-3`` and ``5E2`` are numbers, not strings
    (YAML 1.1, which PyYAML follows, demands a dot in the mantissa)."""


_MissionLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:float"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_MissionLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def mission_from_dict(data: Any, source: str = "<mission>") -> Mission:
    """Validate ``data`` (a parsed YAML mapping) and build a :class:`Mission`."""
    mission = _build(Mission, data, source, "")
    mission = replace(mission, source=source)
    _check_consistency(mission)
    return mission


def load_mission(path: str | Path, overrides: dict[str, Any] | None = None) -> Mission:
    """Read and validate a mission file; ``overrides`` maps dotted keys to values.  A relative
    ``comms.signing_key_file`` is made absolute, relative to the mission file's folder."""
    source = str(path)
    data = read_yaml(path)
    if overrides:
        data = apply_overrides(data, overrides, source)
    mission = mission_from_dict(data, source)
    key_file = mission.comms.signing_key_file
    if key_file is not None:  # relative to the mission file, so that a resolved copy elsewhere still finds it
        key_file = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(source)), os.path.expanduser(key_file)))
        mission = replace(mission, comms=replace(mission.comms, signing_key_file=key_file))
    return mission


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file the way mission files are parsed (YAML 1.2 floats); a missing,
    unreadable or malformed file raises a one-line :class:`MissionError` naming it."""
    source = str(path)
    try:
        raw = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise MissionError(source, "", f"cannot be read ({error})") from None
    try:
        data = yaml.load(raw, Loader=_MissionLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}: " if mark else ""
        problem = getattr(error, "problem", None) or str(error).splitlines()[0]
        raise MissionError(source, "", f"not valid YAML: {where}{problem}") from None
    return data


def apply_overrides(data: Any, overrides: dict[str, Any], source: str) -> dict[str, Any]:
    """Return a deep copy of mapping ``data`` with dotted keys set (``{"comms.delay_s": 1.0}``)."""
    if not isinstance(data, dict):
        raise MissionError(source, "(top level)", f"must be a mapping, got {describe(data)}")
    result = _deep_copy(data)
    for dotted, value in overrides.items():
        node = result
        parts = dotted.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise MissionError(source, dotted, f"{part!r} is not a mapping")
            node = child
        node[parts[-1]] = _deep_copy(value)
    return result


def with_overrides(mission: Mission, overrides: dict[str, Any]) -> Mission:
    """A copy of ``mission`` with dotted keys changed, validated like a file."""
    data = apply_overrides(mission.to_dict(), overrides, mission.source)
    return mission_from_dict(data, mission.source)


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_deep_copy(v) for v in value]
    return value
