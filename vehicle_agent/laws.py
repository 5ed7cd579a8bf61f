"""The seed paper's steering laws as pure functions of numpy arrays.

Notation follows the paper (``../shared/paper.md``): positions are complex numbers
``r = x + i y`` in the mission frame (x east, y north, metres), headings ``theta`` are
counter-clockwise from east (rad), and a turn rate ``u > 0`` turns left (rad/s).  The laws
are written for unit speed: a vehicle flying at ``V`` m/s calls them with positions divided
by ``V`` and the target velocity divided by ``V`` (see :func:`turn_rate_command`).

Every function is vectorised.  The convention for shapes is::

    own_*        (...,)      the believer's own state, one value per believing vehicle
    believed_*   (..., N)    what that believer holds about all N vehicles of the team,
                             itself included (its own entry is its own true state)
    target_*     (...,)      the believer's estimate of the target

where ``...`` is any batch shape, e.g. ``()`` inside one agent, ``(N,)`` for a whole team,
``(M, N)`` for a batch of M missions.  Nothing here reads a clock or does I/O, and no
function ever sees the global truth of the other vehicles: only the believer's table.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Below this centroid-target distance (normalised units) the direction to the target is
#: taken as zero, which is the limit (12).  The weight (11) is ~alpha * 1e-9 there anyway.
ZERO_DISTANCE = 1e-9

LAWS = ("klein", "beacon")


def inner(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """The paper's inner product of two complex numbers, ``<a, b> = Re(a conj(b))``."""
    return np.real(np.asarray(a) * np.conj(np.asarray(b)))


def centroid_velocity(believed_heading_rad: ArrayLike) -> NDArray[np.complex128]:
    """Eq. (3): velocity of the group centroid at unit speed, ``(1/N) sum_j exp(i theta_j)``.

    ``believed_heading_rad``: (..., N) -> (...,) complex.
    """
    return np.mean(np.exp(1j * np.asarray(believed_heading_rad, dtype=float)), axis=-1)


def velocity_matching(
    own_heading_rad: ArrayLike,
    believed_heading_rad: ArrayLike,
    target_velocity: ArrayLike,
    K: ArrayLike,
) -> NDArray[np.float64]:
    """Eq. (4): ``u_match = -K <rdot_bar - rdot_t, i exp(i theta_k)>`` (rad/s).

    ``own_heading_rad`` (...,); ``believed_heading_rad`` (..., N); ``target_velocity`` (...,)
    complex, normalised by the vehicle speed; ``K`` broadcastable to (...,).
    """
    own = np.asarray(own_heading_rad, dtype=float)
    error = centroid_velocity(believed_heading_rad) - np.asarray(target_velocity)
    return -np.asarray(K) * inner(error, 1j * np.exp(1j * own))


def velocity_matching_sinusoidal(
    own_heading_rad: ArrayLike,
    believed_heading_rad: ArrayLike,
    target_speed: ArrayLike,
    target_heading_rad: ArrayLike,
    K: ArrayLike,
) -> NDArray[np.float64]:
    """Eq. (5), the Kuramoto form of (4):
    ``K (-(1/N) sum_j sin(theta_j - theta_k) + v_t sin(theta_t - theta_k))``.

    Same shapes as :func:`velocity_matching`; ``target_speed`` normalised by vehicle speed.
    """
    own = np.asarray(own_heading_rad, dtype=float)
    headings = np.asarray(believed_heading_rad, dtype=float)
    kuramoto = -np.mean(np.sin(headings - own[..., None]), axis=-1)
    return np.asarray(K) * (
        kuramoto + np.asarray(target_speed) * np.sin(np.asarray(target_heading_rad) - own)
    )


def velocity_lyapunov(believed_heading_rad: ArrayLike, target_velocity: ArrayLike) -> NDArray:
    """Eq. (7): ``V = (N/2) |rdot_bar - rdot_t|^2`` whose gradient (6) is the law (4)."""
    headings = np.asarray(believed_heading_rad, dtype=float)
    n = headings.shape[-1]
    error = centroid_velocity(headings) - np.asarray(target_velocity)
    return 0.5 * n * np.abs(error) ** 2


def tracking_weight(distance: ArrayLike, alpha: ArrayLike) -> NDArray[np.float64]:
    """Eq. (11): ``w = 1 - exp(-alpha |r_bar - r_t|)``; ``distance`` >= 0 (normalised)."""
    return -np.expm1(-np.asarray(alpha) * np.asarray(distance, dtype=float))


def direction_to_target(centroid: ArrayLike, target_position: ArrayLike) -> NDArray:
    """Unit vector from the centroid to the target, ``(r_t - r_bar)/|r_bar - r_t|``, with the
    limit (12): exactly 0 when the two coincide.  (...,) complex -> (...,) complex."""
    offset = np.asarray(target_position) - np.asarray(centroid)
    distance = np.abs(offset)
    safe = np.where(distance > ZERO_DISTANCE, distance, 1.0)
    return np.where(distance > ZERO_DISTANCE, offset / safe, 0.0)


def position_tracking(
    own_heading_rad: ArrayLike,
    believed_position: ArrayLike,
    target_position: ArrayLike,
    target_velocity: ArrayLike,
    K: ArrayLike,
    alpha: ArrayLike,
) -> NDArray[np.float64]:
    """Eq. (14), second term (the consistent form of (15)):
    ``u_track = -K <w rdot_t - w (r_t - r_bar)/|r_bar - r_t|, i exp(i theta_k)>``.

    ``believed_position`` (..., N) complex, normalised; the centroid is its mean.
    ``target_position``, ``target_velocity`` (...,) complex, normalised.
    """
    own = np.asarray(own_heading_rad, dtype=float)
    centroid = np.mean(np.asarray(believed_position), axis=-1)
    w = tracking_weight(np.abs(np.asarray(target_position) - centroid), alpha)
    reference_shift = w * np.asarray(target_velocity) - w * direction_to_target(
        centroid, target_position
    )
    return -np.asarray(K) * inner(reference_shift, 1j * np.exp(1j * own))


def position_tracking_sinusoidal(
    own_heading_rad: ArrayLike,
    believed_position: ArrayLike,
    target_position: ArrayLike,
    target_speed: ArrayLike,
    target_heading_rad: ArrayLike,
    K: ArrayLike,
    alpha: ArrayLike,
) -> NDArray[np.float64]:
    """Eq. (16): ``-K (w v_t sin(theta_t - theta_k) - w sin(phi_ct - theta_k))`` where
    ``phi_ct`` is the angle of the vector from the centroid to the target.  At zero distance
    the second term vanishes, as (12) requires."""
    own = np.asarray(own_heading_rad, dtype=float)
    centroid = np.mean(np.asarray(believed_position), axis=-1)
    offset = np.asarray(target_position) - centroid
    w = tracking_weight(np.abs(offset), alpha)
    toward = np.where(np.abs(offset) > ZERO_DISTANCE, np.sin(np.angle(offset) - own), 0.0)
    return -np.asarray(K) * (
        w * np.asarray(target_speed) * np.sin(np.asarray(target_heading_rad) - own) - w * toward
    )


def check_klein_team(vehicle_count: int) -> None:
    """Klein's spacing law (28) is defined for exactly 3 vehicles: ``ValueError`` for any other N."""
    if vehicle_count != 3:
        raise ValueError(
            f"Klein's spacing law (28) is defined for exactly 3 vehicles, got N={vehicle_count}"
            " (use the beacon law for any other team size)"
        )


def klein_spacing(believed_heading_rad: ArrayLike, own_index: ArrayLike) -> NDArray[np.float64]:
    """Eq. (28), Klein's spacing term for exactly three vehicles:
    ``u_1 = sin(theta_3 - theta_2)``, ``u_2 = sin(theta_1 - theta_3)``, ``u_3 = sin(theta_2 - theta_1)``.

    ``believed_heading_rad`` (..., 3); ``own_index`` (...,) integer in {0, 1, 2}: which entry
    of the table is the believer (0-based).  Any N other than 3 raises ``ValueError``.
    """
    headings = np.asarray(believed_heading_rad, dtype=float)
    check_klein_team(headings.shape[-1])
    k = np.asarray(own_index)
    if np.any((k < 0) | (k > 2)):
        raise ValueError("own_index must be 0, 1 or 2 for Klein's spacing law")
    # Believer k's term is sin(theta_{k+2} - theta_{k+1}), indices mod 3: select among the
    # three with two comparisons (no index arrays: this runs every control tick of a batch).
    h0, h1, h2 = headings[..., 0], headings[..., 1], headings[..., 2]
    return np.where(k == 0, np.sin(h2 - h1), np.where(k == 1, np.sin(h0 - h2), np.sin(h1 - h0)))


def beacon_spacing(
    own_position: ArrayLike,
    own_heading_rad: ArrayLike,
    target_position: ArrayLike,
    omega0: ArrayLike,
    Ks: ArrayLike,
) -> NDArray[np.float64]:
    """Eq. (34), the beacon term: ``-omega0 - omega0 Ks <r_k - r_t, rdot_k>``.

    Drives the vehicle clockwise round the target on a circle of radius ``1/omega0``
    (normalised units, i.e. ``V/omega0`` metres).  Uses only the vehicle's own state and the
    target estimate, so it holds for any N.  All arguments (...,); positions complex.
    """
    offset = np.asarray(own_position) - np.asarray(target_position)
    velocity = np.exp(1j * np.asarray(own_heading_rad, dtype=float))
    omega0 = np.asarray(omega0)
    return -omega0 - omega0 * np.asarray(Ks) * inner(offset, velocity)


def turn_rate_command(
    law: str | NDArray,
    own_index: ArrayLike,
    own_position_m: ArrayLike,
    own_heading_rad: ArrayLike,
    believed_position_m: ArrayLike,
    believed_heading_rad: ArrayLike,
    target_position_m: ArrayLike,
    target_velocity_m_s: ArrayLike,
    speed_m_s: ArrayLike,
    K: ArrayLike,
    alpha: ArrayLike,
    omega0: ArrayLike,
    Ks: ArrayLike,
    believed_direction: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Eq. (2): ``u = u_match + u_track + u_space`` in rad/s, for each believer.

    Equal to the sum of :func:`velocity_matching`, :func:`position_tracking` and
    :func:`klein_spacing` or :func:`beacon_spacing` (the tests check it), computed with the
    shared pieces evaluated once: this is the agent's and the simulator's hot path.

    ``law``: ``"klein"`` or ``"beacon"``, or a boolean array (...,) that is True where the
    believer uses Klein's term (only valid when N = 3).  ``own_index`` (...,) int: the
    believer's entry in its own table (used by Klein's term only).  ``own_position_m`` (...,)
    complex and ``own_heading_rad`` (...,): the believer's true state, which is also what its
    own entry of the table holds.  ``believed_position_m`` (..., N) complex metres and
    ``believed_heading_rad`` (..., N): the neighbour table.  Target estimate (...,) complex.
    ``speed_m_s`` (...,) is the vehicle speed used for normalisation; gains broadcast to (...,).
    ``believed_direction`` (..., N) complex, optional: ``exp(1j * believed_heading_rad)``, the
    unit velocities of (3), if the caller keeps them (the simulator's neighbour tables do, so a
    tick costs no N² exponentials); it must be exactly that, the result is then bit-identical.
    """
    speed = np.asarray(speed_m_s, dtype=float)
    headings = np.asarray(believed_heading_rad, dtype=float)
    n = headings.shape[-1]
    directions = np.exp(1j * headings) if believed_direction is None else np.asarray(believed_direction)
    own_conj_direction = np.conj(np.exp(1j * np.asarray(own_heading_rad, dtype=float)))
    target_position = np.asarray(target_position_m) / speed
    target_velocity = np.asarray(target_velocity_m_s) / speed

    # np.add.reduce is np.sum without its Python wrapper (same reduction, same result).
    centroid = np.add.reduce(np.asarray(believed_position_m), axis=-1) / (n * speed)
    offset = target_position - centroid
    distance = np.abs(offset)
    w = -np.expm1(-np.asarray(alpha) * distance)
    apart = distance > ZERO_DISTANCE
    toward = np.where(apart, offset / np.where(apart, distance, 1.0), 0.0)
    # (13): the centroid velocity error against the reference velocity (10).
    error = np.add.reduce(directions, axis=-1) / n - (1.0 - w) * target_velocity - w * toward
    u = -np.asarray(K) * np.imag(error * own_conj_direction)

    if isinstance(law, str):
        if law not in LAWS:
            raise ValueError(f"unknown control law {law!r}; expected one of {', '.join(LAWS)}")
        use_klein = np.full(u.shape, law == "klein")
    else:
        use_klein = np.asarray(law, dtype=bool)
        if use_klein.shape != u.shape:
            use_klein = np.broadcast_to(use_klein, u.shape)
    if use_klein.all():
        return u + klein_spacing(headings, own_index)
    own_offset = np.asarray(own_position_m) / speed - target_position
    omega0 = np.asarray(omega0)
    beacon = -omega0 - omega0 * np.asarray(Ks) * np.real(own_offset * own_conj_direction)
    if use_klein.any():
        return u + np.where(use_klein, klein_spacing(headings, own_index), beacon)
    return u + beacon


def turn_rate_command_one(
    law: str,
    own_index: int,
    own_position_m: complex,
    own_heading_rad: float,
    believed_position_sum_m: complex,
    believed_direction_sum: complex,
    believed_count: int,
    believed_heading_rad: Sequence[float],
    target_position_m: complex,
    target_velocity_m_s: complex,
    speed_m_s: float,
    K: float,
    alpha: float,
    omega0: float,
    Ks: float,
) -> float:
    """Eq. (2), ``u = u_match + u_track + u_space`` (rad/s), for one believer in plain Python
    floats: :func:`turn_rate_command` with batch shape ``()``, from the sums its table needs
    rather than the table itself.  An agent runs this every control tick; numpy's per-call
    overhead on scalars was most of the law's cost there, and after the loop's sleep numpy's
    code runs ~10x slower than hot (``docs/performance.md``).

    ``believed_position_sum_m`` (complex metres): the sum of the N believed positions (own entry
    included), whose mean is the centroid of (13); ``believed_direction_sum``: the sum of the N
    unit velocities ``exp(i theta_j)`` of (3); ``believed_count``: N; ``believed_heading_rad``
    (N,) in table order, read only by Klein's term (28) (``own_index`` is the believer's entry
    there); the beacon term (34) uses the own state and the target estimate only.  Target
    estimate (complex metres, m/s), ``speed_m_s`` for the normalisation, gains as in
    :func:`turn_rate_command`, whose result this equals to rounding (the tests check 1e-12).
    """
    if law not in LAWS:
        raise ValueError(f"unknown control law {law!r}; expected one of {', '.join(LAWS)}")
    own_conj_direction = complex(math.cos(own_heading_rad), -math.sin(own_heading_rad))
    target_position = target_position_m / speed_m_s
    target_velocity = target_velocity_m_s / speed_m_s
    offset = target_position - believed_position_sum_m / (believed_count * speed_m_s)
    distance = abs(offset)
    w = -math.expm1(-alpha * distance)  # (11)
    toward = offset / distance if distance > ZERO_DISTANCE else 0j  # (12) at zero distance
    # (13): the centroid velocity error against the reference velocity (10).
    error = believed_direction_sum / believed_count - (1.0 - w) * target_velocity - w * toward
    u = -K * (error * own_conj_direction).imag
    if law == "klein":  # (28): believer k's term is sin(theta_{k+2} - theta_{k+1}), indices mod 3
        if len(believed_heading_rad) != 3 or believed_count != 3 or own_index not in (0, 1, 2):
            klein_spacing(np.asarray(believed_heading_rad), own_index)  # (raises, with its message)
            raise ValueError("Klein's spacing law (28) needs the three believed headings and N = 3")
        h = believed_heading_rad
        return u + math.sin(h[(own_index + 2) % 3] - h[(own_index + 1) % 3])
    own_offset = own_position_m / speed_m_s - target_position
    return u - omega0 - omega0 * Ks * (own_offset * own_conj_direction).real
