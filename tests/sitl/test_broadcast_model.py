"""Tests of sitl.broadcast_model.DelayedBroadcast: the paper's section V network (every
vehicle broadcasts its state periodically, every message arrives a constant delay later),
extended with jitter and loss, vectorised over M missions of N vehicles.

Tables are (M, N_receivers, N_senders).  The runner below follows the simulator's order
within a step: broadcasts at t, deliveries due by t, then (continuous missions) truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.broadcast_model import DelayedBroadcast

N = 3


def truth(t, m_count, n=N):
    """A synthetic true state whose every value encodes the time it was measured:
    position = 10 (j + 1) + 100 m + i (j + 1) t, heading = 0.1 t + 0.5 j,
    turn rate = 0.01 t (j + 1) + 0.02 t m (zero at t = 0: the tables start with zero turn
    rates, the vehicles' initial turn rate)."""
    m = np.arange(m_count)[:, None]
    j = np.arange(n)[None, :]
    position = 10.0 * (j + 1) + 100.0 * m + 1j * (j + 1) * t
    heading = 0.1 * t + 0.5 * j + 0.0 * m
    turn_rate = 0.01 * t * (j + 1) + 0.02 * t * m
    return position.astype(complex), heading.astype(float), turn_rate.astype(float)


def truth_at_stamps(stamp):
    """truth() of each sender evaluated at each table entry's stamp: (M, N, N) arrays."""
    m_count, n, _ = stamp.shape
    m = np.arange(m_count)[:, None, None]
    j = np.arange(n)[None, None, :]
    position = 10.0 * (j + 1) + 100.0 * m + 1j * (j + 1) * stamp
    heading = 0.1 * stamp + 0.5 * j
    turn_rate = 0.01 * stamp * (j + 1) + 0.02 * stamp * m
    return position, heading, turn_rate


def make(period, delay, jitter=0.0, loss=0.0, seeds=None, n=N, initial_offset=0.0):
    period, delay = np.atleast_1d(period).astype(float), np.atleast_1d(delay).astype(float)
    m_count = len(period)
    jitter = np.broadcast_to(np.asarray(jitter, dtype=float), (m_count,)).copy()
    loss = np.broadcast_to(np.asarray(loss, dtype=float), (m_count,)).copy()
    seeds = list(range(m_count)) if seeds is None else seeds
    position, heading, _ = truth(0.0, m_count, n)
    return DelayedBroadcast(period, delay, jitter, loss, seeds, position + initial_offset, heading + initial_offset)


def run(net, dt, steps, n=N):
    """Fly the network; returns per-step snapshots (t, position, heading, turn rate, stamp,
    delivered, lost, stale) taken after the step's deliveries."""
    history = []
    m_count = net.mission_count
    for k in range(steps + 1):
        t = k * dt
        p, h, w = truth(t, m_count, n)
        net.broadcast(t, p, h, w)
        net.deliver(t)
        net.know_continuously(t, p, h, w)
        tb = net.tables
        history.append(
            dict(
                t=t,
                position=tb.position_m.copy(),
                heading=tb.heading_rad.copy(),
                turn_rate=tb.turn_rate_rad_s.copy(),
                stamp=tb.stamp_s.copy(),
                delivered=net.delivered.copy(),
                lost=net.lost.copy(),
                stale=net.stale.copy(),
                sent=net.sent.copy(),
            )
        )
    return history


OFF = ~np.eye(N, dtype=bool)


def _assert_entries_hold_state_sent_at_stamp(snapshot, off=OFF):
    p, h, w = truth_at_stamps(snapshot["stamp"])
    mask = np.broadcast_to(off, p.shape)
    np.testing.assert_allclose(snapshot["position"][mask], p[mask], rtol=0, atol=1e-12)
    np.testing.assert_allclose(snapshot["heading"][mask], h[mask], rtol=0, atol=1e-12)
    np.testing.assert_allclose(snapshot["turn_rate"][mask], w[mask], rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Periodic, delayed (the paper's model)


def test_period_1_delay_half_updates_only_at_half_seconds():
    # Section V: a state x_i(t) sent at t is received at t + d.  Period 1 s, d = 0.5 s: a
    # receiver's table changes only at t = 0.5, 1.5, 2.5, ... and then holds x(t - 0.5).
    dt, steps = 0.05, 120  # 6 s
    net = make(1.0, 0.5, initial_offset=1000.0)  # initial table != the t = 0 broadcast
    history = run(net, dt, steps)
    changes, deliveries = [], []
    for prev, cur in zip(history, history[1:]):
        if not np.array_equal(prev["position"], cur["position"]):
            changes.append(round(cur["t"], 9))
        if cur["delivered"][0] != prev["delivered"][0]:
            deliveries.append(round(cur["t"], 9))
            assert cur["delivered"][0] - prev["delivered"][0] == N * (N - 1)
    assert changes == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    assert deliveries == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    for snap in history:
        t = snap["t"]
        if t < 0.5 - 1e-9:
            continue
        expected_stamp = math.floor(t - 0.5 + 1e-9)  # the broadcast of t - 0.5, rounded down
        assert np.all(snap["stamp"][0][OFF] == expected_stamp), t
        _assert_entries_hold_state_sent_at_stamp(snap)


def test_initial_tables_hold_initial_states_until_first_delivery():
    net = make(1.0, 0.5)
    history = run(net, 0.1, 4)  # t = 0 .. 0.4
    p0, h0, _ = truth(0.0, 1)
    for snap in history:
        np.testing.assert_array_equal(snap["position"][0], np.repeat(p0, N, axis=0))
        np.testing.assert_array_equal(snap["heading"][0], np.repeat(h0, N, axis=0))
        assert np.all(snap["stamp"] == 0.0)
        assert snap["delivered"][0] == 0


def test_own_entries_are_never_broadcast_to_oneself():
    history = run(make(1.0, 0.5, initial_offset=7.0), 0.1, 40)
    p0, _, _ = truth(0.0, 1)
    for snap in history:
        np.testing.assert_array_equal(np.diagonal(snap["position"][0]), p0[0] + 7.0)
    assert history[-1]["sent"][0] == 5 * N * (N - 1)  # broadcasts at 0..4 s, one copy per receiver


def test_delay_zero_updates_at_broadcast_time():
    history = run(make(1.0, 0.0, initial_offset=1000.0), 0.1, 50)
    for snap in history:
        expected_stamp = math.floor(snap["t"] + 1e-9)
        assert np.all(snap["stamp"][0][OFF] == expected_stamp), snap["t"]
        _assert_entries_hold_state_sent_at_stamp(snap)


def test_step_not_aligned_with_period():
    # dt = 0.07: broadcasts go out at the first step at or after k * period, and each copy
    # is delivered at the first step at or after send time + delay.
    dt, delay = 0.07, 0.5
    history = run(make(1.0, delay), dt, 150)
    grid = np.arange(151) * dt
    send_times = [grid[np.argmax(grid + 1e-9 >= k)] for k in range(10)]
    for snap in history:
        stamp = snap["stamp"][0][OFF]
        assert np.all(stamp == stamp[0])
        s = stamp[0]
        assert any(abs(s - x) < 1e-12 for x in send_times)
        # the newest broadcast that should have arrived by now
        arrived = [x for x in send_times if x + delay <= snap["t"] + 1e-9]
        assert s == (arrived[-1] if arrived else 0.0)
        _assert_entries_hold_state_sent_at_stamp(snap)


# ---------------------------------------------------------------------------------------------
# Loss


def test_loss_half_drops_about_half_and_counts_it():
    n, broadcasts = 5, 400
    net = make(1.0, 0.0, loss=0.5, seeds=[12], n=n)
    off = ~np.eye(n, dtype=bool)
    history = run(net, 1.0, broadcasts - 1, n=n)
    sent, lost, delivered = int(net.sent[0]), int(net.lost[0]), int(net.delivered[0])
    assert sent == broadcasts * n * (n - 1)
    assert lost + delivered == sent and net.stale[0] == 0
    # Binomial(8000, 1/2): sd 0.0056 of the fraction; 6 sd tolerance.
    assert lost / sent == pytest.approx(0.5, abs=0.034)
    # With delay 0 and one step per broadcast, an entry is fresh exactly when its copy got
    # through: those entries count the delivered copies (at t = 0 every stamp is 0 anyway).
    fresh = sum(int(np.sum(snap["stamp"][0][off] == snap["t"])) for snap in history[1:])
    assert fresh + history[0]["delivered"][0] == delivered
    assert 0 < history[0]["delivered"][0] < n * (n - 1)
    for snap in history:
        _assert_entries_hold_state_sent_at_stamp(snap, off)


def test_zero_loss_drops_nothing():
    net = make(1.0, 0.3, seeds=[5])
    run(net, 0.1, 100)  # the t = 10 s broadcast is still in flight
    assert net.lost[0] == 0 and net.delivered[0] == net.sent[0] - N * (N - 1)
    net.deliver(10.3)
    assert net.delivered[0] == net.sent[0] == 11 * N * (N - 1)


# ---------------------------------------------------------------------------------------------
# Jitter: reordering, stale copies never overwrite newer ones


def test_jitter_stale_messages_never_overwrite_newer():
    dt, delay, jitter = 0.1, 0.2, 3.0
    net = make([1.0, 0.5], [delay, delay], jitter=[jitter, jitter], loss=[0.0, 0.2], seeds=[3, 4])
    history = run(net, dt, 600)  # 60 s
    for prev, cur in zip(history, history[1:]):
        assert np.all(cur["stamp"] >= prev["stamp"]), cur["t"]  # never older
        changed = cur["stamp"] != prev["stamp"]
        latency = cur["t"] - cur["stamp"][changed]
        assert np.all(latency >= delay - 1e-9)
        assert np.all(latency <= delay + jitter + dt + 1e-9)
        _assert_entries_hold_state_sent_at_stamp(cur)
    assert np.all(net.stale > 0)  # jitter > period: copies overtake each other
    # Flush what is still in flight, then every copy is delivered, stale or lost.
    for k in range(1, 60):
        net.deliver(60.0 + k * dt)
    np.testing.assert_array_equal(net.delivered + net.stale + net.lost, net.sent)
    assert net.lost[0] == 0 and net.lost[1] > 0


# ---------------------------------------------------------------------------------------------
# Continuous (period 0)


def test_continuous_mode_mirrors_truth_and_leaves_periodic_missions_alone():
    dt, steps = 0.1, 30
    mixed = make([0.0, 1.0], [0.0, 0.5], seeds=[0, 1])
    history = run(mixed, dt, steps)
    alone = run(make([1.0], [0.5], seeds=[1]), dt, steps)
    for snap, solo in zip(history, alone):
        p, h, w = truth(snap["t"], 2)
        np.testing.assert_array_equal(snap["position"][0], np.repeat(p[0][None, :], N, axis=0))
        np.testing.assert_array_equal(snap["heading"][0], np.repeat(h[0][None, :], N, axis=0))
        np.testing.assert_array_equal(snap["turn_rate"][0], np.repeat(w[0][None, :], N, axis=0))
        assert np.all(snap["stamp"][0] == snap["t"])
        # The periodic mission (index 1) is exactly what it is when flown alone, apart from
        # its mission-dependent values (truth() adds 100 m per mission index).
        np.testing.assert_array_equal(snap["stamp"][1], solo["stamp"][0])
        np.testing.assert_array_equal(snap["position"][1] - 100.0, solo["position"][0])
        np.testing.assert_array_equal(snap["heading"][1], solo["heading"][0])
    assert mixed.sent[0] == 0 and mixed.delivered[0] == 0


# ---------------------------------------------------------------------------------------------
# Reproducible random streams


def _history_of(net_args, index, steps=300, dt=0.1, n=N):
    net = make(**net_args, n=n)
    history = run(net, dt, steps, n=n)
    return (
        np.array([s["stamp"][index] for s in history]),
        (int(net.lost[index]), int(net.stale[index]), int(net.delivered[index]), int(net.sent[index])),
    )


A = dict(period=1.0, delay=0.3, jitter=1.5, loss=0.3, seed=7)
B = dict(period=0.5, delay=0.1, jitter=0.4, loss=0.6, seed=3)
C = dict(period=1.0, delay=0.0, jitter=0.0, loss=0.0, seed=7)  # draws nothing


def _batch(*missions):
    return dict(
        period=[m["period"] for m in missions],
        delay=[m["delay"] for m in missions],
        jitter=[m["jitter"] for m in missions],
        loss=[m["loss"] for m in missions],
        seeds=[m["seed"] for m in missions],
    )


def test_same_seed_same_losses_regardless_of_batch():
    solo_stamps, solo_counts = _history_of(_batch(A), 0)
    assert solo_counts[0] > 0 and solo_counts[1] > 0  # the draws matter
    for batch, index in [
        (_batch(B, A), 1),
        (_batch(A, B, C), 0),
        (_batch(C, B, A, B), 2),
        (_batch(A, A), 1),
    ]:
        stamps, counts = _history_of(batch, index)
        np.testing.assert_array_equal(stamps, solo_stamps)
        assert counts == solo_counts


def test_different_seed_different_losses():
    stamps_a, counts_a = _history_of(_batch(A), 0)
    stamps_b, counts_b = _history_of(_batch({**A, "seed": 8}), 0)
    assert not np.array_equal(stamps_a, stamps_b)


# ---------------------------------------------------------------------------------------------
# What the simulator adds before each control tick


def test_directions_always_equal_exp_of_headings():
    """The kept unit velocities (3) are exactly exp(i heading) of every entry, through
    jittered, lossy and continuous deliveries."""
    net = make([1.0, 0.5, 0.0], [0.3, 0.1, 0.0], jitter=[0.7, 0.2, 0.0], loss=[0.3, 0.0, 0.0], seeds=[1, 2, 3])
    for k in range(60):
        t = 0.1 * k
        p, h, w = truth(t, 3)
        net.broadcast(t, p, h, w)
        net.deliver(t)
        net.know_continuously(t, p, h, w)
        np.testing.assert_array_equal(net.tables.direction, np.exp(1j * net.tables.heading_rad))
    assert net.delivered[0] > 0 and net.lost[0] > 0


def test_know_own_states_writes_only_the_diagonal():
    net = make(1.0, 0.5)
    run(net, 0.1, 12)  # one delivery at 0.5 s
    before = {name: getattr(net.tables, name).copy() for name in ("position_m", "heading_rad", "turn_rate_rad_s", "stamp_s")}
    p, h, w = truth(1.3, 1)
    net.know_own_states(1.3, p, h, w)
    for name, value in before.items():
        after = getattr(net.tables, name)
        np.testing.assert_array_equal(after[0][OFF], value[0][OFF])
    np.testing.assert_array_equal(np.diagonal(net.tables.position_m[0]), p[0])
    np.testing.assert_array_equal(np.diagonal(net.tables.heading_rad[0]), h[0])
    np.testing.assert_array_equal(np.diagonal(net.tables.turn_rate_rad_s[0]), w[0])
    np.testing.assert_array_equal(np.diagonal(net.tables.stamp_s[0]), 1.3)
    np.testing.assert_array_equal(net.tables.direction, np.exp(1j * net.tables.heading_rad))
