"""Deterministic MAVLink fuzz datagrams for the reliability tests (``tests/reliability``).

A corpus is built from a seed and a list of *templates*: valid messages whose values are absurd
for the process they are aimed at (NaN, infinities, 1e30, a position a continent away, a stamp
from the future, a sysid outside the mission, a command for another system).  Templates are
packed once; every datagram of the corpus is then one of these categories, made from them or
from a seeded noise buffer with byte operations only (no packing per datagram), so 100 000
datagrams take well under a second:

==============  ================================================================  =============
category        datagram                                                          a receiver
==============  ================================================================  =============
``random``      1-280 bytes of noise                                              drops it
``truncated``   a template frame cut short                                        drops it
``oversized``   2049-9000 bytes of noise (one in ten up to 65 000)                drops it
``bitflip``     a template frame with one bit flipped after the magic byte        drops it
``unknown_id``  a well-framed MAVLink 1 or 2 frame of a message id outside        drops it
                ``common.xml`` (its CRC cannot be checked)
``mavlink1``    a template packed as MAVLink 1 (ids < 256)                        decodes it
``absurd``      a template packed as MAVLink 2                                    decodes it
==============  ================================================================  =============

"Drops it": the datagram yields no message (``LinkStats.datagrams_unusable``); noise can contain
a valid frame by chance (a CRC-16 matches one time in 65 536), so counts are checked with a
small tolerance.  The template builders below say what each receiver must do with what it
decodes (ignore or reject, never use).
"""

from __future__ import annotations

import math
import random
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.links.stats import LinkStats
from vehicle_agent.links.codec import MAX_PARSED_DATAGRAM_BYTES, FrameDecoder
from vehicle_agent.state_codec import AGENT_COMPONENT_ID, NAN_COVARIANCE

#: Values no state or command may hold.
ABSURD = (math.nan, math.inf, -math.inf, 1e30, -1e30)
#: Five thousand kilometres: a continent away from any mission home.
CONTINENT_M = 5.0e6
#: Degrees of latitude a continent away.
CONTINENT_DEG = 45.0
#: System ids outside any mission (vehicles 1..N, target 200, ground station 255 is a sender).
FOREIGN_SYSIDS = (0, 77, 250)
UNUSABLE = ("random", "truncated", "oversized", "bitflip", "unknown_id")
DECODABLE = ("mavlink1", "absurd")
CATEGORIES = UNUSABLE + DECODABLE
DEFAULT_WEIGHTS = {"random": 0.15, "truncated": 0.12, "oversized": 0.03, "bitflip": 0.15, "unknown_id": 0.10,
                   "mavlink1": 0.10, "absurd": 0.35}
NOISE_BYTES = 1 << 20
MAX_RANDOM_BYTES = 280
OVERSIZED_BYTES = (MAX_PARSED_DATAGRAM_BYTES + 1, 9000)
HUGE_BYTES = 65_000
GCS = (255, 190)


@dataclass(frozen=True)
class Template:
    """One message and the (sysid, compid) it is sent under."""

    message: object
    sysid: int
    compid: int

    def pack(self, seq: int, mavlink1: bool = False) -> bytes:
        mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        mav.seq = seq
        return bytes(self.message.pack(mav, force_mavlink1=mavlink1))


@dataclass
class Corpus:
    """``datagrams[i]`` is of category ``categories[i]``."""

    datagrams: list = field(default_factory=list)
    categories: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.datagrams)

    def counts(self) -> dict[str, int]:
        return dict(Counter(self.categories))

    def count_of(self, categories: Iterable[str]) -> int:
        wanted = set(categories)
        return sum(1 for c in self.categories if c in wanted)


def build_corpus(templates: Sequence[Template], count: int, seed: int,
                 weights: dict[str, float] | None = None) -> Corpus:
    """``count`` fuzz datagrams from ``templates``, the same for the same seed."""
    rng = random.Random(seed)
    weights = weights or DEFAULT_WEIGHTS
    v2 = [t.pack(rng.randrange(256)) for t in templates]
    v1 = [t.pack(rng.randrange(256), mavlink1=True) for t in templates if t.message.id < 256]
    valid = v2 + v1
    noise = rng.randbytes(NOISE_BYTES)
    noise_view = memoryview(noise)
    unknown_v2 = [i for i in range(256, 1 << 16) if i not in mavlink2.mavlink_map]
    unknown_v1 = [i for i in range(256) if i not in mavlink2.mavlink_map]
    names = list(weights)
    chosen = rng.choices(names, weights=[weights[n] for n in names], k=count)
    corpus = Corpus(categories=chosen)
    out = corpus.datagrams
    for category in chosen:
        if category == "random":
            n = rng.randint(1, MAX_RANDOM_BYTES)
            start = rng.randrange(NOISE_BYTES - n)
            out.append(noise[start:start + n])
        elif category == "truncated":
            frame = rng.choice(valid)
            out.append(frame[:rng.randrange(1, len(frame))])
        elif category == "oversized":
            n = rng.randint(*OVERSIZED_BYTES) if rng.random() < 0.9 else rng.randint(OVERSIZED_BYTES[1], HUGE_BYTES)
            start = rng.randrange(NOISE_BYTES - n)
            out.append(noise_view[start:start + n])
        elif category == "bitflip":
            frame = bytearray(rng.choice(valid))
            frame[rng.randrange(1, len(frame))] ^= 1 << rng.randrange(8)
            out.append(bytes(frame))
        elif category == "unknown_id":
            out.append(_unknown_frame(rng, unknown_v1, unknown_v2, noise))
        elif category == "mavlink1":
            out.append(rng.choice(v1))
        else:
            out.append(rng.choice(v2))
    return corpus


def _unknown_frame(rng: random.Random, unknown_v1: list[int], unknown_v2: list[int], noise: bytes) -> bytes:
    """A well-framed frame of an unknown message id, random payload and CRC."""
    length = rng.randint(0, 40)
    start = rng.randrange(NOISE_BYTES - length - 2)
    payload_crc = noise[start:start + length + 2]
    sysid, compid, seq = rng.randrange(256), rng.randrange(256), rng.randrange(256)
    if rng.random() < 0.5:
        header = bytes([mavlink2.PROTOCOL_MARKER_V1, length, seq, sysid, compid, rng.choice(unknown_v1)])
    else:
        msg_id = rng.choice(unknown_v2)
        header = bytes([mavlink2.PROTOCOL_MARKER_V2, length, 0, 0, seq, sysid, compid]) + msg_id.to_bytes(3, "little")
    return header + payload_crc


# -- templates: what each process must ignore or reject ----------------------------------------


def foreign_templates() -> list[Template]:
    """Valid traffic from systems outside the mission: ignored by everyone (the relay forwards it)."""
    out = []
    for sysid in FOREIGN_SYSIDS:
        out.append(Template(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                               0, 0, 0, 3), sysid, 1))
        out.append(Template(mavlink2.MAVLink_system_time_message(2 ** 63, 0xFFFFFFFF), sysid, 1))
        out.append(Template(mavlink2.MAVLink_statustext_message(mavlink2.MAV_SEVERITY_CRITICAL, b"fuzz"), sysid, 1))
    return out


def marker() -> bytes:
    """A valid HEARTBEAT from a stranger (sysid 77): every process ignores it, the relay forwards it."""
    return Template(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
                    77, 1).pack(0)


def vehicle_templates(sysid: int) -> list[Template]:
    """Commands, parameters and setpoints for vehicle ``sysid`` that it must refuse, and messages
    for other systems it must ignore."""
    cmd = mavlink2.MAVLink_command_long_message
    out = []

    def add(message, source=GCS):
        out.append(Template(message, *source))

    commands = (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE,
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL,
                mavlink2.MAV_CMD_REQUEST_MESSAGE)
    for value in ABSURD:
        for command in commands:
            add(cmd(sysid, 1, command, 0, value, 0, 0, 0, 0, 0, 0))
            add(mavlink2.MAVLink_command_int_message(sysid, 1, 0, command, 0, 0, value, 0, 0, 0, 0, 0, 0))
        add(cmd(sysid, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink2.MAVLINK_MSG_ID_ATTITUDE, value, 0, 0, 0, 0, 0))
        for name in (b"SIM_SPEED", b"SIM_TAU", b"SIM_TURN_MAX", b"COM_OF_LOSS_T", b"NAV_LOITER_RAD"):
            add(mavlink2.MAVLink_param_set_message(sysid, 1, name, value, mavlink2.MAV_PARAM_TYPE_REAL32))
        add(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, 1479, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, value))  # yaw rate
        add(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, value, 0.0, 0, 0, 0, 0, 0, 0))  # velocity
        add(mavlink2.MAVLink_set_attitude_target_message(
            0, sysid, 1, mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0, 0, 0], 0, 0, value, 0.5))
    for q in ([math.nan, 0, 0, 0], [math.inf, 0, 0, 0], [0, 0, 0, 0], [1e30, -1e30, 1e30, -1e30]):
        add(mavlink2.MAVLink_set_attitude_target_message(0, sysid, 1, 0, q, 0, 0, 0, 0.5))
    add(mavlink2.MAVLink_set_position_target_local_ned_message(  # a position setpoint a continent away
        0, sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, 3576, CONTINENT_M, CONTINENT_M, -50, 0, 0, 0, 0, 0, 0, 0, 0))
    add(mavlink2.MAVLink_param_set_message(sysid, 1, b"SIM_RATE_HZ", 200.0, mavlink2.MAV_PARAM_TYPE_REAL32))  # read-only
    add(mavlink2.MAVLink_param_set_message(sysid, 1, b"NO_SUCH_PARAM", 1.0, mavlink2.MAV_PARAM_TYPE_REAL32))
    add(mavlink2.MAVLink_param_request_read_message(sysid, 1, b"NO_SUCH_PARAM", -1))
    add(mavlink2.MAVLink_param_request_read_message(sysid, 1, b"", 30000))
    add(mavlink2.MAVLink_set_mode_message(sysid, 1, 0xEE << 16))
    add(cmd(sysid, 1, 31999, 0, 1, 2, 3, 4, 5, 6, 7))  # unsupported command
    for other in FOREIGN_SYSIDS[1:]:  # perfectly valid commands, for someone else
        add(cmd(other, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0))
        add(mavlink2.MAVLink_param_set_message(other, 1, b"SIM_SPEED", 5.0, mavlink2.MAV_PARAM_TYPE_REAL32))
    return out + foreign_templates()


def autopilot_templates(sysid: int, home_lat_deg: float, home_lon_deg: float, epoch_unix_s: float) -> list[Template]:
    """What agent ``sysid`` must refuse from its autopilot link: fixes a continent away or from
    the future, non-finite attitudes, clocks far off; and others' telemetry, which it ignores."""
    home = (int(round(home_lat_deg * 1e7)), int(round(home_lon_deg * 1e7)))
    gpi = mavlink2.MAVLink_global_position_int_message
    out = [
        Template(gpi(1000, home[0] + int(CONTINENT_DEG * 1e7), home[1], 0, 50_000, 0, 0, 0, 0), sysid, 1),
        Template(gpi(1000, 0x7FFFFFFF, -0x80000000, 0, 50_000, 0, 0, 0, 0), sysid, 1),
        Template(gpi(0xFFFFFFFF, home[0], home[1], 0, 50_000, 0, 0, 0, 0), sysid, 1),  # from the future
        Template(gpi(1000, home[0], home[1], 0, 50_000, 0, 0, 0, 0), 77, 1),  # someone else's
        Template(gpi(1000, home[0], home[1], 0, 50_000, 0, 0, 0, 0), sysid, 50),  # another component
        Template(mavlink2.MAVLink_system_time_message(int((epoch_unix_s + 1e9) * 1e6), 1000), sysid, 1),
        Template(mavlink2.MAVLink_system_time_message(int((epoch_unix_s - 1e6) * 1e6), 1000), sysid, 1),
        Template(mavlink2.MAVLink_system_time_message(0, 1000), sysid, 1),
        Template(mavlink2.MAVLink_command_ack_message(31999, 0, 0, 0, 0, 0), sysid, 1),
    ]
    for value in ABSURD:
        out.append(Template(mavlink2.MAVLink_attitude_message(1000, 0, 0, 0.0, 0, 0, value), sysid, 1))
    for value in (math.nan, math.inf):
        out.append(Template(mavlink2.MAVLink_attitude_message(1000, 0, 0, value, 0, 0, 0.1), sysid, 1))
    return out + foreign_templates()


def odometry_templates(peer_sysids: Sequence[int], epoch_unix_s: float) -> list[Template]:
    """Peer states an agent must refuse: each valid but for one absurd field (the others are a
    plausible state stamped at mission time 0.5 s, newer than the mission's seeds, so that a missing
    check would show in a neighbour table); plus a state from a sysid outside the mission
    and states it ignores (another component, not ODOMETRY)."""

    def odometry(x=1.0, y=2.0, speed=1.0, yaw_rate=0.1, q=(1.0, 0.0, 0.0, 0.0), stamp_s=0.5,
                 frame=mavlink2.MAV_FRAME_LOCAL_NED):
        return mavlink2.MAVLink_odometry_message(
            int(round((epoch_unix_s + stamp_s) * 1e6)), frame, mavlink2.MAV_FRAME_BODY_FRD, x, y, -50.0, list(q),
            speed, 0.0, 0.0, 0.0, 0.0, yaw_rate, NAN_COVARIANCE, NAN_COVARIANCE, 0,
            mavlink2.MAV_ESTIMATOR_TYPE_GPS, 100)

    variants = [odometry(x=value) for value in ABSURD] + [odometry(yaw_rate=value) for value in ABSURD] + [
        odometry(y=math.nan), odometry(x=CONTINENT_M, y=-CONTINENT_M), odometry(speed=1e30), odometry(speed=-1.0),
        odometry(speed=math.nan), odometry(q=(math.nan, 0, 0, 0)), odometry(q=(0, 0, 0, 0)),
        odometry(stamp_s=1e7), odometry(stamp_s=-epoch_unix_s), odometry(frame=mavlink2.MAV_FRAME_GLOBAL)]
    out = [Template(m, k, AGENT_COMPONENT_ID) for k in peer_sysids for m in variants]
    out += [Template(odometry(), sysid, AGENT_COMPONENT_ID) for sysid in FOREIGN_SYSIDS]
    out += [Template(odometry(), k, 1) for k in peer_sysids]
    return out + foreign_templates()


def follow_target_templates(home_lat_deg: float, home_lon_deg: float, target_sysid: int = 200) -> list[Template]:
    """Target samples an agent must refuse (a continent away, impossible coordinates, non-finite
    or absurd velocity, from the future, without position)."""
    lat, lon = int(round(home_lat_deg * 1e7)), int(round(home_lon_deg * 1e7))
    nan3, zero3 = [math.nan] * 3, [0.0, 0.0, 0.0]

    def sample(stamp_ms=0, caps=0b011, lat_e7=lat, lon_e7=lon, vel=(0.3, 0.0, 0.0)):
        return mavlink2.MAVLink_follow_target_message(stamp_ms, caps, lat_e7, lon_e7, 0.0, list(vel), zero3,
                                                      [1.0, 0, 0, 0], nan3, nan3, 0)

    variants = [sample(lat_e7=lat + int(CONTINENT_DEG * 1e7)), sample(lat_e7=91 * 10 ** 7),
                sample(lon_e7=-181 * 10 ** 7), sample(stamp_ms=10 ** 15), sample(caps=0)]
    variants += [sample(vel=(value, 0.0, 0.0)) for value in ABSURD]
    return [Template(m, target_sysid, 1) for m in variants] + foreign_templates()


# -- the reference receiver ----------------------------------------------------------------------


class PymavlinkDatagrams(FrameDecoder):
    """The reference receiver: each datagram through pymavlink's own parser (``parse_buffer``,
    robust parsing, a fresh buffer each: the stream path, ``FrameDecoder.decode``), counted as the
    project counts: what every process did before ``vehicle_agent.links.codec``'s framer, which
    must give the same (``tests/vehicle_agent/test_mavlink_codec.py``; ``bench/relay_flood.py``
    times both)."""

    def decode_datagram(self, data: bytes, stats: LinkStats) -> list:
        stats.datagrams_in += 1
        stats.bytes_in += len(data)
        if len(data) > MAX_PARSED_DATAGRAM_BYTES:
            stats.oversized += 1
            stats.datagrams_unusable += 1
            return []
        messages = self.decode(data, stats)
        parser = self._mav
        if parser.buf_len() > 0:
            stats.bad("truncated")
        if not messages:
            stats.datagrams_unusable += 1
        parser.buf, parser.buf_index, parser.expected_length = bytearray(), 0, mavlink2.HEADER_LEN_V1 + 2
        return messages
