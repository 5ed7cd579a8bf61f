"""Tests of vehicle_agent.neighbours: the neighbour table (newest stamp wins, silence timeout,
rejoin), ``believed`` (sysid order, own state in its own entry), the ``predict`` estimator along
the arc of the unicycle (1) against the closed-form circle, and the target estimate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_agent.neighbours import NeighbourTable, estimate_target
from vehicle_agent.state_codec import PeerState, TargetSample


def _state(sysid, position=0j, heading=0.0, turn_rate=0.0, speed=1.0, stamp=0.0):
    return PeerState(sysid, complex(position), heading, turn_rate, speed, stamp)


def test_newest_stamp_wins_and_older_states_are_counted_stale():
    table = NeighbourTable(own_sysid=1, silence_timeout_s=5.0)
    assert table.update(_state(2, 1 + 1j, stamp=2.0), now_s=2.1)
    assert not table.update(_state(2, 9 + 9j, stamp=1.0), now_s=2.2)  # arrived late: older
    assert table.stale == 1 and table.accepted == 1
    assert table.entries[2].state.position_m == 1 + 1j and table.entries[2].heard_s == 2.1
    assert table.update(_state(2, 3 + 3j, stamp=3.0), now_s=3.05)
    assert table.entries[2].state.position_m == 3 + 3j and table.entries[2].heard_s == 3.05
    assert table.update(_state(3, 5j, stamp=0.5), now_s=3.1)  # each peer has its own newest
    assert not table.update(_state(3, 6j, stamp=0.4), now_s=3.2)
    assert not table.update(_state(2, 0j, stamp=2.5), now_s=3.3)
    assert table.stale == 3 and table.accepted == 3
    assert {s: e.state.stamp_s for s, e in table.entries.items()} == {2: 3.0, 3: 0.5}


def test_own_states_are_not_taken_nor_counted_stale():
    table = NeighbourTable(own_sysid=2, silence_timeout_s=5.0)
    assert not table.update(_state(2, stamp=1.0), now_s=1.0)
    assert table.entries == {} and table.stale == 0 and table.accepted == 0


def test_seed_holds_the_others_stamped_as_given():
    table = NeighbourTable(own_sysid=2, silence_timeout_s=5.0)
    table.seed([_state(1, 0j), _state(2, 3 + 0j), _state(3, 3j)])
    assert sorted(table.entries) == [1, 3]
    assert table.entries[3].state.position_m == 3j and table.entries[3].heard_s == 0.0
    assert table.active_peers(-10.0) == [1, 3]  # pre-flight
    assert not table.update(_state(3, 7j, stamp=-1.0), now_s=-0.5)  # older than the seed
    # As new as the seed (the t = 0 broadcast): a duplicate, not taken, but the peer was heard.
    assert not table.update(_state(3, 7j, stamp=0.0), now_s=0.1)
    assert table.entries[3].state.position_m == 3j and table.entries[3].heard_s == 0.1
    assert table.duplicates == 1
    assert table.update(_state(3, 7j, stamp=0.5), now_s=0.6)  # newer: taken


def test_silence_timeout_drops_a_peer_and_it_rejoins_when_heard():
    table = NeighbourTable(own_sysid=1, silence_timeout_s=5.0)
    own = _state(1, 0j, 0.5, stamp=7.0)
    table.update(_state(2, 2 + 0j, stamp=1.0), now_s=1.2)
    table.update(_state(3, 3j, stamp=2.0), now_s=2.2)
    assert table.active_peers(6.2) == [2, 3]  # exactly the timeout: still in
    assert table.active_peers(6.3) == [3]
    positions, headings, own_index, sysids = table.believed(6.3, own, "hold")
    assert sysids == [1, 3] and own_index == 0
    assert positions.tolist() == [0j, 3j] and headings.shape == (2,)
    assert table.active_peers(7.3) == []
    positions, headings, own_index, sysids = table.believed(7.3, own, "predict")
    assert sysids == [1] and own_index == 0 and positions.tolist() == [0j] and headings.tolist() == [0.5]
    assert 2 in table.entries  # still known, just not believed
    assert table.update(_state(2, 4 + 0j, stamp=9.0), now_s=9.1)  # heard again
    assert table.active_peers(9.1) == [2]
    positions, _, _, sysids = table.believed(9.1, own, "hold")
    assert sysids == [1, 2] and positions[1] == 4 + 0j
    assert table.active_peers(14.1) == [2] and table.active_peers(14.2) == []


def test_a_stale_state_does_not_refresh_the_silence_timer():
    table = NeighbourTable(own_sysid=1, silence_timeout_s=2.0)
    table.update(_state(2, stamp=5.0), now_s=5.0)
    table.update(_state(2, stamp=4.0), now_s=6.5)  # late and old
    assert table.entries[2].heard_s == 5.0
    assert table.active_peers(7.5) == []


@pytest.mark.parametrize("own_sysid, expected_index", [(1, 0), (2, 1), (3, 2), (5, 3)])
def test_believed_is_in_sysid_order_with_own_state_in_own_index(own_sysid, expected_index):
    table = NeighbourTable(own_sysid=own_sysid, silence_timeout_s=100.0)
    peers = [s for s in (1, 2, 3, 4, 5) if s != own_sysid][:3]
    for sysid in reversed(peers):  # inserted out of order
        table.update(_state(sysid, complex(sysid, -sysid), 0.1 * sysid, stamp=1.0), now_s=1.0)
    own = _state(own_sysid, 100 + 100j, -1.0, stamp=2.0)
    positions, headings, own_index, sysids = table.believed(2.0, own, "hold")
    assert sysids == sorted(peers + [own_sysid])
    assert own_index == expected_index and sysids[own_index] == own_sysid
    assert positions[own_index] == 100 + 100j and headings[own_index] == -1.0
    for i, sysid in enumerate(sysids):
        if sysid != own_sysid:
            assert positions[i] == complex(sysid, -sysid) and headings[i] == pytest.approx(0.1 * sysid)
    assert positions.dtype == complex and positions.shape == headings.shape == (4,)


def _circle(position, heading, turn_rate, speed, elapsed):
    """Closed form of (1) at constant turn rate: a circle of radius V/|u| about the centre
    ``r0 + i (V/u) e^{i theta0}``."""
    centre = position + 1j * (speed / turn_rate) * np.exp(1j * heading)
    heading_end = heading + turn_rate * elapsed
    return centre - 1j * (speed / turn_rate) * np.exp(1j * heading_end), heading_end


@pytest.mark.parametrize("turn_rate, speed, age", [(0.2, 1.0, 1.0), (-0.35, 1.0, 2.5), (0.05, 15.0, 3.0),
                                                   (1.5, 3.0, 4.0), (-2e-3, 1.0, 0.7)])
def test_predict_propagates_peers_along_the_arc(turn_rate, speed, age):
    table = NeighbourTable(own_sysid=1, silence_timeout_s=100.0)
    peer = _state(2, -3 + 4j, 0.8, turn_rate, speed, stamp=10.0)
    table.update(peer, now_s=10.2)
    own = _state(1, 1 + 1j, 2.0, 0.3, 1.0, stamp=10.0 + age)
    positions, headings, own_index, _ = table.believed(10.0 + age, own, "predict")
    expected_position, expected_heading = _circle(peer.position_m, peer.heading_rad, turn_rate, speed, age)
    assert abs(positions[1] - expected_position) < 1e-9 * max(1.0, speed * age)
    assert headings[1] == pytest.approx(expected_heading, abs=1e-12)
    # the distance flown along the arc is V * age, the chord never longer
    assert abs(positions[1] - peer.position_m) <= speed * age + 1e-12
    # its own entry is its own state, never propagated
    assert positions[own_index] == own.position_m and headings[own_index] == own.heading_rad
    # hold keeps the state as it was heard
    held, held_headings, _, _ = table.believed(10.0 + age, own, "hold")
    assert held[1] == peer.position_m and held_headings[1] == peer.heading_rad


def test_predict_straight_line_at_zero_turn_rate():
    table = NeighbourTable(own_sysid=3, silence_timeout_s=100.0)
    table.update(_state(1, 0j, math.pi / 4, 0.0, 2.0, stamp=0.0), now_s=0.0)
    positions, headings, own_index, sysids = table.believed(3.0, _state(3, stamp=3.0), "predict")
    assert sysids == [1, 3] and own_index == 1
    assert positions[0] == pytest.approx(6.0 * np.exp(1j * math.pi / 4), abs=1e-12)
    assert headings[0] == pytest.approx(math.pi / 4)


def test_estimate_target_hold_vs_predict():
    sample = TargetSample(position_m=5 + 5j, velocity_m_s=0.3 * np.exp(1j * 0.5), stamp_s=12.0)
    assert estimate_target(sample, 14.5, "hold") == 5 + 5j
    predicted = estimate_target(sample, 14.5, "predict")
    assert predicted == pytest.approx(5 + 5j + 2.5 * 0.3 * np.exp(1j * 0.5), abs=1e-12)
    assert estimate_target(sample, 12.0, "predict") == pytest.approx(5 + 5j)


@pytest.mark.parametrize("estimator", ["hold", "predict"])
def test_believed_sums_are_the_sums_of_believed(estimator):
    # What the agent's law takes each tick (the sums behind the centroid (13) and the centroid
    # velocity (3)) over the same entries as ``believed``: active peers and own state, sysid order.
    rng = np.random.default_rng(11)
    table = NeighbourTable(own_sysid=4, silence_timeout_s=5.0)
    for sysid in (9, 2, 7, 1, 5, 3):
        table.update(_state(sysid, complex(*rng.normal(scale=50.0, size=2)), float(rng.uniform(-3, 3)),
                            float(rng.normal(scale=0.2)), 12.0, stamp=10.0), now_s=10.0 if sysid != 7 else 1.0)
    own = _state(4, 3 - 2j, 0.7, 0.1, 12.0, stamp=11.0)
    positions, headings, own_index, sysids = table.believed(11.0, own, estimator)
    position_sum, direction_sum, sum_sysids, sum_own_index, sum_headings = table.believed_sums(11.0, own, estimator)
    assert sum_sysids == sysids == [1, 2, 3, 4, 5, 9] and sum_own_index == own_index == 3  # (7: silent)
    assert position_sum == pytest.approx(complex(positions.sum()), abs=1e-12 * 50 * len(sysids))
    assert direction_sum == pytest.approx(complex(np.exp(1j * headings).sum()), abs=1e-12)
    np.testing.assert_allclose(sum_headings, headings, rtol=0, atol=1e-15)


def test_believed_sums_kept_between_ticks_follow_every_change():
    # hold's peer sums are reused between ticks: they must follow a new state, a peer falling
    # silent (exactly at the timeout, as ``active_peers`` judges it), a repeat that brings it back.
    table = NeighbourTable(own_sysid=1, silence_timeout_s=5.0)
    table.update(_state(2, 10 + 0j, 0.5, stamp=0.0), now_s=0.0)
    table.update(_state(3, -4j, -1.0, stamp=0.0), now_s=2.0)
    own = _state(1, 1 + 1j, 0.1)

    def check(now_s):
        positions, headings, own_index, sysids = table.believed(now_s, own, "hold")
        position_sum, direction_sum, sum_sysids, sum_own_index, sum_headings = table.believed_sums(now_s, own, "hold")
        assert (sum_sysids, sum_own_index, sum_headings) == (sysids, own_index, list(headings))
        assert position_sum == pytest.approx(complex(positions.sum()), abs=1e-12)
        assert direction_sum == pytest.approx(complex(np.exp(1j * headings).sum()), abs=1e-12)
        return sysids

    assert check(1.0) == check(5.0) == [1, 2, 3]
    assert check(5.0 + 1e-9) == [1, 3]  # peer 2 heard at 0: silent for more than 5 s
    table.update(_state(3, 7 - 4j, -1.2, stamp=6.0), now_s=6.5)  # a newer state
    assert check(6.5) == [1, 3]
    table.update(_state(2, 10 + 0j, 0.5, stamp=0.0), now_s=7.0)  # a repeat: heard again, back
    assert check(7.0) == [1, 2, 3]
    assert check(20.0) == [1]


def test_believed_sums_leave_the_headings_out_unless_asked():
    table = NeighbourTable(own_sysid=1, silence_timeout_s=5.0)
    table.update(_state(2, 1j, 0.5, stamp=0.0), now_s=0.0)
    own = _state(1, 1 + 1j, 0.1)
    for estimator in ("hold", "predict"):
        with_headings = table.believed_sums(1.0, own, estimator)
        without = table.believed_sums(1.0, own, estimator, with_headings=False)
        assert with_headings[4] == [0.1, 0.5] and without[4] == [] and without[:4] == with_headings[:4]
