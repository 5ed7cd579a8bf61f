"""The simulator calibrated from a flight: ``swarmtrack calibrate RUN_DIR``.

From a run's own telemetry (``mission.tlog``: every vehicle's ``GLOBAL_POSITION_INT`` as the
logger heard it, and each agent's commanded turn rate, ``NAMED_VALUE_FLOAT cmd_rate`` from the
vehicle's sysid, stamped with mission milliseconds) this fits, per vehicle, how it answered its
agent from mission time 0 to the end:

* the course rate (the direction of motion, what the laws' heading is: not the yaw) against the
  command, with ``sitl.response_fit.fit_ticked_commands``: the lag tau of (31), the gain K (flown
  over commanded), the dead time d and a bias b, in ``tau d(omega)/dt = K u(t - d) + b - omega``;
  the command is the agent's, logged every ``REPORT_PERIOD_S`` and put back on the mission's
  control ticks by linear interpolation (the law's command is smooth); the course from the
  reported ground velocity, used where the vehicle moves at over half its speed;
* the ground speed (per mission second: a SITL whose clock runs slow flies slower in mission
  time): its mean once up to speed, and for a vehicle that starts from rest (a copter
  hovering at t = 0, under ``HOVER_START_FRACTION`` of its speed) the time constant of a
  first-order ramp with the same distance lost to it (``speed_ramp_tau_s``: the integral of
  ``1 - v/V`` up to 90 % of V, over 0.9);
* the fit's quality: rms residual against the measured rate's own rms (the share of its variance
  explained: under ``FIRST_ORDER_EXPLAINED`` the table says the response is not first-order, and
  only tau + d is determined), samples used.

The vehicles' timestamps are their boot clocks placed on mission time by the lower envelope of
(reception - stamp), window by window: the logger's arrival times less their jitter, following a
SITL clock that runs slow under load.

:func:`calibration_block` turns the fits into a mission file's ``vehicles.calibration``
(``vehicle_agent.mission.VehicleCalibration``), which ``sitl.simulator`` flies per vehicle and
``gcs.mission_summary.as_flown`` uses for a real-autopilot run.  Which parameters it writes is
:data:`BLOCK_KEYS` (what moved J on the runs measured, ``docs/fidelity.md``).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sitl.response_fit import fit_ticked_commands
from vehicle_agent import frames
from vehicle_agent.conventions import AUTOPILOT_COMPID
from vehicle_agent.mission import Mission, load_mission, with_overrides

#: A vehicle whose speed at mission time 0 is under this share of its mean speed started from rest.
HOVER_START_FRACTION = 0.5
#: The course is used where the ground speed is over this share of the vehicle's mean speed.
COURSE_SPEED_FRACTION = 0.5
#: Fewest course rates a fit needs (at 10 Hz of telemetry: 3 s of flight).
MIN_RATE_SAMPLES = 30
#: Below this share of the course rate's variance explained, the table says the response is not
#: first-order: its tau and dead time are then not separately determined (their sum is).  Measured:
#: our SITL 0.995-0.998, ArduCopter 0.992-0.999, ArduPlane 0.972-0.978 (it rings), PX4 quads 0.43-0.72.
FIRST_ORDER_EXPLAINED = 0.98
#: What :func:`calibration_block` writes: what moved the simulator toward the stack on the runs
#: measured (``bench/calibration_terms.py``, docs/fidelity.md).  The gain is neutral where it is 1
#: (ArduCopter 0.99-1.02) and brings PX4 quads (0.86-0.96) closer; the bias (a few mrad/s) moved J
#: the wrong way, and is printed, not simulated.
BLOCK_KEYS = ("steering_tau_s", "turn_rate_gain", "dead_time_s", "speed_m_s", "speed_ramp_tau_s")


class CalibrationError(ValueError):
    """A run that cannot be calibrated; ``str()`` is one line."""


@dataclass(frozen=True)
class VehicleFit:
    """One vehicle's response as flown; rates rad/s, times s, speeds m/s."""

    sysid: int
    steering_tau_s: float
    turn_rate_gain: float
    dead_time_s: float
    turn_rate_bias_rad_s: float
    rms_rad_s: float
    rate_rms_rad_s: float
    samples: int
    speed_m_s: float
    speed_ramp_tau_s: float
    start_speed_m_s: float

    @property
    def explained(self) -> float:
        """The share of the course rate's variance the fitted model explains (1 - (rms / rate rms)^2)."""
        return 1.0 - (self.rms_rad_s / self.rate_rms_rad_s) ** 2 if self.rate_rms_rad_s > 0 else 0.0

    def block(self, keys: tuple[str, ...] = BLOCK_KEYS) -> dict:
        """This vehicle's entry of ``vehicles.calibration``, rounded for a file (a dead time fitted
        below 0, which the clocks' small disagreement can give, as 0)."""
        digits = {"steering_tau_s": 3, "turn_rate_gain": 3, "dead_time_s": 3, "turn_rate_bias_rad_s": 4,
                  "speed_m_s": 3, "speed_ramp_tau_s": 3}
        value = {key: round(float(getattr(self, key)), digits[key]) for key in keys}
        if "dead_time_s" in value:
            value["dead_time_s"] = max(value["dead_time_s"], 0.0)
        return {"sysid": self.sysid, **value}


@dataclass
class Flight:
    """One vehicle's telemetry on mission time: its agent's commands and its ground velocity."""

    command_s: list[float]
    command_rad_s: list[float]
    velocity: list[tuple[float, float, complex]]  # (reception mission s, boot s, velocity m/s mission frame)


def run_epoch_unix_s(run_dir: Path) -> float | None:
    """A run folder's mission epoch (``processes.json``, or the ``epoch`` file); None if neither."""
    try:
        return float(json.loads((run_dir / "processes.json").read_text(encoding="utf-8"))["epoch_unix_s"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        return float((run_dir / "epoch").read_text(encoding="utf-8").split()[0])
    except (OSError, ValueError, IndexError):
        return None


def read_flights(tlog: Path, mission: Mission, epoch_unix_s: float | None) -> dict[int, Flight]:
    """Every vehicle's commands and velocity from ``tlog``, by sysid.  Without an epoch, the agents'
    SYSTEM_TIME gives it (their boot is mission time 0)."""
    from gcs.tlog import read_tlog

    flights = {k: Flight([], [], []) for k in mission.vehicle_sysids}
    records = [(r.timestamp_us, r.message) for r in read_tlog(tlog)]
    if epoch_unix_s is None:
        for _, m in records:
            if m.get_type() == "SYSTEM_TIME" and m.get_srcSystem() in flights and m.get_srcComponent() != AUTOPILOT_COMPID \
                    and m.time_unix_usec > 0:
                epoch_unix_s = m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3
                break
        else:
            raise CalibrationError(f"{tlog}: no mission epoch (no processes.json beside it and no agent SYSTEM_TIME)")
    for stamp_us, m in records:
        sysid = m.get_srcSystem()
        flight = flights.get(sysid)
        if flight is None:
            continue
        kind = m.get_type()
        received_s = stamp_us / 1e6 - epoch_unix_s
        if kind == "GLOBAL_POSITION_INT" and m.get_srcComponent() == AUTOPILOT_COMPID:
            flight.velocity.append((received_s, m.time_boot_ms / 1e3, frames.ned_to_mission_one(m.vx / 100.0, m.vy / 100.0)))
        elif kind == "NAMED_VALUE_FLOAT" and m.get_srcComponent() != AUTOPILOT_COMPID and received_s > -0.5 \
                and m.name.rstrip("\0") == "cmd_rate" and math.isfinite(m.value):
            flight.command_s.append(m.time_boot_ms / 1e3)  # (mission ms: the agent's boot is mission time 0)
            flight.command_rad_s.append(float(m.value))
    return flights


def boot_to_mission_s(received_s: np.ndarray, boot_s: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    """Each message's boot stamp on mission time: through the lowest (reception - stamp) of each
    ``window_s`` of boot time (the quickest arrivals), interpolated between windows.  Piecewise,
    not one line: a loaded SITL's clock runs slow at times (ArduCopter's lost 6 s of 30 on a busy
    machine), and its physics then answers the agents, who keep mission time, that much later."""
    offset = received_s - boot_s
    edges = np.arange(boot_s.min(), boot_s.max() + window_s, window_s)
    which = np.digitize(boot_s, edges)
    points = []
    for w in np.unique(which):
        inside = np.flatnonzero(which == w)
        quickest = inside[np.argmin(offset[inside])]
        points.append((boot_s[quickest], offset[quickest]))
    b, o = np.array(points).T
    return boot_s + np.interp(boot_s, b, o)


def fit_vehicle(sysid: int, flight: Flight, mission: Mission) -> VehicleFit:
    """One vehicle's fit from mission time 0 to its last command; ``CalibrationError`` (one line)
    when it has too little data."""
    if len(flight.command_s) < 10:
        raise CalibrationError(f"vehicle {sysid}: {len(flight.command_s)} commands logged from mission time 0 "
                               "(cmd_rate from its agent): too few to fit")
    if len(flight.velocity) < MIN_RATE_SAMPLES:
        raise CalibrationError(f"vehicle {sysid}: {len(flight.velocity)} GLOBAL_POSITION_INT in the tlog: too few to fit")
    order = np.argsort(flight.command_s, kind="stable")
    command_s = np.asarray(flight.command_s)[order]
    command = np.asarray(flight.command_rad_s)[order]
    received = np.array([v[0] for v in flight.velocity])
    boot = np.array([v[1] for v in flight.velocity])
    velocity = np.array([v[2] for v in flight.velocity])
    order = np.argsort(boot, kind="stable")
    received, boot, velocity = received[order], boot[order], velocity[order]
    t = boot_to_mission_s(received, boot)
    # the velocity is per second of the vehicle's clock: per mission second it is that over the
    # clock's rate (a SITL running slow flies slower in mission time)
    clock_rate = np.gradient(t, boot) if len(t) > 1 else np.ones(len(t))
    clock_rate = np.where(np.isfinite(clock_rate) & (clock_rate > 0), clock_rate, 1.0)
    end_s = min(command_s[-1], mission.duration_s)
    flown = (t >= 0.0) & (t <= end_s)
    t, velocity, clock_rate = t[flown], velocity[flown], clock_rate[flown]
    speed = np.abs(velocity) / clock_rate
    if len(t) < MIN_RATE_SAMPLES:
        raise CalibrationError(f"vehicle {sysid}: {len(t)} velocity reports between mission time 0 and its last command: "
                               "too few to fit")
    mean_speed, ramp_tau_s, start_speed = _speed(t, speed)

    period_s = 1.0 / mission.control.rate_hz if mission.control.rate_hz > 0 else 0.0
    ticks = np.arange(0.0, end_s + 1e-9, period_s) if period_s > 0 else command_s
    command_at_ticks = np.interp(ticks, command_s, command)
    try:
        fit = fit_ticked_commands(ticks, command_at_ticks, t, np.angle(velocity),
                                  valid=speed > COURSE_SPEED_FRACTION * mean_speed, min_samples=MIN_RATE_SAMPLES)
    except ValueError as error:
        raise CalibrationError(f"vehicle {sysid}: {error}") from None
    return VehicleFit(sysid, fit.tau_s, fit.gain, fit.dead_time_s, fit.bias_rad_s, fit.rms_rad_s, fit.rate_rms_rad_s,
                      fit.samples, mean_speed, ramp_tau_s, start_speed)


def _speed(t: np.ndarray, speed: np.ndarray) -> tuple[float, float, float]:
    """``(mean speed once up to it, ramp time constant (0: none), speed at t = 0)``."""
    start = float(speed[0])
    mean = float(np.mean(speed))
    if start >= HOVER_START_FRACTION * mean:
        return mean, 0.0, start
    up = np.flatnonzero(speed >= 0.9 * np.mean(speed[len(speed) // 2:]))
    t90 = t[up[0]] if len(up) else t[-1]
    steady = float(np.mean(speed[t >= t90]))
    before = t <= t90
    lost = np.trapezoid(1.0 - speed[before] / steady, t[before]) if before.sum() > 1 else 0.0
    return steady, max(float(lost) / 0.9, 0.0), start


def calibrate(path: Path, mission_path: Path | None = None,
              mission: Mission | None = None) -> tuple[Mission, dict[int, VehicleFit], dict[int, str]]:
    """Fit every vehicle of a run: ``path`` a run folder (its ``mission.tlog``, ``mission.yaml``,
    epoch) or a ``.tlog`` (with ``mission_path`` or ``mission``, else the ``mission.yaml`` beside
    it; the epoch from ``processes.json`` beside it or the agents' SYSTEM_TIME).  Returns the
    mission, the fits by sysid and, for a vehicle that could not be fitted, why (one line)."""
    path = Path(path)
    if path.is_dir():
        tlog = path / "mission.tlog"
        if not tlog.is_file():
            raise CalibrationError(f"{path}: no mission.tlog in this folder (a run folder of `swarmtrack mission run`?)")
        mission_file = mission_path or path / "mission.yaml"
        run_dir = path
    else:
        if not path.is_file():
            raise CalibrationError(f"{path}: no such file or folder")
        tlog = path
        run_dir = path.parent
        mission_file = mission_path or run_dir / "mission.yaml"
    if mission is None:
        if not Path(mission_file).is_file():
            raise CalibrationError(f"{mission_file}: no mission file (give it with --mission)")
        mission = load_mission(mission_file)
    flights = read_flights(tlog, mission, run_epoch_unix_s(run_dir))
    fits, problems = {}, {}
    for sysid, flight in sorted(flights.items()):
        try:
            fits[sysid] = fit_vehicle(sysid, flight, mission)
        except CalibrationError as error:
            problems[sysid] = str(error)
    return mission, fits, problems


def calibration_block(fits: dict[int, VehicleFit], keys: tuple[str, ...] = BLOCK_KEYS) -> list[dict]:
    """``vehicles.calibration`` for the fitted vehicles, in sysid order."""
    return [fits[k].block(keys) for k in sorted(fits)]


def calibrated_mission(mission: Mission, fits: dict[int, VehicleFit], keys: tuple[str, ...] = BLOCK_KEYS) -> Mission:
    """``mission`` with the fitted block as its ``vehicles.calibration``."""
    return with_overrides(mission, {"vehicles.calibration": calibration_block(fits, keys)})


def table(fits: dict[int, VehicleFit], problems: dict[int, str]) -> str:
    """The fits as a text table, one line per vehicle (and each problem)."""
    lines = ["sysid  tau_s  gain   dead_s  bias_rad_s  rms/rate_rms  explained  samples  speed_m_s  ramp_tau_s  start_m_s"]
    for k in sorted(set(fits) | set(problems)):
        if k in problems:
            lines.append(f"{k:5d}  not fitted: {problems[k]}")
            continue
        f = fits[k]
        lines.append(f"{k:5d}  {f.steering_tau_s:5.3f}  {f.turn_rate_gain:5.3f}  {f.dead_time_s:6.3f}  "
                     f"{f.turn_rate_bias_rad_s:10.4f}  {f.rms_rad_s:.4f}/{f.rate_rms_rad_s:.4f}  {100 * f.explained:8.1f}%  "
                     f"{f.samples:7d}  {f.speed_m_s:9.3f}  {f.speed_ramp_tau_s:10.3f}  {f.start_speed_m_s:9.3f}"
                     + ("" if f.explained >= FIRST_ORDER_EXPLAINED else
                        f"  (not first-order: tau + dead time {f.steering_tau_s + f.dead_time_s:.2f} s is, each alone is not)"))
    return "\n".join(lines)


def to_dict(fits: dict[int, VehicleFit], problems: dict[int, str]) -> dict:
    """JSON-ready fits and problems, by sysid (as strings)."""
    return {"fits": {str(k): asdict(f) for k, f in sorted(fits.items())},
            "problems": {str(k): p for k, p in sorted(problems.items())}}
