"""The in-process simulator's step loop compiled with numba: the same missions, several times faster.

:func:`sitl.simulator.simulate` flies a batch either with numpy, one vectorised operation per
step over the whole batch (``engine="numpy"``, always available), or with this module's kernel
(``engine="numba"``, needs the optional ``numba`` package: ``pip install 'swarmtrack[fast]'``).
The numpy path pays about 65 µs of interpreter overhead per step whatever the batch; the kernel
loops over missions, vehicles and steps in compiled code and returns to Python once per 1 % of
the mission (for progress and the next random draws).

**Same numbers, not just close ones.**  Some of the study's missions are chaotic: in the Fig. 8
grid, Klein's law with a delay turns a difference in the last bit of one step into J values 30 %
apart after 300 s.  So the kernel does not approximate the numpy path, it repeats its floating-
point operations one by one, as numpy performs them on this machine:

* a complex product is ``(fma(a.re, b.re, -(a.im b.im)), fma(a.re, b.im, a.im b.re))`` and
  ``|z|`` is ``larger sqrt(fma(r, r, 1))`` with ``r = smaller / larger`` (numpy's SIMD loops on
  CPUs with FMA; :func:`_multiply`, :func:`_absolute`);
* a complex divided by a real is multiplied by its reciprocal, a mean is a sum times ``1/N``;
* sums over a team of 3 are left to right (numpy's reduction order for N > 3 is not
  reproduced: larger teams agree to rounding only);
* ``expm1`` in the weight (11) is numpy's own float64 loop (its SIMD one where the CPU has
  it), called by address from the compiled code: :func:`numpy_expm1_loop` finds it in the
  ufunc's table of loops (numpy's public ``PyUFuncObject``) and checks it against
  ``np.expm1`` before the engine is used; ``sin``, ``cos`` and ``exp(i x)`` are the C library's
  in both.

``tests/sitl/test_simulator_kernel.py`` checks the primitives bit for bit against numpy and
every mission of the Fig. 8 grid, plus missions with jitter, loss, the ``predict`` estimator and
continuous knowledge, to 1e-9 relative in J.

Random draws are made in Python from each mission's own ``default_rng([seed, 1])``, in the
numpy path's order (for every broadcast of a mission with jitter or loss: an (N, N) block of
jitter draws, then one of loss draws), chunk by chunk, so a mission's outcome still does not
depend on its batch and a long batch never holds all its draws at once.

Shapes: M missions, N vehicles, S in-flight broadcast slots; positions complex metres in the
mission frame, headings rad, turn rates rad/s, times s.
"""

from __future__ import annotations

import ctypes
import functools
import math

import numpy as np

try:
    import numba
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic
except ImportError:  # the optional extra is not installed: simulate() falls back to numpy
    numba = None

#: Whether the compiled engine can run here.
AVAILABLE = numba is not None


def _jit(function):
    """``numba.njit`` with an on-disk cache (compiling the kernel takes seconds; loading it, ms)."""
    return numba.njit(cache=True, nogil=True)(function) if AVAILABLE else function


if AVAILABLE:

    @intrinsic
    def _fma(typingctx, a, b, c):
        """``a b + c`` rounded once (LLVM's ``llvm.fma.f64``), as numpy's SIMD complex loops do."""
        signature = types.float64(types.float64, types.float64, types.float64)

        def codegen(context, builder, sig, args):
            return builder.fma(*args)

        return signature, codegen

else:

    def _fma(a, b, c):
        raise RuntimeError("numba is not installed")


if AVAILABLE:

    @intrinsic
    def _call_ufunc_loop(typingctx, function_address, args_address, dimensions_address, steps_address,
                         data_address):
        """Call a numpy ufunc inner loop, ``void loop(char **args, npy_intp const *dimensions,
        npy_intp const *steps, void *data)``, given every pointer as an integer address."""
        signature = types.void(types.intp, types.intp, types.intp, types.intp, types.intp)

        def codegen(context, builder, sig, args):
            byte_pointer = ir.IntType(8).as_pointer()
            intp_pointer = ir.IntType(64).as_pointer()
            function_type = ir.FunctionType(ir.VoidType(), [byte_pointer.as_pointer(), intp_pointer, intp_pointer,
                                                            byte_pointer])
            function, buffers, dimensions, steps, data = args
            builder.call(builder.inttoptr(function, function_type.as_pointer()),
                         [builder.inttoptr(buffers, byte_pointer.as_pointer()),
                          builder.inttoptr(dimensions, intp_pointer), builder.inttoptr(steps, intp_pointer),
                          builder.inttoptr(data, byte_pointer)])
            return context.get_dummy_value()

        return signature, codegen


class _UfuncHead(ctypes.Structure):
    """The head of numpy's ``PyUFuncObject`` (``numpy/ufuncobject.h``, part of its C API)."""

    _fields_ = [("ob_refcnt", ctypes.c_ssize_t), ("ob_type", ctypes.c_void_p), ("nin", ctypes.c_int),
                ("nout", ctypes.c_int), ("nargs", ctypes.c_int), ("identity", ctypes.c_int),
                ("functions", ctypes.POINTER(ctypes.c_void_p)), ("data", ctypes.POINTER(ctypes.c_void_p)),
                ("ntypes", ctypes.c_int)]


_UFUNC_LOOP = ctypes.CFUNCTYPE(None, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_ssize_t),
                               ctypes.POINTER(ctypes.c_ssize_t), ctypes.c_void_p)


@functools.lru_cache(maxsize=None)
def numpy_expm1_loop() -> tuple[int, int]:
    """``(function, data)`` addresses of the float64 loop ``np.expm1`` runs on this machine.

    Raises ``RuntimeError`` if the loop found does not give ``np.expm1``'s results bit for bit
    on a test vector (a numpy whose ufunc layout differs): the numba engine then refuses to run.
    """
    head = _UfuncHead.from_address(id(np.expm1))
    index = np.expm1.types.index("d->d")
    if head.nin != 1 or head.nout != 1 or head.ntypes != len(np.expm1.types):
        raise RuntimeError("numpy's expm1 ufunc does not have the layout the numba engine expects")
    function, data = head.functions[index], head.data[index] or 0
    probe = -np.linspace(0.0, 30.0, 1001) ** 1.5
    out = np.empty_like(probe)
    buffers = (ctypes.c_void_p * 2)(probe.ctypes.data, out.ctypes.data)
    _UFUNC_LOOP(function)(buffers, (ctypes.c_ssize_t * 1)(probe.size), (ctypes.c_ssize_t * 2)(8, 8), data)
    if not np.array_equal(out, np.expm1(probe)):
        raise RuntimeError("numpy's expm1 loop, called directly, does not give np.expm1's results")
    return function, data


def with_threads(threads, function, *args):
    """``function(*args)`` with numba's thread count set to ``threads`` (None: leave it), restored after."""
    if threads is None:
        return function(*args)
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        return function(*args)
    finally:
        numba.set_num_threads(before)


@_jit
def _multiply(a, b):
    """``a b`` for complex a, b as numpy computes it (FMA)."""
    return complex(_fma(a.real, b.real, -(a.imag * b.imag)), _fma(a.real, b.imag, a.imag * b.real))


@_jit
def _scale(z, factor):
    """``z * factor`` for real ``factor`` (numpy: both parts times it)."""
    return complex(z.real * factor, z.imag * factor)


@_jit
def _absolute(z):
    """``|z|`` as numpy's SIMD loop computes it."""
    x = abs(z.real)
    y = abs(z.imag)
    if x == np.inf or y == np.inf:
        return np.inf
    if x != x or y != y:
        return np.nan
    larger = max(x, y)
    if larger == 0.0:
        return 0.0
    ratio = min(x, y) / larger
    return larger * math.sqrt(_fma(ratio, ratio, 1.0))


@_jit
def _sin_ratio(x):
    """``sin(x)/x``, 1 at 0 (:func:`vehicle_agent.kinematics.sin_ratio`)."""
    if abs(x) < 1e-4:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


@_jit
def _unit(angle_rad):
    """``exp(1j * angle_rad)``."""
    return complex(math.cos(angle_rad), math.sin(angle_rad))


@_jit
def _probe(a, b):
    """``a b`` and ``|a|`` elementwise, as the kernel computes them (for :func:`engine_problem`)."""
    products = np.empty_like(a)
    magnitudes = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        products[i] = _multiply(a[i], b[i])
        magnitudes[i] = _absolute(a[i])
    return products, magnitudes


@functools.lru_cache(maxsize=None)
def engine_problem() -> str | None:
    """Why the numba engine cannot run here, in one line; None if it can.

    It runs only where it reproduces numpy bit for bit: numba installed, numpy's ``expm1`` loop
    found (:func:`numpy_expm1_loop`), and numpy's complex product and ``|z|`` on this CPU the
    ones the kernel repeats (on a CPU without FMA numpy rounds them differently)."""
    if not AVAILABLE:
        return "the numba engine needs the optional numba package: pip install 'swarmtrack[fast]'"
    try:
        numpy_expm1_loop()
    except RuntimeError as error:
        return f"the numba engine cannot run here: {error}"
    rng = np.random.default_rng(0)
    a = rng.normal(size=512) * 10 + 1j * rng.normal(size=512) * 10
    b = np.exp(1j * rng.uniform(-60.0, 60.0, size=512))
    products, magnitudes = _probe(a, b)
    if not (np.array_equal(products, a * b) and np.array_equal(magnitudes, np.abs(a))):
        return "the numba engine cannot run here: numpy's complex arithmetic on this CPU is not the one it repeats"
    return None


@_jit
def broadcasts_due(broadcasts, period_s, continuous, k_start, k_stop, dt_s, eps_s):
    """How many broadcasts each mission makes in steps ``k_start..k_stop - 1``: (M,) int64.

    The same test as the kernel's (at most one broadcast per mission per step), so Python can
    draw exactly the random numbers those broadcasts use.
    """
    m_count = broadcasts.shape[0]
    counts = np.zeros(m_count, dtype=np.int64)
    for m in range(m_count):
        if continuous[m]:
            continue
        b = broadcasts[m]
        for k in range(k_start, k_stop):
            if k * dt_s + eps_s >= b * period_s[m]:
                b += 1
        counts[m] = b - broadcasts[m]
    return counts


def _advance(k_start, k_limit, overran, steps, dt_s, eps_s, zero_distance, expm1, vehicles, params, radio_params,
             radio, tables, target, loop, scratch, cost, record, record_every, rec, flight):
    """Fly steps ``k_start..k_limit - 1`` of every mission of the batch.

    Within a step the order is :func:`sitl.simulator.simulate`'s: broadcasts at t, deliveries
    due by t, sensor sample, control, cost sample, integration to t + dt.  Missions are
    independent, so they run in parallel (numba's ``prange``).  A broadcast that finds its slot
    still in flight (a bug, not input) sets ``overran[m]`` and stops that mission.

    ``expm1``: numpy's own float64 ``expm1`` loop, as :func:`numpy_expm1_loop` finds it, with
    the addresses of one call's buffers per mission (``sitl.simulator._fly_group_compiled``
    sets them up).  The tuples, unpacked once
    here (inside the loops every unpacking would reference-count each array): ``vehicles``
    (position, heading, turn rate, command), each (M, N); ``params`` per mission (speed, K,
    alpha, omega0, Ks, use_klein, predict, and the lag's decay, heading gain and curvature of
    :class:`sitl.dynamics.LagCoefficients`, rho_t0); ``radio_params`` (period, delay, jitter,
    loss, continuous, has_draws) and ``radio`` (the broadcast model's counters, slots and this
    chunk's draws); ``tables`` the neighbour tables (M, N, N); ``target`` (index per mission,
    its closed-form positions and velocities per step); ``loop`` (the sensed target, sensor and
    control counters and periods); ``scratch`` the control tick's intermediates and, with
    ``predict``, each believer's table propagated to the tick; ``cost`` the sums of (29); ``rec`` the recorded samples
    (R, M[, N]); ``flight`` what each vehicle flies for its command (``vehicles.calibration``,
    ``sitl.simulator._flown_command``): whether any mission is calibrated, speed, gain, bias, dead
    time in steps (M, N) each, the command history (M, N, L) and the speed ramp (R, M, N).  The
    lag's coefficients are per vehicle (M, N).
    """
    loop_function, loop_data, loop_args, loop_dimensions, loop_steps, minus_alpha_distance, weight = expm1
    position, heading, turn_rate, command = vehicles
    speed, K, alpha, omega0, Ks, use_klein, predict, decay, heading_gain_s, curvature_s2, rho_t0_m = params
    period_s, delay_s, jitter_s, loss, continuous, has_draws = radio_params
    (broadcasts, arrival_s, sent_position, sent_heading, sent_direction, sent_turn_rate, sent_stamp_s,
     next_arrival_s, sent, delivered, lost, stale, draws, draw_cursor) = radio
    table_position, table_heading, table_direction, table_turn_rate, table_stamp = tables
    target_index, target_position_all, target_velocity_all = target
    (sensed_position, sensed_velocity, sensed_stamp, sensor_samples, sensor_period_s, control_ticks,
     control_period_s) = loop
    (offset, distance, mean_direction, spacing, own_direction, believed_position, believed_heading,
     believed_direction) = scratch
    centroid_sum, vehicle_sum = cost
    (rec_time, rec_position, rec_heading, rec_turn_rate, rec_command, rec_target_position, rec_target_velocity,
     rec_centroid, rec_J) = rec
    calibrated, flown_speed, turn_rate_gain, turn_rate_bias, dead_steps, command_history, speed_ramp = flight
    history_length = command_history.shape[2]
    ramp_steps = speed_ramp.shape[0]
    m_count, n = position.shape
    slots = arrival_s.shape[1]

    for m in numba.prange(m_count):
        v = speed[m]
        for kk in range(k_start, k_limit):
            if overran[m]:
                break
            t = kk * dt_s
            # -- DelayedBroadcast.broadcast
            if not continuous[m] and t + eps_s >= broadcasts[m] * period_s[m]:
                slot = broadcasts[m] % slots
                for i in range(n):
                    for j in range(n):
                        if arrival_s[m, slot, i, j] < np.inf:
                            overran[m] = True
                if overran[m]:
                    break
                for j in range(n):
                    sent_position[m, slot, j] = position[m, j]
                    sent_heading[m, slot, j] = heading[m, j]
                    sent_direction[m, slot, j] = _unit(heading[m, j])
                    sent_turn_rate[m, slot, j] = turn_rate[m, j]
                    sent_stamp_s[m, slot, j] = t
                b = draw_cursor[m]
                for i in range(n):
                    for j in range(n):
                        arrival = t + delay_s[m]
                        if has_draws[m]:
                            arrival = arrival + jitter_s[m] * draws[m, b, 0, i, j]
                            if i != j and draws[m, b, 1, i, j] < loss[m]:
                                arrival = np.inf
                                lost[m] += 1
                        if i == j:
                            arrival = np.inf
                        arrival_s[m, slot, i, j] = arrival
                        if arrival < next_arrival_s[m]:
                            next_arrival_s[m] = arrival
                if has_draws[m]:
                    draw_cursor[m] += 1
                sent[m] += n * (n - 1)
                broadcasts[m] += 1

            # -- DelayedBroadcast.deliver: newest stamp wins, older copies are stale
            if t + eps_s >= next_arrival_s[m]:
                earliest = np.inf
                for s in range(slots):
                    for i in range(n):
                        for j in range(n):
                            arrival = arrival_s[m, s, i, j]
                            if arrival <= t + eps_s:
                                stamp = sent_stamp_s[m, s, j]
                                if stamp >= table_stamp[m, i, j]:
                                    table_position[m, i, j] = sent_position[m, s, j]
                                    table_heading[m, i, j] = sent_heading[m, s, j]
                                    table_direction[m, i, j] = sent_direction[m, s, j]
                                    table_turn_rate[m, i, j] = sent_turn_rate[m, s, j]
                                    table_stamp[m, i, j] = stamp
                                    delivered[m] += 1
                                else:
                                    stale[m] += 1
                                arrival_s[m, s, i, j] = np.inf
                            elif arrival < earliest:
                                earliest = arrival
                next_arrival_s[m] = earliest

            # -- the target sensor
            if t + eps_s >= sensor_samples[m] * sensor_period_s[m]:
                sensed_position[m] = target_position_all[target_index[m], kk]
                sensed_velocity[m] = target_velocity_all[target_index[m], kk]
                sensed_stamp[m] = t
                sensor_samples[m] += 1

            # -- the control tick, up to the weight (11)
            if t + eps_s >= control_ticks[m] * control_period_s[m]:
                if continuous[m]:  # DelayedBroadcast.know_continuously
                    for i in range(n):
                        for j in range(n):
                            table_position[m, i, j] = position[m, j]
                            table_heading[m, i, j] = heading[m, j]
                            table_direction[m, i, j] = _unit(heading[m, j])
                            table_turn_rate[m, i, j] = turn_rate[m, j]
                            table_stamp[m, i, j] = t
                for i in range(n):  # DelayedBroadcast.know_own_states
                    table_position[m, i, i] = position[m, i]
                    table_heading[m, i, i] = heading[m, i]
                    table_turn_rate[m, i, i] = turn_rate[m, i]
                    table_stamp[m, i, i] = t
                    own_direction[m, i] = _unit(heading[m, i])
                    table_direction[m, i, i] = own_direction[m, i]

                target_now = sensed_position[m]
                if predict[m]:  # vehicle_agent.kinematics.propagate_arc on every entry and the target
                    for i in range(n):
                        for j in range(n):
                            age = t - table_stamp[m, i, j]
                            start = table_heading[m, i, j]
                            end = start + table_turn_rate[m, i, j] * age
                            half_turn = 0.5 * (end - start)
                            chord = _scale(_scale(_unit(start + half_turn), age), _sin_ratio(half_turn))
                            believed_position[m, i, j] = table_position[m, i, j] + _scale(chord, v)
                            believed_heading[m, i, j] = end
                            believed_direction[m, i, j] = _unit(end)
                    target_now = sensed_position[m] + _scale(sensed_velocity[m], t - sensed_stamp[m])
                    acted_position, acted_heading, acted_direction = believed_position, believed_heading, \
                        believed_direction
                else:  # ``hold``: each believer acts on its table as it stands
                    acted_position, acted_heading, acted_direction = table_position, table_heading, table_direction

                # vehicle_agent.laws.turn_rate_command, operation for operation
                reciprocal_speed = 1.0 / v
                target_position = _scale(target_now, reciprocal_speed)
                target_velocity_n = _scale(sensed_velocity[m], reciprocal_speed)
                reciprocal_team = 1.0 / (n * v)
                for i in range(n):
                    position_sum = acted_position[m, i, 0]
                    direction_sum = acted_direction[m, i, 0]
                    for j in range(1, n):  # left to right: numpy's order for N = 3
                        position_sum = position_sum + acted_position[m, i, j]
                        direction_sum = direction_sum + acted_direction[m, i, j]
                    offset[m, i] = target_position - _scale(position_sum, reciprocal_team)
                    distance[m, i] = _absolute(offset[m, i])
                    mean_direction[m, i] = _scale(direction_sum, 1.0 / n)
                    if use_klein[m]:  # (28)
                        if i == 0:
                            spacing[m, i] = math.sin(acted_heading[m, i, 2] - acted_heading[m, i, 1])
                        elif i == 1:
                            spacing[m, i] = math.sin(acted_heading[m, i, 0] - acted_heading[m, i, 2])
                        else:
                            spacing[m, i] = math.sin(acted_heading[m, i, 1] - acted_heading[m, i, 0])
                    else:  # (34)
                        own_offset = _scale(position[m, i], reciprocal_speed) - target_position
                        spacing[m, i] = -omega0[m] - omega0[m] * Ks[m] * _multiply(
                            own_offset, own_direction[m, i].conjugate()
                        ).real

                # (11): w = -expm1(-alpha |r_bar - r_t|) by numpy's own expm1 loop, then (13), (10), (2)
                for i in range(n):
                    minus_alpha_distance[m, i] = -alpha[m] * distance[m, i]
                _call_ufunc_loop(loop_function, loop_args + 16 * m, loop_dimensions + 8 * m, loop_steps,
                                 loop_data)
                for i in range(n):
                    w = -weight[m, i]
                    if distance[m, i] > zero_distance:
                        toward = _scale(offset[m, i], 1.0 / distance[m, i])
                    else:
                        toward = 0j
                    error = mean_direction[m, i] - _scale(target_velocity_n, 1.0 - w) - _scale(toward, w)
                    command[m, i] = -K[m] * _multiply(error, own_direction[m, i].conjugate()).imag + spacing[m, i]
                control_ticks[m] += 1

            # -- the cost sample (29), (30), the recorded sample, and (31) over dt
            target_now = target_position_all[target_index[m], kk]
            centroid = position[m, 0]
            for i in range(1, n):
                centroid = centroid + position[m, i]
            centroid = _scale(centroid, 1.0 / n)
            centroid_distance = _absolute(centroid - target_now)
            centroid_sum[m] += centroid_distance * centroid_distance
            for i in range(n):
                excess = max(_absolute(position[m, i] - target_now) - rho_t0_m[m], 0.0)
                vehicle_sum[m, i] += excess * excess

            if record and (kk % record_every == 0 or kk == steps):
                r = kk // record_every if kk % record_every == 0 else kk // record_every + 1
                vehicles_J = 0.0
                for i in range(n):
                    vehicles_J += math.sqrt(vehicle_sum[m, i] / (kk + 1))
                    rec_position[r, m, i] = position[m, i]
                    rec_heading[r, m, i] = heading[m, i]
                    rec_turn_rate[r, m, i] = turn_rate[m, i]
                    rec_command[r, m, i] = command[m, i]
                rec_time[r] = kk * dt_s
                rec_target_position[r, m] = target_now
                rec_target_velocity[r, m] = target_velocity_all[target_index[m], kk]
                rec_centroid[r, m] = centroid
                rec_J[r, m] = math.sqrt(centroid_sum[m] / (kk + 1)) + vehicles_J

            if kk < steps:  # sitl.dynamics.step, with the command held
                for i in range(n):
                    u = command[m, i]
                    flown_v = v
                    if calibrated:  # sitl.simulator._flown_command and the speed ramp
                        command_history[m, i, kk % history_length] = u
                        delayed = 0.0
                        if kk >= dead_steps[m, i]:
                            delayed = command_history[m, i, (kk - dead_steps[m, i]) % history_length]
                        u = turn_rate_gain[m, i] * delayed + turn_rate_bias[m, i]
                        flown_v = flown_speed[m, i]
                    if kk < ramp_steps:
                        flown_v = flown_v * speed_ramp[kk, m, i]
                    error = turn_rate[m, i] - u
                    heading_end = heading[m, i] + u * dt_s + error * heading_gain_s[m, i]
                    half_turn = 0.5 * (heading_end - heading[m, i])
                    chord = _multiply(_unit(heading[m, i] + half_turn),
                                      complex(dt_s * _sin_ratio(half_turn), error * curvature_s2[m, i]))
                    position[m, i] = position[m, i] + _scale(chord, flown_v)
                    heading[m, i] = heading_end
                    turn_rate[m, i] = u + error * decay[m, i]


advance = numba.njit(cache=True, nogil=True, parallel=True)(_advance) if AVAILABLE else _advance
