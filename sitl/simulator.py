"""The in-process simulator: a batch of missions, vectorised in numpy, no sockets.

Each mission is flown exactly as the multi-process stack flies it, but in lock-step:

* the integration step is ``dt_s`` (:func:`sitl.dynamics.step`, exact on arcs);
* each vehicle's control loop runs at ``control.rate_hz`` (0: every step) and holds its
  command between ticks; it computes the command from its own true state, its neighbour
  table (``sitl.broadcast_model``) and its target estimate, with the agent's own law
  (:func:`vehicle_agent.laws.turn_rate_command`);
* the target sensor samples the true target at t = 0, ``sensor_period_s``, ... (0: every
  control tick) and the estimate is held (``estimator: hold``) or propagated to the control
  time with the reported velocity (``estimator: predict``, which also propagates each held
  neighbour state along the arc of its reported turn rate);
* the cost (29) is sampled at every integration step, t = 0 and t = duration included;
* with ``vehicles.calibration`` each vehicle flies its own response (``_flown_command``): its lag,
  ``gain * u(t - d) + bias`` for its agent's command ``u`` (d in whole steps, 0 before t = 0), at
  its own speed, ramped up from rest if it has a ramp; its agent's law still runs at the mission's
  ``vehicles.speed_m_s``.  Without the block (or with every value the mission's) the numbers are
  the uncalibrated ones bit for bit.

Within one step at time t the order is: broadcasts at t, deliveries due by t, sensor sample,
control, cost sample, integration to t + dt.  Missions with the same ``dt_s``,
``duration_s``, team size and radio (``comms.radio`` or none) run as one vectorised group; the rest of the mission (law, gains,
delays, lags, periods, seeds, estimator) may differ freely across the batch.

Two engines fly a group: numpy, one vectorised operation per step over the group, and numba
(:mod:`sitl.simulator_kernel`, the optional ``fast`` extra), the same operations compiled.  The
radio model (``comms.radio``, :mod:`sitl.radio`) is in the numpy engine only: ``auto`` flies a
group with a radio mission with numpy, and ``numba`` refuses such a batch.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from sitl import simulator_kernel
from sitl.broadcast_model import EPS_S, DelayedBroadcast, MissionRadio
from sitl.cost import RunningCost
from sitl.dynamics import LagCoefficients, step
from sitl.target import TargetTrajectory
from vehicle_agent.kinematics import propagate_arc
from sitl.guidance import loiter_turn_rate, orbit_turn_rate
from sitl.kinematic_autopilot import VehicleConfig
from vehicle_agent.fence import fence_turn_rate
from vehicle_agent.target_loss import Step, ladder_steps
from vehicle_agent.laws import ZERO_DISTANCE, check_klein_team, turn_rate_command
from vehicle_agent.mission import Mission, VehicleCalibration
from vehicle_agent.state_codec import swarm_frame_bytes

ProgressCallback = Callable[[int], None]


@dataclass
class MissionResult:
    """One mission's outcome.  Trajectories are sampled every ``record_period_s`` (T samples,
    N vehicles); they are ``None`` when the batch ran with ``record=False``."""

    mission: Mission
    J: float
    J_centroid: float
    J_vehicles: float
    messages: dict[str, int]
    time_s: NDArray[np.float64] | None = None  # (T,)
    position_m: NDArray[np.complex128] | None = None  # (T, N) complex, mission frame
    heading_rad: NDArray[np.float64] | None = None  # (T, N)
    turn_rate_rad_s: NDArray[np.float64] | None = None  # (T, N)
    command_rad_s: NDArray[np.float64] | None = None  # (T, N)
    target_position_m: NDArray[np.complex128] | None = None  # (T,)
    target_velocity_m_s: NDArray[np.complex128] | None = None  # (T,)
    centroid_m: NDArray[np.complex128] | None = None  # (T,) true centroid
    running_J: NDArray[np.float64] | None = None  # (T,) J over [0, t]
    extra: dict = field(default_factory=dict)

    @property
    def centroid_distance_m(self) -> NDArray[np.float64]:
        """(T,) distance from the true centroid to the target."""
        return np.abs(self.centroid_m - self.target_position_m)

    @property
    def vehicle_distance_m(self) -> NDArray[np.float64]:
        """(T, N) distance from each vehicle to the target."""
        return np.abs(self.position_m - self.target_position_m[:, None])

    def summary(self) -> dict:
        """JSON-ready headline numbers."""
        return {
            "name": self.mission.name,
            "source": self.mission.source,
            "law": self.mission.control.law,
            "estimator": self.mission.control.estimator,
            "vehicles": self.mission.vehicle_count,
            "J": self.J,
            "J_centroid": self.J_centroid,
            "J_vehicles": self.J_vehicles,
            "messages": dict(self.messages),
            **self.extra,
        }


def work_units(missions: Sequence[Mission]) -> int:
    """Total integration steps of a batch: the unit of the progress callback."""
    return sum(_step_count(m) for m in missions)


def _step_count(mission: Mission) -> int:
    return max(1, int(round(mission.duration_s / mission.dt_s)))


#: Our SITL's turn-rate limit, which its AUTO modes obey.
SITL_TURN_MAX_RAD_S = VehicleConfig.max_turn_rate_rad_s


def batch_key(mission: Mission) -> tuple[float, int, int, bool]:
    """``(dt_s, steps, team size, needs numpy)``: missions with equal keys fly as one vectorised
    group (those with ``comms.radio`` or ``safety.fence`` apart, so that the compiled engine flies
    the others)."""
    return (mission.dt_s, _step_count(mission), mission.vehicle_count, _needs_numpy(mission))


def _needs_numpy(mission: Mission) -> bool:
    """The compiled engine has neither the radio model, nor the soft fence (``vehicle_agent.fence``),
    nor sensor outages and the target-loss ladder (``vehicle_agent.target_loss``).  (The ladder
    steps in only when the sensor is quiet longer than its first step, which ``_check_safety``
    makes longer than the sensor period: without outages it never does.)"""
    return mission.comms.radio is not None or mission.safety.fence is not None or bool(mission.target.sensor_outages)


ENGINES = ("auto", "numpy", "numba")


def resolve_engine(engine: str) -> str:
    """``"auto"`` -> ``"numba"`` where it can run (:func:`sitl.simulator_kernel.engine_problem`:
    installed, and reproducing numpy bit for bit on this CPU), else ``"numpy"``; ``"numba"``
    where it cannot raises ``RuntimeError`` saying why in one line."""
    if engine not in ENGINES:
        raise ValueError(f"unknown simulator engine {engine!r}; expected one of {', '.join(ENGINES)}")
    if engine == "auto":
        return "numpy" if simulator_kernel.engine_problem() else "numba"
    if engine == "numba" and (problem := simulator_kernel.engine_problem()):
        raise RuntimeError(problem)
    return engine


def engine_refusal(engine: str, missions: Sequence[Mission]) -> str | None:
    """Why ``engine`` cannot fly ``missions`` (one line), or None: the numba engine has no radio
    model (``comms.radio``); ``auto`` flies those groups with numpy instead."""
    if engine == "numba" and any(m.comms.radio is not None for m in missions):
        return "the radio model (comms.radio) runs on the numpy engine only: use --engine auto or numpy"
    if engine == "numba" and any(m.safety.fence is not None for m in missions):
        return "the soft fence (safety.fence) runs on the numpy engine only: use --engine auto or numpy"
    if engine == "numba" and any(m.target.sensor_outages for m in missions):
        return "sensor outages (target.sensor_outages) run on the numpy engine only: use --engine auto or numpy"
    return None


def simulate(
    missions: Sequence[Mission],
    *,
    record: bool = True,
    record_period_s: float = 0.1,
    progress: ProgressCallback | None = None,
    engine: str = "auto",
    threads: int | None = None,
) -> list[MissionResult]:
    """Fly a batch of missions; results come back in the order given.

    ``engine``: ``"numpy"`` (one vectorised numpy operation per step over each group),
    ``"numba"`` (:mod:`sitl.simulator_kernel`: the same floating-point operations compiled,
    so the same results, bit for bit where :func:`resolve_engine` lets it run) or ``"auto"``
    (numba where it can run, else numpy).
    ``threads``: how many threads the numba engine flies missions on (default: numba's, one
    per core); the numpy engine uses one.
    """
    if resolve_engine(engine) == "numba":
        if problem := engine_refusal(engine, missions):
            raise RuntimeError(problem)
        return simulator_kernel.with_threads(threads, _simulate, missions, record, record_period_s, progress,
                                             _fly_group_compiled)
    return _simulate(missions, record, record_period_s, progress, _fly_group_numpy)


def _simulate(missions: Sequence[Mission], record: bool, record_period_s: float,
              progress: ProgressCallback | None, fly_group: Callable) -> list[MissionResult]:
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, m in enumerate(missions):
        groups[batch_key(m)].append(i)
    results: list[MissionResult | None] = [None] * len(missions)
    for indices in groups.values():
        group = _Group([missions[i] for i in indices])
        # (the compiled engine has no radio model and no fence: such a group flies with numpy)
        (_fly_group_numpy if _needs_numpy(group.missions[0]) else fly_group)(group, record, record_period_s, progress)
        for i, result in zip(indices, group.results(record)):
            results[i] = result
    return results  # type: ignore[return-value]


def _per_mission(missions: Sequence[Mission], get: Callable[[Mission], float]) -> NDArray:
    return np.array([get(m) for m in missions], dtype=float)


class _Group:
    """One vectorised group of missions (equal ``batch_key``) and its state, shared by the
    engines: M missions of N vehicles, arrays (M,) per mission and (M, N) per vehicle."""

    def __init__(self, missions: Sequence[Mission]) -> None:
        self.missions = missions
        self.dt_s = dt = missions[0].dt_s
        self.steps = _step_count(missions[0])
        self.mission_count = m_count = len(missions)
        self.vehicle_count = n = missions[0].vehicle_count

        self.speed_m_s = _per_mission(missions, lambda m: m.vehicles.speed_m_s)[:, None]  # (M, 1)
        self.gains = {
            name: _per_mission(missions, lambda m, name=name: getattr(m.control, name))[:, None]
            for name in ("K", "alpha", "omega0", "Ks")
        }  # each (M, 1)
        self.use_klein = np.array([m.control.law == "klein" for m in missions])[:, None]  # (M, 1)
        self.predict = np.array([m.control.estimator == "predict" for m in missions])  # (M,)
        self.control_period_s = _per_mission(
            missions, lambda m: 1.0 / m.control.rate_hz if m.control.rate_hz > 0 else 0.0
        )
        self.sensor_period_s = _per_mission(missions, lambda m: m.target.sensor_period_s)
        self.calibrated = any(m.vehicles.calibration for m in missions)
        calibration = [[m.vehicles.calibration_of(k) for k in range(1, n + 1)] for m in missions] \
            if self.calibrated else None
        uncalibrated = VehicleCalibration(sysid=1)

        def per_vehicle(name: str) -> NDArray:  # (M, N)
            if calibration is None:
                return np.full((m_count, n), float(getattr(uncalibrated, name)))
            return np.array([[getattr(c, name) for c in row] for row in calibration], dtype=float)

        self.lag = LagCoefficients(per_vehicle("steering_tau_s") if self.calibrated else
                                   _per_mission(missions, lambda m: m.vehicles.steering_tau_s)[:, None], dt)
        #: What each vehicle flies for its command u (``vehicles.calibration``): gain u(t - d) + bias
        #: at its own speed, (M, N) each; d in whole steps, and the command history it reads, (M, N, L).
        self.turn_rate_gain = per_vehicle("turn_rate_gain")
        self.turn_rate_bias_rad_s = per_vehicle("turn_rate_bias_rad_s")
        self.dead_steps = np.rint(per_vehicle("dead_time_s") / dt).astype(np.int64)
        self.command_history = np.zeros((m_count, n, int(self.dead_steps.max(initial=0)) + 1))
        self.flown_speed_m_s = per_vehicle("speed_m_s") if self.calibrated else self.speed_m_s
        self.speed_ramp = _speed_ramp(per_vehicle("speed_ramp_tau_s"), dt, self.steps)

        initial = [m.initial_states() for m in missions]
        self.position_m = np.array([p for p, _ in initial])  # (M, N) complex
        self.heading_rad = np.array([h for _, h in initial])
        self.turn_rate_rad_s = np.zeros((m_count, n))
        self.command_rad_s = np.zeros((m_count, n))

        self.network = DelayedBroadcast(
            period_s=_per_mission(missions, lambda m: m.comms.period_s),
            delay_s=_per_mission(missions, lambda m: m.comms.delay_s),
            jitter_s=_per_mission(missions, lambda m: m.comms.jitter_s),
            loss=_per_mission(missions, lambda m: m.comms.loss),
            seeds=[m.seed for m in missions],
            position_m=self.position_m,
            heading_rad=self.heading_rad,
            radios=[None if m.comms.radio is None else MissionRadio.create(
                m.comms.radio, swarm_frame_bytes(m.comms.state_message, m.comms.signing_key_file is not None), m.seed)
                for m in missions],
        )

        # The target: closed form, evaluated once per distinct target over the whole mission.
        distinct: dict = {}
        self.target_index = np.array([distinct.setdefault(m.target, len(distinct)) for m in missions])
        times = np.arange(self.steps + 1) * dt
        target_states = [TargetTrajectory(t).state(times) for t in distinct]
        self.target_position_all = np.stack([s.position_m for s in target_states])  # (U, steps + 1)
        self.target_velocity_all = np.stack([s.velocity_m_s for s in target_states])

        self.cost = RunningCost(_per_mission(missions, lambda m: m.cost.rho_t0_m), n)
        #: The soft fence (``vehicle_agent.fence``), (M, 1) each; None when no mission has one (an
        #: unfenced mission of a fenced group has radius inf: its commands unchanged).
        fenced = [m.safety.fence for m in missions]
        self.fence_radius_m = self.fence_margin_m = None
        if any(f is not None for f in fenced):
            self.fence_radius_m = np.array([math.inf if f is None else f.radius_m for f in fenced])[:, None]
            self.fence_margin_m = np.array([1.0 if f is None else f.margin_m for f in fenced])[:, None]
        #: Sensor outages, (M, W) windows [start, end) padded with empty ones (inf, inf).
        windows = max([len(m.target.sensor_outages) for m in missions] + [1])
        self.outage_start_s = np.full((m_count, windows), np.inf)
        self.outage_end_s = np.full((m_count, windows), np.inf)
        for i, m in enumerate(missions):
            for w, outage in enumerate(m.target.sensor_outages):
                self.outage_start_s[i, w], self.outage_end_s[i, w] = outage.start_s, outage.end_s
        #: The target-loss ladder's thresholds (M,) (inf: no such step) and each mission's step.
        ladders = [m.safety.target_lost for m in missions]
        for name in ("orbit_after_s", "hold_after_s", "rtl_after_s"):
            setattr(self, name, np.array([math.inf if lad is None or getattr(lad, name) is None
                                          else getattr(lad, name) for lad in ladders]))
        self.resume_after_hold = np.array([lad is not None and lad.resume_after_hold for lad in ladders])
        self.ladder_step = np.zeros(m_count, dtype=np.int64)
        #: Each mission's ladder steps as ``[(mission s, step name)]``, in order.
        self.ladder_events: list[list[tuple[float, str]]] = [[] for _ in missions]
        #: Per vehicle, how often the fence took over from the law (M, N), and the farthest from home (m).
        self.fence_turns = np.zeros((m_count, n), dtype=np.int64)
        self.farthest_m = np.zeros((m_count, n))
        #: Recorded trajectories, (R, M[, N]) each once flown with ``record``.
        self.recorded: dict[str, NDArray] = {}

    def results(self, record: bool) -> list[MissionResult]:
        """Each mission's :class:`MissionResult`, once flown."""
        terms = self.cost.terms()
        network = self.network
        results = []
        for i, mission in enumerate(self.missions):
            per_mission = {}
            if record:
                per_mission = {
                    key: (value if key == "time_s" else np.ascontiguousarray(value[:, i]))
                    for key, value in self.recorded.items()
                }
            results.append(
                MissionResult(
                    mission=mission,
                    J=float(terms.J[i]),
                    J_centroid=float(terms.J_centroid[i]),
                    J_vehicles=float(terms.J_vehicles[i]),
                    messages={
                        "sent": int(network.sent[i]),
                        "delivered": int(network.delivered[i]),
                        "lost": int(network.lost[i]),
                        "stale": int(network.stale[i]),
                    },
                    **per_mission,
                    extra={**({} if (radio := network.radios[i]) is None else {
                        "radio": radio.summary(mission.duration_s, mission.vehicle_count)}),
                        **({} if mission.safety.fence is None else {"fence": {
                            "turns": self.fence_turns[i].tolist(), "farthest_m": self.farthest_m[i].tolist()}}),
                        **({} if not self.ladder_events[i] else {"target_lost": [
                            {"mission_s": round(t, 6), "step": step} for t, step in self.ladder_events[i]]})},
                )
            )
        return results


def _speed_ramp(ramp_tau_s: NDArray, dt_s: float, steps: int) -> NDArray:
    """The speed ramp from rest, ``1 - exp(-t / tau)`` averaged over each step ``[k dt, (k+1) dt]``:
    (R, M, N) for the first R steps, until every vehicle's factor is 1 (after it, every speed is
    its own); (0, M, N) when no vehicle ramps.  Both engines read this table, so they agree."""
    if not (ramp_tau_s > 0).any():
        return np.zeros((0, *ramp_tau_s.shape))
    tau = np.where(ramp_tau_s > 0, ramp_tau_s, 1.0)
    rows = min(steps, int(math.ceil(40.0 * float(ramp_tau_s.max()) / dt_s)) + 1)
    start = (np.arange(rows) * dt_s)[:, None, None]
    factor = 1.0 - tau / dt_s * np.exp(-start / tau) * -np.expm1(-dt_s / tau)
    return np.where(ramp_tau_s > 0, factor, 1.0)


def _flown_command(group: _Group, k: int, command: NDArray) -> NDArray:
    """What the vehicles fly at step ``k`` for their agents' ``command`` (M, N) under
    ``vehicles.calibration``: gain times the command of ``dead_steps`` steps ago (0 before t = 0)
    plus bias."""
    history = group.command_history
    length = history.shape[2]
    history[:, :, k % length] = command
    delayed = np.take_along_axis(history, ((k - group.dead_steps) % length)[:, :, None], axis=2)[:, :, 0]
    delayed = np.where(k >= group.dead_steps, delayed, 0.0)
    return group.turn_rate_gain * delayed + group.turn_rate_bias_rad_s


def _fly_group_numpy(
    group: _Group, record: bool, record_period_s: float, progress: ProgressCallback | None
) -> None:
    """The numpy engine: each step is a few dozen numpy operations over the whole group."""
    dt, steps, m_count, n = group.dt_s, group.steps, group.mission_count, group.vehicle_count
    speed, gains, predict, lag = group.speed_m_s, group.gains, group.predict, group.lag
    control_period, sensor_period = group.control_period_s, group.sensor_period_s
    law = np.broadcast_to(group.use_klein, (m_count, n))
    own_index = np.broadcast_to(np.arange(n), (m_count, n))
    position, heading = group.position_m, group.heading_rad
    turn_rate, command = group.turn_rate_rad_s, group.command_rad_s
    network, cost = group.network, group.cost
    target_index = group.target_index
    target_position_all, target_velocity_all = group.target_position_all, group.target_velocity_all

    fenced = np.zeros((m_count, n), dtype=bool)  # the fence had the vehicle at its last tick
    outages = any(m.target.sensor_outages for m in group.missions)
    sensed_position = np.zeros(m_count, dtype=complex)
    sensed_velocity = np.zeros(m_count, dtype=complex)
    sensed_stamp = np.zeros(m_count)
    sensor_samples = np.zeros(m_count, dtype=np.int64)
    control_ticks = np.zeros(m_count, dtype=np.int64)
    next_sensor_s = next_tick_s = 0.0  # the earliest due time over the batch (s)

    record_every = max(1, int(round(record_period_s / dt)))
    recorded: dict[str, list] = defaultdict(list)
    progress_every = max(1, steps // 100)
    reported = 0

    for k in range(steps + 1):
        t = k * dt
        true_target_position = target_position_all[target_index, k]

        network.broadcast(t, position, heading, turn_rate)
        network.deliver(t)

        if t + EPS_S >= next_sensor_s:  # some mission's sensor is due (a scalar test per step)
            due = t + EPS_S >= sensor_samples * sensor_period
            sensing = due
            if outages:  # (target.sensor_outages: the sample of a quiet instant is due but not sent)
                sample_s = np.where(sensor_period > 0, sensor_samples * sensor_period, t)[:, None]
                sensing = due & ~((group.outage_start_s <= sample_s) & (sample_s < group.outage_end_s)).any(axis=1)
            sensed_position = np.where(sensing, true_target_position, sensed_position)
            sensed_velocity = np.where(sensing, target_velocity_all[target_index, k], sensed_velocity)
            sensed_stamp = np.where(sensing, t, sensed_stamp)
            sensor_samples += due
            next_sensor_s = float(np.min(sensor_samples * sensor_period))

        if t + EPS_S >= next_tick_s:  # some mission's control loop is due
            ticking = t + EPS_S >= control_ticks * control_period
            network.know_continuously(t, position, heading, turn_rate)
            network.know_own_states(t, position, heading, turn_rate)
            tables = network.tables
            believed_position = tables.position_m
            believed_heading = tables.heading_rad
            believed_direction = tables.direction
            target_position = sensed_position
            if predict.any():
                age = t - tables.stamp_s
                p_pos, p_head = propagate_arc(
                    believed_position, believed_heading, tables.turn_rate_rad_s, speed[:, :, None], age
                )
                believed_position = np.where(predict[:, None, None], p_pos, believed_position)
                believed_heading = np.where(predict[:, None, None], p_head, believed_heading)
                believed_direction = np.where(predict[:, None, None], np.exp(1j * p_head), believed_direction)
                target_position = np.where(
                    predict, sensed_position + sensed_velocity * (t - sensed_stamp), sensed_position
                )
            law_target_velocity = sensed_velocity
            if outages:  # the target-loss ladder, at each mission's ticks (as each agent's)
                previous = group.ladder_step.copy()
                new_step = ladder_steps(t - sensed_stamp, group.orbit_after_s, group.hold_after_s, group.rtl_after_s,
                                        group.resume_after_hold, previous)
                group.ladder_step = np.where(ticking, new_step, previous)
                for i in np.flatnonzero(group.ladder_step != previous):
                    group.ladder_events[i].append((t, Step(group.ladder_step[i]).name.lower()))
                orbiting = group.ladder_step == Step.ORBIT  # the target held still at its estimate then
                lead_s = np.where(orbiting, group.orbit_after_s, 0.0)  # (inf where a mission has no orbit step)
                orbit_point = np.where(predict, sensed_position + sensed_velocity * lead_s, sensed_position)
                target_position = np.where(orbiting, orbit_point, target_position)
                law_target_velocity = np.where(orbiting, 0j, sensed_velocity)
            new_command = turn_rate_command(
                law,
                own_index,
                position,
                heading,
                believed_position,
                believed_heading,
                target_position[:, None],
                law_target_velocity[:, None],
                speed,
                gains["K"],
                gains["alpha"],
                gains["omega0"],
                gains["Ks"],
                believed_direction=believed_direction,
            )
            if group.fence_radius_m is not None:
                new_command, fencing = fence_turn_rate(new_command, position, heading, group.fence_radius_m,
                                                       group.fence_margin_m, speed, fenced)
                group.fence_turns += ticking[:, None] & fencing & ~fenced
                fenced = np.where(ticking[:, None], fencing, fenced)
            command = np.where(ticking[:, None], new_command, command)
            control_ticks += ticking
            next_tick_s = float(np.min(control_ticks * control_period))

        if group.fence_radius_m is not None:
            np.maximum(group.farthest_m, np.abs(position), out=group.farthest_m)
        centroid = position.mean(axis=1)
        centroid_distance = np.abs(centroid - true_target_position)
        vehicle_distance = np.abs(position - true_target_position[:, None])
        cost.add(centroid_distance, vehicle_distance)

        if record and (k % record_every == 0 or k == steps):
            terms = cost.terms()
            recorded["time_s"].append(t)
            recorded["position_m"].append(position)
            recorded["heading_rad"].append(heading)
            recorded["turn_rate_rad_s"].append(turn_rate)
            recorded["command_rad_s"].append(command)
            recorded["target_position_m"].append(true_target_position)
            recorded["target_velocity_m_s"].append(target_velocity_all[target_index, k])
            recorded["centroid_m"].append(centroid)
            recorded["running_J"].append(terms.J)

        if k < steps:
            flown = _flown_command(group, k, command) if group.calibrated else command
            flown_speed = group.flown_speed_m_s
            if k < len(group.speed_ramp):
                flown_speed = flown_speed * group.speed_ramp[k]
            if outages and (group.ladder_step >= Step.HOLD).any():  # the autopilot's AUTO_LOITER / AUTO_RTL
                ladder = group.ladder_step[:, None]
                automatic = np.where(ladder == Step.RTL, orbit_turn_rate(position, heading, 0j, speed),
                                     loiter_turn_rate(speed))
                flown = np.where(ladder >= Step.HOLD, np.clip(automatic, -SITL_TURN_MAX_RAD_S, SITL_TURN_MAX_RAD_S),
                                 flown)
            position, heading, turn_rate = step(position, heading, turn_rate, flown, flown_speed, lag)
        if progress is not None and (k % progress_every == 0 or k == steps) and k > reported:
            progress(m_count * (k - reported))
            reported = k

    if record:
        group.recorded = {key: np.asarray(value) for key, value in recorded.items()}


def _fly_group_compiled(
    group: _Group, record: bool, record_period_s: float, progress: ProgressCallback | None
) -> None:
    """The numba engine (:func:`sitl.simulator_kernel.advance`), in chunks of about 1 % of the
    steps: between chunks it reports progress and draws the next chunk's random numbers."""
    dt, steps, m_count, n = group.dt_s, group.steps, group.mission_count, group.vehicle_count
    if group.use_klein.any():
        check_klein_team(n)  # the kernel indexes a team of 3 unchecked
    network, cost, lag, tables = group.network, group.cost, group.lag, group.network.tables
    record_every = max(1, int(round(record_period_s / dt)))
    rows = (steps // record_every + 1 + (1 if steps % record_every else 0)) if record else 0
    recorded = {
        "time_s": np.zeros(rows),
        "position_m": np.zeros((rows, m_count, n), dtype=complex),
        "heading_rad": np.zeros((rows, m_count, n)),
        "turn_rate_rad_s": np.zeros((rows, m_count, n)),
        "command_rad_s": np.zeros((rows, m_count, n)),
        "target_position_m": np.zeros((rows, m_count), dtype=complex),
        "target_velocity_m_s": np.zeros((rows, m_count), dtype=complex),
        "centroid_m": np.zeros((rows, m_count), dtype=complex),
        "running_J": np.zeros((rows, m_count)),
    }

    def per_mission(values: NDArray) -> NDArray:
        return np.ascontiguousarray(np.broadcast_to(values, (m_count, 1))[:, 0], dtype=values.dtype)

    def per_vehicle(values: NDArray, dtype=float) -> NDArray:
        return np.ascontiguousarray(np.broadcast_to(values, (m_count, n)), dtype=dtype)

    vehicles = (group.position_m, group.heading_rad, group.turn_rate_rad_s, group.command_rad_s)
    params = (
        per_mission(group.speed_m_s), *(per_mission(group.gains[name]) for name in ("K", "alpha", "omega0", "Ks")),
        per_mission(group.use_klein), group.predict,
        per_vehicle(lag.decay), per_vehicle(lag.heading_gain_s), per_vehicle(lag.curvature_s2), cost.rho_t0_m,
    )
    flight = (group.calibrated, per_vehicle(group.flown_speed_m_s), group.turn_rate_gain, group.turn_rate_bias_rad_s,
              group.dead_steps, group.command_history, group.speed_ramp)
    radio_params = (network.period_s, network.delay_s, network.jitter_s, network.loss, network.continuous,
                    network.has_draws)
    draw_cursor = np.zeros(m_count, dtype=np.int64)
    next_arrival_s = np.full(m_count, np.inf)
    target = (group.target_index, group.target_position_all, group.target_velocity_all)
    loop = (
        np.zeros(m_count, dtype=complex), np.zeros(m_count, dtype=complex), np.zeros(m_count),  # the sensed target
        np.zeros(m_count, dtype=np.int64), group.sensor_period_s, np.zeros(m_count, dtype=np.int64),
        group.control_period_s,
    )
    scratch = (  # per believer: the centroid's offset, its distance, mean unit velocity, spacing term, own unit velocity
        np.zeros((m_count, n), dtype=complex), np.zeros((m_count, n)), np.zeros((m_count, n), dtype=complex),
        np.zeros((m_count, n)), np.zeros((m_count, n), dtype=complex),
        # with ``predict``, each believer's table propagated to the tick
        np.zeros((m_count, n, n), dtype=complex), np.zeros((m_count, n, n)), np.zeros((m_count, n, n), dtype=complex),
    )
    sums = (cost.centroid_sum, cost.vehicle_sum)
    rec = tuple(recorded.values())

    overran = np.zeros(m_count, dtype=bool)
    # numpy's own expm1 loop for the weight (11), with one call's buffers per mission:
    # in (-alpha distance) and out (expm1 of it), N each; see sitl.simulator_kernel.
    loop_function, loop_data = simulator_kernel.numpy_expm1_loop()
    minus_alpha_distance, weight = np.zeros((m_count, n)), np.zeros((m_count, n))
    loop_args = np.stack([minus_alpha_distance.ctypes.data + 8 * n * np.arange(m_count),
                          weight.ctypes.data + 8 * n * np.arange(m_count)], axis=1).astype(np.intp)
    loop_dimensions = np.full(m_count, n, dtype=np.intp)
    loop_steps = np.array([8, 8], dtype=np.intp)
    expm1 = (loop_function, loop_data, loop_args.ctypes.data, loop_dimensions.ctypes.data, loop_steps.ctypes.data,
             minus_alpha_distance, weight)

    chunk = max(1, (steps + 1) // 100)
    for k_start in range(0, steps + 1, chunk):
        k_limit = min(steps + 1, k_start + chunk)
        draws = network.draws_for(
            simulator_kernel.broadcasts_due(network.broadcasts, network.period_s, network.continuous, k_start,
                                            k_limit, dt, EPS_S)
        )
        draw_cursor[:] = 0
        radio = (network.broadcasts, network.arrival_s, network.sent_position, network.sent_heading,
                 network.sent_direction, network.sent_turn_rate, network.sent_stamp_s, next_arrival_s,
                 network.sent, network.delivered, network.lost, network.stale, draws, draw_cursor)
        simulator_kernel.advance(k_start, k_limit, overran, steps, dt, EPS_S, ZERO_DISTANCE, expm1, vehicles, params,
                                 radio_params, radio, tables.as_tuple(), target, loop, scratch, sums, record,
                                 record_every, rec, flight)
        if overran.any():
            raise RuntimeError("broadcast model overran its in-flight slots")  # a bug, not input
        if progress is not None:
            progress(m_count * (k_limit - k_start - (1 if k_start == 0 else 0)))
    cost.samples = steps + 1
    if record:
        group.recorded = recorded

