"""An agent's neighbour table and its estimators: what this vehicle believes about the others.

The table holds, per peer sysid, the newest state heard (by measurement stamp; an older state
arriving late is counted stale and dropped) and when it was heard.  A peer silent for longer
than ``silence_timeout_s`` is left out of the centroid (and logged by the agent) until it speaks
again.  ``believed`` turns the table into the arrays the control laws take, with the agent's own
true state in its own entry:

* ``hold``: each peer's last state as it was (the paper);
* ``predict``: each peer's last state propagated to now along the arc of its reported turn rate
  at its reported speed (``vehicle_agent.kinematics``), and the target moved on with its
  reported velocity.

Mission-frame positions are complex metres; times are mission seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vehicle_agent.kinematics import propagate_arc, propagate_arc_one
from vehicle_agent.state_codec import PeerState, TargetSample


@dataclass
class PeerEntry:
    state: PeerState
    heard_s: float  # mission time the newest state arrived
    #: ``exp(i heading)`` of the state, the peer's unit velocity in (3): computed once per state
    #: heard rather than every control tick.
    direction: complex = field(init=False)

    def __post_init__(self) -> None:
        self.direction = complex(math.cos(self.state.heading_rad), math.sin(self.state.heading_rad))


@dataclass
class NeighbourTable:
    own_sysid: int
    silence_timeout_s: float
    entries: dict[int, PeerEntry] = field(default_factory=dict)
    stale: int = 0
    duplicates: int = 0
    accepted: int = 0
    #: Bumped whenever an entry or its ``heard_s`` changes (what the cached sums depend on).
    _changes: int = field(default=0, repr=False)
    #: ``hold``'s peer sums as last computed (``_PeerSums``), reused while still exact.
    _peer_sums: "_PeerSums | None" = field(default=None, repr=False)

    def seed(self, states: list[PeerState]) -> None:
        """Pre-flight knowledge (the mission's initial states), stamped as given."""
        for state in states:
            if state.sysid != self.own_sysid:
                self.entries[state.sysid] = PeerEntry(state, state.stamp_s)
                self._changes += 1

    def update(self, state: PeerState, now_s: float) -> bool:
        """Take a peer's state; False if we already hold a newer one (counted stale) or the same
        one (counted duplicate, but it still counts as hearing from the peer)."""
        if state.sysid == self.own_sysid:
            return False
        entry = self.entries.get(state.sysid)
        if entry is not None and state.stamp_s < entry.state.stamp_s:
            self.stale += 1
            return False
        if entry is not None and state.stamp_s == entry.state.stamp_s:
            entry.heard_s = now_s  # a repeat (or the t = 0 broadcast of a seeded state): heard, nothing new
            self.duplicates += 1
            self._changes += 1
            return False
        self.entries[state.sysid] = PeerEntry(state, now_s)
        self.accepted += 1
        self._changes += 1
        return True

    def active_peers(self, now_s: float) -> list[int]:
        """Peers heard within the silence timeout; a pre-flight seed counts as heard at its stamp
        (t = 0), so a peer that never speaks is dropped ``silence_timeout_s`` into the mission."""
        return sorted(s for s, e in self.entries.items() if now_s - e.heard_s <= self.silence_timeout_s)

    def believed(self, now_s: float, own: PeerState, estimator: str) -> tuple[np.ndarray, np.ndarray, int, list[int]]:
        """``(positions (n,) complex, headings (n,), own_index, sysids)`` for the laws, over the
        active peers and this vehicle, in sysid order."""
        sysids = sorted(set(self.active_peers(now_s)) | {self.own_sysid})
        positions = np.empty(len(sysids), dtype=complex)
        headings = np.empty(len(sysids))
        for i, sysid in enumerate(sysids):
            state = own if sysid == self.own_sysid else self.entries[sysid].state
            if estimator == "predict" and sysid != self.own_sysid:
                position, heading = propagate_arc(state.position_m, state.heading_rad, state.turn_rate_rad_s,
                                                  state.speed_m_s, now_s - state.stamp_s)
                positions[i], headings[i] = complex(position), float(heading)
            else:
                positions[i], headings[i] = state.position_m, state.heading_rad
        return positions, headings, sysids.index(self.own_sysid), sysids

    def believed_sums(self, now_s: float, own: PeerState, estimator: str,
                      with_headings: bool = True) -> tuple[complex, complex, list[int], int, list[float]]:
        """What ``vehicle_agent.laws.turn_rate_command_one`` takes of :meth:`believed`, in plain
        Python: ``(sum of the positions (complex m), sum of exp(i heading), sysids, own_index,
        headings (rad))`` over the same entries (the active peers and this vehicle, in sysid
        order) with the same estimator; ``headings`` is empty unless ``with_headings`` (only
        Klein's term reads them).  With ``hold`` the peers' part is kept between calls
        while no entry changed and no active peer fell silent (each peer's unit velocity is
        computed once per state, ``PeerEntry.direction``), so a control tick adds only its own
        state; the same ``sysids`` list comes back then, which tells the caller nothing changed."""
        if estimator == "predict":
            sums = self._predicted_sums(now_s, own)
            return sums if with_headings else (*sums[:4], [])
        sums = self._peer_sums
        if sums is None or sums.changes != self._changes or now_s < sums.computed_s or \
                now_s - sums.earliest_heard_s > self.silence_timeout_s:
            sums = self._peer_sums = self._hold_peer_sums(now_s)
        heading = own.heading_rad
        headings = sums.headings[:sums.own_index] + [heading] + sums.headings[sums.own_index:] if with_headings else []
        return (sums.position_sum_m + own.position_m, sums.direction_sum + complex(math.cos(heading), math.sin(heading)),
                sums.sysids, sums.own_index, headings)

    def _hold_peer_sums(self, now_s: float) -> "_PeerSums":
        timeout_s = self.silence_timeout_s
        active = sorted(sysid for sysid, entry in self.entries.items() if now_s - entry.heard_s <= timeout_s)
        position_sum = direction_sum = 0j
        headings = []
        for sysid in active:
            entry = self.entries[sysid]
            position_sum += entry.state.position_m
            direction_sum += entry.direction
            headings.append(entry.state.heading_rad)
        sysids = sorted(active + [self.own_sysid])
        earliest = min((self.entries[sysid].heard_s for sysid in active), default=math.inf)
        return _PeerSums(self._changes, now_s, earliest, sysids, sysids.index(self.own_sysid), position_sum,
                         direction_sum, headings)

    def _predicted_sums(self, now_s: float, own: PeerState) -> tuple[complex, complex, list[int], int, list[float]]:
        timeout_s = self.silence_timeout_s
        own_sysid = self.own_sysid
        entries = self.entries
        sysids = sorted([sysid for sysid, entry in entries.items() if now_s - entry.heard_s <= timeout_s] + [own_sysid])
        position_sum = direction_sum = 0j
        headings = []
        for sysid in sysids:
            if sysid == own_sysid:
                position, heading = own.position_m, own.heading_rad
            else:
                state = entries[sysid].state
                position, heading = propagate_arc_one(state.position_m, state.heading_rad, state.turn_rate_rad_s,
                                                      state.speed_m_s, now_s - state.stamp_s)
            position_sum += position
            direction_sum += complex(math.cos(heading), math.sin(heading))
            headings.append(heading)
        return position_sum, direction_sum, sysids, sysids.index(own_sysid), headings


@dataclass(frozen=True)
class _PeerSums:
    """The peers' part of :meth:`NeighbourTable.believed_sums` with ``hold``, computed at mission
    time ``computed_s`` from the table as of change ``changes``: exact for any later time at
    which the earliest-heard active peer (``earliest_heard_s``) is still within the timeout
    (silence only grows with time, so no other peer leaves or comes back before it)."""

    changes: int
    computed_s: float
    earliest_heard_s: float
    sysids: list[int]  # the active peers and this vehicle, sorted
    own_index: int
    position_sum_m: complex
    direction_sum: complex
    headings: list[float]  # the active peers' (rad), sysid order, this vehicle left out


def estimate_target(sample: TargetSample, now_s: float, estimator: str) -> complex:
    """Where the target is believed to be now: the sample (hold) or moved on (predict)."""
    if estimator == "predict":
        return sample.position_m + sample.velocity_m_s * (now_s - sample.stamp_s)
    return sample.position_m
