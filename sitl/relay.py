"""``swarmtrack relay``: the radio network between vehicle agents, as a delaying UDP relay.

On the wire.  The relay listens on one UDP socket (``--listen udpin:HOST:PORT``, default
``udpin:127.0.0.1:14600``); each agent sends its MAVLink 2 traffic there (``--swarm
udpout:127.0.0.1:14600``) and receives the other agents' traffic back on the same socket pair.
Every datagram is split into frames by ``vehicle_agent.links.codec.FrameDecoder.split`` (the
semantics of pymavlink's robust ``v20.common`` parser, at C speed for unsigned MAVLink 2: one
datagram may carry several frames; MAVLink 1 and signed frames go through pymavlink's own parser
and are accepted too, and counted).  Bytes that are not a valid frame (bad prefix, bad CRC,
truncated, unknown message id) are counted as bad frames, by reason, and dropped; a datagram
too long to be MAVLink (``vehicle_agent.links``: ``MAX_PARSED_DATAGRAM_BYTES``) is counted
``oversized`` and dropped unparsed.  A valid frame is
forwarded as its **original bytes**, one frame per datagram, never re-encoded: sequence numbers,
truncated payloads and MAVLink 2 signatures pass through byte-identical.  The relay does not
judge values (an ODOMETRY full of NaN is a valid frame): that is each receiver's job.

Only the team is carried.  The relay plays the *team's* link, and knows the team from the
mission file (``Mission.vehicle_sysids``): a valid frame whose sender sysid is not a vehicle of
the mission (a ground station on the wrong port, a babbling radio, another team) is counted per
sysid (``foreign_by_sysid``; ``totals.foreign_frames``) and ignored (``not_in_team``), never
forwarded.  A real radio would carry such frames; docs/radio.md says why this one does not.

Peers.  Any address (ip, port) that sends a datagram becomes a peer from that instant; the
sysids of the frames it sends label it (a peer that has sent no valid frame yet is an
address-only peer and still receives traffic).  When a sysid shows up from a new address (an
agent restarted on another port) the old address loses that sysid, and is forgotten if it has
none left, but only once the old address has been silent for ``SYSID_MOVE_SILENCE_S`` (wall
seconds; agents speak at least once a second): until then a live agent keeps its place and the
frames from the other address are still forwarded but counted as ``sysid_conflicts``, so a
stranger sending under a live agent's sysid cannot cut that agent off.  A peer receives only
frames the relay received after it joined.

The network model is the mission's ``comms`` section (``vehicle_agent.mission``), as in the
in-process simulator (``sitl.broadcast_model``): each frame from sender S is delivered to every
*other* peer ``delay_s + U(0, jitter_s)`` mission seconds after the relay received it (drawn
independently per copy), or lost with probability ``loss`` independently per receiver.  Mission
seconds become wall seconds through the clock (``clock.wall_delay_s``: divided by the speedup).
Random draws come from ``numpy.random.default_rng([seed, 2])`` (stream 2 of the mission seed).

With the mission's ``comms.radio`` (:mod:`sitl.radio`, the same model as the simulator's) every
valid frame is first handed, at its arrival, to its sender sysid's radio on one shared channel
(wall seconds; airtimes become wall seconds through the clock): a frame its full transmit buffer
drops is forwarded to no one (``dropped_queue``); the others are due ``delay_s + U(0, jitter_s)``
after their transmission ends, and each copy is also lost with the range loss of the distance
between the sender and the receiver (``dropped_range``), both placed where their latest state
broadcast (ODOMETRY or SWARM_STATE) said; a peer whose place is not known yet loses nothing to
range.  Bytes (whole frames as received) are counted per sender and per type, with or without a
radio, and the stats' ``radio`` section adds the channel's figures.

Taps (``--tap CONNECTION``, e.g. the GCS logger's ``udpout:127.0.0.1:14700``) get an undelayed
copy of every valid frame the relay receives, immediately.

Timing.  A copy is due ``wall_delay`` after the datagram's arrival, taken from the kernel's
receive stamp (SO_TIMESTAMPNS, Linux) so that a late wake-up does not add to the delay.
Deliveries wait on a heap keyed by their due time on a monotonic wall timer; the loop sleeps in
``select`` until the next packet or until ``spin_s`` (1 ms) before the next due time, then polls
(spins) to send on time; while it is busy (awake more than half of the last 100 ms, as with
thousands of copies per second) it spins only the last ``spin_busy_s`` (0.2 ms), so that it
still sleeps between deliveries.  It asks Linux for 1 ns timer slack.  Reading stops for a
delivery that falls due, and after ``MAX_READS_PER_ROUND`` datagrams, so a flood delays a
delivery by at most one datagram's parsing; what overflows the socket's receive queue is counted
by the kernel (SO_RXQ_OVFL) and reported as ``kernel_drops``.  On a busy machine the scheduler,
not the loop, dominates the error: ``rt_priority`` (``--rt-priority``) runs the relay under
SCHED_FIFO when permitted.  Sends never block (a full buffer or an absent receiver is a counted
send error).  For each delivered copy the achieved error, send time minus due time, goes into
a 1 us histogram; the stats report its median, p99 and max in milliseconds.

Counters per sender sysid and per message type (received, delivered copies, copies dropped by
loss, bad frames), the ``input`` counters every process reports (``vehicle_agent.links.
input_summary``: datagrams, unusable and oversized ones, kernel drops, bad frames by reason,
MAVLink 1 frames; every valid frame is ``used``, i.e. forwarded) with peers, taps and the delay
error are one JSON object
(:meth:`RelayCore.stats`), rewritten atomically to ``--stats-file`` about once a second and at
exit, and printed as one line to stderr at exit (SIGINT/SIGTERM stop the relay cleanly).
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Collection

import numpy as np

from vehicle_agent.clock import Clock
from vehicle_agent.conventions import RELAY_PORT
from vehicle_agent.links import (
    ConnectionStringError,
    DatagramReader,
    Endpoint,
    FrameDecoder,
    LinkStats,
    UdpLink,
    ignored,
    input_summary,
    open_link,
    parse_connection,
)
from sitl.radio import RadioChannel, airtime_s, range_loss_probability_one
from vehicle_agent.mission import Comms, Mission, Radio
from vehicle_agent.state_codec import STATE_TYPES, decode_odometry
from vehicle_agent.process import ProcessLoop, StopFlag, set_realtime_priority
from vehicle_agent.timing import LatenessHistogram

DEFAULT_LISTEN = f"udpin:127.0.0.1:{RELAY_PORT}"
RNG_STREAM = 2                   # default_rng([seed, 2]): the relay's stream of the mission seed
SPIN_S = 0.001                   # poll instead of sleeping for the last 1 ms before a delivery ...
SPIN_BUSY_S = 0.0002             # ... or only the last 0.2 ms while the loop is busy:
BUSY_WINDOW_S = 0.1              # it slept less than half of the last 100 ms (and again the full
BUSY_ASLEEP_SHARE = 0.5          # spin once it sleeps over 3/4 of a window).  A 1 ms spin keeps a
IDLE_ASLEEP_SHARE = 0.75         # loop with deliveries due every ms or so from ever sleeping;
# under SCHED_FIFO the kernel's real-time throttling (950 ms per 1 s) then stalls it for up to
# 50 ms, and under normal scheduling it loses its core (bench/relay_throughput.py).
MAX_WAIT_S = 0.05                # longest sleep: bounds the reaction time to a stop request
STATS_QUIET_S = 0.005            # rewrite only when no delivery is due within 5 ms ...
STATS_MAX_DEFER_S = 2.0          # ... unless it has been deferred this long
SOCKET_BUFFER_BYTES = 1 << 20
MAX_READS_PER_ROUND = 256        # datagrams read before the loop looks at its clock, stop flag and stats again
SYSID_MOVE_SILENCE_S = 2.0       # a sysid moves to a new address only once its old one is this silent (wall s)
NOT_IN_TEAM = ignored("not_in_team")  # a valid frame of a system outside the mission's team: not carried

Address = tuple[str, int]
log = logging.getLogger("swarmtrack.sitl.relay")


@dataclass(frozen=True)
class RelayComms:
    """The network the relay plays: ``delay_s`` and ``jitter_s`` in mission seconds, ``loss``
    a probability per copy in [0, 1), ``seed`` of the random draws."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0
    radio: Radio | None = None

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")

    @classmethod
    def from_mission(cls, mission: Mission, delay_s: float | None = None, jitter_s: float | None = None,
                     loss: float | None = None, seed: int | None = None) -> "RelayComms":
        """The mission's ``comms`` and ``seed``, with the given values overriding them."""
        comms: Comms = mission.comms
        return cls(delay_s=comms.delay_s if delay_s is None else float(delay_s),
                   jitter_s=comms.jitter_s if jitter_s is None else float(jitter_s),
                   loss=comms.loss if loss is None else float(loss),
                   seed=mission.seed if seed is None else int(seed), radio=comms.radio)


@dataclass
class Peer:
    """One address the relay delivers to; times in mission seconds."""

    address: Address
    joined_mission_s: float
    sysids: set[int] = field(default_factory=set)
    datagrams: int = 0
    bad_frames: int = 0
    delivered_to: int = 0
    send_errors: int = 0
    last_heard_mission_s: float = 0.0
    last_heard_wall_s: float = -math.inf
    #: When the copies of its latest frame are due (wall s, without jitter): a later frame's
    #: copies are never due sooner (see :meth:`RelayCore._schedule`).
    last_due_wall_s: float = -math.inf


@dataclass
class Counters:
    """Frames received (and their ``bytes``; ``*_from_t0``: those received from mission time 0
    on, what the simulator's radio counts), copies delivered, copies and frames dropped by cause."""

    received: int = 0
    bytes: int = 0
    received_from_t0: int = 0
    bytes_from_t0: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_queue: int = 0
    dropped_range: int = 0
    bad_frames: int = 0


@dataclass(slots=True)
class Delivery:
    """One scheduled copy: ``data`` (original frame bytes) to ``address`` at ``due_wall_s``.
    ``by_sysid`` and ``by_type`` are the sender's and the type's counters (the relay's own
    objects, so that accounting a sent copy looks nothing up)."""

    due_wall_s: float
    address: Address
    data: bytes
    sysid: int
    msg_type: str
    by_sysid: Counters | None = field(default=None, repr=False, compare=False)
    by_type: Counters | None = field(default=None, repr=False, compare=False)


#: The relay's delay errors (send time - due time): 1 us bins up to 100 ms.
DelayErrorHistogram = LatenessHistogram


class RelayCore:
    """Peers, framing, the delivery schedule and the counters, without sockets or clocks.

    Wall times are seconds of one monotonic timer, passed in by the caller; mission delays
    become wall delays through ``clock.wall_delay_s``; ``clock.now_s()`` only stamps when peers
    joined and were last heard (mission seconds) for the stats.
    """

    def __init__(self, comms: RelayComms, clock: Clock, rng: np.random.Generator | None = None,
                 team_sysids: Collection[int] | None = None) -> None:
        self.comms = comms
        #: The systems whose frames the relay carries (the mission's vehicles); None: every system.
        self.team_sysids = None if team_sysids is None else frozenset(team_sysids)
        self.clock = clock
        self.rng = rng if rng is not None else np.random.default_rng([comms.seed, RNG_STREAM])
        self.peers: dict[Address, Peer] = {}
        self.address_of: dict[int, Address] = {}
        self.by_sysid: dict[str, Counters] = {}
        self.by_type: dict[str, Counters] = {}
        self._sysid_counters: dict[int, Counters] = {}  # by_sysid's entries by int sysid (the hot path's)
        #: Valid frames of systems outside the team, by sysid (``received`` only: none is carried).
        self.foreign_by_sysid: dict[str, Counters] = {}
        self.datagrams = 0
        self.send_errors = 0
        self.sysid_conflicts = 0
        self.delay_error = DelayErrorHistogram()
        self._heap: list[tuple[float, int, Delivery]] = []
        self._seq = 0
        self._decoder = FrameDecoder()
        #: Datagrams, frames, bad frames by reason; each valid frame ``used`` (carried) or, from a
        #: system outside the team, ``ignored`` (``not_in_team``).
        self.input = LinkStats()
        #: The radio channel (wall seconds), None without ``comms.radio``.
        self.channel = RadioChannel(comms.radio.queue_bytes) if comms.radio is not None else None
        #: Where each sysid's latest state broadcast placed it (mission frame, m): for range loss.
        self.position_m: dict[int, complex] = {}

    # -- receiving --------------------------------------------------------------------------

    def receive(self, data: bytes, sender: Address, wall_s: float) -> list[bytes]:
        """Take one datagram from ``sender`` received at ``wall_s``: learn the peer, schedule
        a copy of each valid frame to every other peer; return the valid frames' bytes (for
        the taps)."""
        self.datagrams += 1
        now_s = self.clock.now_s()
        peer = self.peers.get(sender)
        if peer is None:
            peer = self.peers[sender] = Peer(sender, now_s)
            log.info("relay: peer %s:%d joined", *sender)
        peer.datagrams += 1
        peer.last_heard_mission_s = now_s
        stats = self.input
        bad_before = stats.bad_frames
        team = self.team_sysids
        forwarded: list[bytes] = []
        for frame in self._decoder.split(data, stats):
            sysid = frame.sysid
            if team is not None and sysid not in team:
                stats.count(NOT_IN_TEAM)
                foreign = self._counters(self.foreign_by_sysid, str(sysid))
                foreign.received += 1
                foreign.bytes += len(frame.data)
                continue
            if sysid not in peer.sysids:
                self._learn(peer, sysid, wall_s)
            stats.used += 1  # (the USED verdict, counted inline: this is the relay's hot path)
            msg_type = frame.msg_type
            if self.channel is not None and msg_type in STATE_TYPES:
                message = self._decoder.decode_frame(frame)
                if message is not None and (state := decode_odometry(message, 0.0)):
                    self.position_m[sysid] = state.position_m
            forwarded.append(frame.data)
            self._schedule(frame.data, peer, sysid, msg_type, wall_s, now_s >= 0.0)
        bad = stats.bad_frames - bad_before
        if bad:
            peer.bad_frames += bad
            label = str(next(iter(peer.sysids))) if len(peer.sysids) == 1 else "unknown"
            self._counters(self.by_sysid, label).bad_frames += bad
        peer.last_heard_wall_s = wall_s
        return forwarded

    def _learn(self, peer: Peer, sysid: int, wall_s: float) -> None:
        previous = self.address_of.get(sysid)
        if previous is not None and previous != peer.address and previous in self.peers:
            old = self.peers[previous]
            if wall_s - old.last_heard_wall_s < SYSID_MOVE_SILENCE_S:
                self.sysid_conflicts += 1  # a live agent keeps its sysid (its frames still go through)
                return
            old.sysids.discard(sysid)
            if not old.sysids:
                del self.peers[previous]
                log.info("relay: sysid %d moved from %s:%d to %s:%d; the old address is forgotten",
                         sysid, *previous, *peer.address)
        peer.sysids.add(sysid)
        self.address_of[sysid] = peer.address
        log.info("relay: sysid %d is at %s:%d", sysid, *peer.address)

    def _schedule(self, frame: bytes, sender: Peer, sysid: int, msg_type: str, wall_s: float,
                  in_mission: bool) -> None:
        comms = self.comms
        by_sysid = self._sysid_counters.get(sysid)
        if by_sysid is None:
            by_sysid = self._sysid_counters[sysid] = self._counters(self.by_sysid, str(sysid))
        by_type = self.by_type.get(msg_type) or self._counters(self.by_type, msg_type)
        by_sysid.received += 1
        by_type.received += 1
        by_sysid.bytes += len(frame)
        by_type.bytes += len(frame)
        if in_mission:
            for counters in (by_sysid, by_type):
                counters.received_from_t0 += 1
                counters.bytes_from_t0 += len(frame)
        sent_wall_s = wall_s  # when the copies leave: the frame's arrival, or with a radio its airtime's end
        radio, sender_position = comms.radio, None
        if radio is not None:
            end_wall_s = self.channel.transmit(sysid, len(frame), wall_s,
                                               self.clock.wall_delay_s(airtime_s(radio, len(frame))))
            if end_wall_s is None:
                by_sysid.dropped_queue += 1
                by_type.dropped_queue += 1
                return
            sent_wall_s = end_wall_s
            if radio.range_m is not None:
                sender_position = self.position_m.get(sysid)
        lossy, jittered = comms.loss > 0.0, comms.jitter_s > 0.0
        # Every copy's due time, without jitter; never sooner than the sender's previous frame's.
        # Arrival times come from kernel stamps carried over to the monotonic timer, and a
        # relay preempted between its two clock reads gives one datagram an arrival too early
        # by the preemption: two frames an agent sends microseconds apart (a broadcast and its
        # HEARTBEAT) would then swap, and a signed receiver refuses the older as a replay.
        fixed_due = max(sent_wall_s + self.clock.wall_delay_s(comms.delay_s), sender.last_due_wall_s)
        sender.last_due_wall_s = fixed_due
        heap, push, sender_address = self._heap, heapq.heappush, sender.address
        for address, peer in self.peers.items():
            if address == sender_address:
                continue
            if lossy and self.rng.random() < comms.loss:
                by_sysid.dropped_loss += 1
                by_type.dropped_loss += 1
                continue
            if sender_position is not None and self._out_of_range(sender_position, peer):
                by_sysid.dropped_range += 1
                by_type.dropped_range += 1
                continue
            due = (sent_wall_s + self.clock.wall_delay_s(comms.delay_s + self.rng.uniform(0.0, comms.jitter_s))
                   if jittered else fixed_due)
            self._seq += 1
            push(heap, (due, self._seq, Delivery(due, address, frame, sysid, msg_type, by_sysid, by_type)))

    def _out_of_range(self, sender_position_m: complex, receiver: Peer) -> bool:
        """Draw whether the range loses one copy to ``receiver`` (placed by its sysids' latest
        state; False while none is known)."""
        for sysid in receiver.sysids:
            if (position := self.position_m.get(sysid)) is not None:
                p_lost = range_loss_probability_one(self.comms.radio, abs(position - sender_position_m))
                return self.rng.random() < p_lost
        return False

    @staticmethod
    def _counters(table: dict[str, Counters], key: str) -> Counters:
        counters = table.get(key)
        if counters is None:
            counters = table[key] = Counters()
        return counters

    # -- delivering -------------------------------------------------------------------------

    def next_due_wall_s(self) -> float:
        """Due time of the earliest pending copy (wall seconds), ``inf`` if none."""
        return self._heap[0][0] if self._heap else math.inf

    def pop_due(self, wall_s: float) -> list[Delivery]:
        """Every pending copy due at or before ``wall_s``, earliest first."""
        due = []
        heap = self._heap
        while heap and heap[0][0] <= wall_s:
            due.append(heapq.heappop(heap)[2])
        return due

    @property
    def pending(self) -> int:
        return len(self._heap)

    def sent(self, delivery: Delivery, sent_wall_s: float, ok: bool) -> None:
        """Account for one copy handed to the socket at ``sent_wall_s`` (``ok``) or refused."""
        peer = self.peers.get(delivery.address)
        if not ok:
            self.send_errors += 1
            if peer is not None:
                peer.send_errors += 1
            return
        (delivery.by_sysid or self.by_sysid[str(delivery.sysid)]).delivered += 1
        (delivery.by_type or self.by_type[delivery.msg_type]).delivered += 1
        if peer is not None:
            peer.delivered_to += 1
        self.delay_error.add(sent_wall_s - delivery.due_wall_s)

    # -- reporting --------------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters as plain JSON-ready data (see the module docstring)."""
        totals = Counters()
        for counters in self.by_sysid.values():
            for name, value in vars(counters).items():
                setattr(totals, name, getattr(totals, name) + value)
        radio = self.comms.radio
        return {
            "comms": {"delay_s": self.comms.delay_s, "jitter_s": self.comms.jitter_s, "loss": self.comms.loss,
                      "seed": self.comms.seed, "speedup": self.clock.speedup,
                      "radio": None if radio is None else vars(radio).copy()},
            "radio": None if self.channel is None else {
                "frames": self.channel.total.frames, "aired": self.channel.total.aired,
                "dropped_queue": self.channel.total.dropped_queue,
                # (mission seconds: the channel runs on wall seconds, airtimes divided by the speedup)
                "offered_airtime_s": round(self.channel.total.offered_airtime_s * self.clock.speedup, 6),
                "airtime_s": round(self.channel.total.airtime_s * self.clock.speedup, 6),
                "max_wait_s": round(self.channel.max_wait_s * self.clock.speedup, 6)},
            "totals": {"datagrams": self.datagrams, **vars(totals), "send_errors": self.send_errors,
                       "pending": self.pending, "sysid_conflicts": self.sysid_conflicts,
                       "foreign_frames": sum(c.received for c in self.foreign_by_sysid.values())},
            "team_sysids": None if self.team_sysids is None else sorted(self.team_sysids),
            "foreign_by_sysid": {key: {"received": c.received, "bytes": c.bytes}
                                 for key, c in sorted(self.foreign_by_sysid.items(), key=_sysid_order)},
            "input": input_summary([self.input]),
            "by_sysid": {key: vars(c).copy() for key, c in sorted(self.by_sysid.items(), key=_sysid_order)},
            "by_type": {key: {k: v for k, v in vars(c).items() if k != "bad_frames"}
                        for key, c in sorted(self.by_type.items())},
            "peers": [{"address": f"{p.address[0]}:{p.address[1]}", "sysids": sorted(p.sysids),
                       "joined_mission_s": round(p.joined_mission_s, 3),
                       "last_heard_mission_s": round(p.last_heard_mission_s, 3), "datagrams": p.datagrams,
                       "bad_frames": p.bad_frames, "delivered_to": p.delivered_to, "send_errors": p.send_errors}
                      for p in self.peers.values()],
            "delay_error_ms": self.delay_error.summary_ms(),
        }


def _sysid_order(item: tuple[str, Counters]) -> tuple[int, str]:
    key = item[0]
    return (int(key), "") if key.isdigit() else (1 << 16, key)


# -- the process ------------------------------------------------------------------------------


def listen_endpoint(text: str) -> Endpoint:
    """Parse ``--listen``: a ``udpin`` (or ``udp``) connection string."""
    endpoint = parse_connection(text)
    if endpoint.kind != "udpin":
        raise ConnectionStringError(
            f"connection string {text!r}: the relay listens on udpin:HOST:PORT, not {endpoint.kind}")
    return endpoint


def _bind(endpoint: Endpoint) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER_BYTES)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER_BYTES)
        sock.bind((endpoint.host, endpoint.port))
    except OSError as error:
        sock.close()
        reason = os.strerror(error.errno) if error.errno else str(error)
        raise ConnectionStringError(f"{endpoint}: cannot open ({reason})") from None
    return sock


def run_relay(comms: RelayComms, clock: Clock, listen: str = DEFAULT_LISTEN, taps: list[str] | None = None,
              stats_file: str | None = None, duration_s: float | None = None, stop: StopFlag | None = None,
              timer: Callable[[], float] = time.monotonic, realtime: Callable[[], float] = time.time,
              spin_s: float = SPIN_S, kernel_stamps: bool = True, rt_priority: int = 0,
              spin_busy_s: float = SPIN_BUSY_S, team_sysids: Collection[int] | None = None) -> dict:
    """Relay until ``stop.stopped`` (or mission time passes ``duration_s``); return the stats.

    ``timer`` is the monotonic wall timer (seconds) that deliveries are scheduled on, and
    ``realtime`` the clock of the kernel's receive stamps (``vehicle_agent.links.DatagramReader``);
    ``clock`` converts mission delays to wall delays and stamps mission times.  ``rt_priority``
    > 0 asks for SCHED_FIFO at that priority (:func:`set_realtime_priority`); ``team_sysids``
    the systems it carries (:class:`RelayCore`).  Raises
    :class:`ConnectionStringError` for a bad ``listen``/``taps`` string or a busy port and
    :class:`MissionError` for an unwritable ``stats_file``.
    """
    endpoint = listen_endpoint(listen)
    sock = _bind(endpoint)
    tap_links: list[UdpLink] = []

    def close_all() -> None:
        sock.close()
        for link in tap_links:
            link.close()

    try:
        for text in taps or ():
            tap_links.append(open_link(text))
    except ConnectionStringError:
        close_all()
        raise
    core = RelayCore(comms, clock, team_sysids=team_sysids)
    receiver = DatagramReader(sock, timer, realtime, kernel_stamps=kernel_stamps)
    realtime_priority = rt_priority if rt_priority > 0 and set_realtime_priority(rt_priority, "relay") else 0
    start_wall_s = timer()

    host, port = sock.getsockname()
    listening = f"udpin:{host}:{port}"

    def snapshot(running: bool) -> dict:
        stats = {"relay": {"listen": listening, "pid": os.getpid(), "running": running,
                           "mission_time_s": round(clock.now_s(), 3), "uptime_s": round(timer() - start_wall_s, 3),
                           "kernel_stamps": receiver.kernel_stamps, "rt_priority": realtime_priority},
                 **core.stats()}
        core.input.kernel_drops = receiver.kernel_drops
        stats["input"]["kernel_drops"] = receiver.kernel_drops
        stats["taps"] = {str(link.endpoint): {"messages_out": link.stats.messages_out,
                                              "send_errors": link.stats.send_errors} for link in tap_links}
        stats["totals"]["tapped"] = sum(link.stats.messages_out for link in tap_links)
        stats["totals"]["tap_send_errors"] = sum(link.stats.send_errors for link in tap_links)
        return stats

    with ProcessLoop("relay", lambda: snapshot(True), clock=clock, stats_file=stats_file, stop=stop,
                     duration_s=duration_s, close=close_all, final_counters=lambda: snapshot(False), timer=timer,
                     log=log, exit_line=False) as loop:
        log.info("relay on %s: delay %g s + U(0, %g s), loss %g, seed %d, speedup %g (wall delay %.6f s), taps: %s, "
                 "kernel receive stamps %s, %s", endpoint, comms.delay_s, comms.jitter_s, comms.loss, comms.seed,
                 clock.speedup, clock.wall_delay_s(comms.delay_s),
                 ", ".join(str(link.endpoint) for link in tap_links) or "none", "on" if receiver.kernel_stamps else "off",
                 f"SCHED_FIFO {realtime_priority}" if realtime_priority else "normal scheduling")
        if comms.radio is not None:
            radio = comms.radio
            log.info("relay: radio channel %g bit/s, %g bytes of overhead a frame, %d-byte buffers, range %s",
                     radio.air_rate_bps, radio.frame_overhead_bytes, radio.queue_bytes,
                     "unlimited" if radio.range_m is None else
                     f"{radio.range_m:g} m (n {radio.path_loss_exponent:g}, shadowing {radio.shadowing_db:g} dB)")

        stats_out = loop.stats
        listen_fd = sock.fileno()
        fds = [listen_fd] + [link.fileno() for link in tap_links]
        tap_fds = {link.fileno(): link for link in tap_links}
        sendto = sock.sendto
        spin = spin_s
        window_start_s, asleep_s = timer(), 0.0  # the current busy-or-idle window; time slept in it

        while True:
            now = timer()
            if core.next_due_wall_s() <= now:
                for delivery in core.pop_due(now):
                    sent_at = timer()
                    try:
                        sendto(delivery.data, delivery.address)
                        core.sent(delivery, sent_at, True)
                    except OSError:  # EAGAIN/ENOBUFS (full), ECONNREFUSED, EPERM...: count, go on
                        core.sent(delivery, sent_at, False)
                now = timer()
            if not loop.running():
                break
            if stats_out.due() and (core.next_due_wall_s() - now > STATS_QUIET_S
                                    or now >= stats_out.next_s + STATS_MAX_DEFER_S):
                loop.write_stats()
                now = timer()
            if now - window_start_s >= BUSY_WINDOW_S:  # busy or idle: the spin for the next window
                asleep_share = asleep_s / (now - window_start_s)
                if asleep_share < BUSY_ASLEEP_SHARE:
                    spin = spin_busy_s
                elif asleep_share > IDLE_ASLEEP_SHARE:
                    spin = spin_s
                window_start_s, asleep_s = now, 0.0
            wait_s = min(core.next_due_wall_s() - now - spin, MAX_WAIT_S)
            if stats_out.path and stats_out.next_s > now:  # (an overdue, deferred rewrite waits for a gap)
                wait_s = min(wait_s, stats_out.next_s - now)
            if wait_s > 0.0:
                readable, _, _ = select.select(fds, [], [], wait_s)
                asleep_s += timer() - now
            else:
                readable, _, _ = select.select(fds, [], [], 0.0)
            for fd in readable:
                if fd != listen_fd:
                    tap_fds[fd].receive()  # a udpin tap learns where to send; content dropped
                    continue
                for _ in range(MAX_READS_PER_ROUND):
                    if (datagram := receiver.read()) is None:
                        break
                    data, sender, arrival = datagram
                    frames = core.receive(data, sender, arrival)
                    for link in tap_links:
                        for frame in frames:
                            try:
                                link.send_bytes(frame)  # counts its own sends and send errors
                            except OSError:
                                link.stats.send_errors += 1
                    if core.next_due_wall_s() <= timer():
                        break  # deliveries first; the rest keep their kernel arrival stamps
    return loop.final


