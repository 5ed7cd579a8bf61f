"""MAVLink links: connection strings parsed in one place, one small driver per transport.

Connection strings are pymavlink's:

    udpin:HOST:PORT    listen on HOST:PORT; reply to whoever sent the latest packet
    udp:HOST:PORT      same as udpin (pymavlink's meaning)
    udpout:HOST:PORT   send to HOST:PORT from an ephemeral port; accept replies there
    tcp:HOST:PORT      connect to a TCP server (e.g. ArduPilot SITL's 5760); reconnects
    /dev/ttyACM0[,BAUD] or serial:/dev/ttyACM0[:BAUD]   a serial device (default 57600 baud),
                       raw 8N1; reopened if it goes away (a USB autopilot rebooting)

What goes over the wire is MAVLink 2 (pymavlink's ``v20.common`` dialect defines the messages,
their layouts and CRCs; MAVLink 1 frames are decoded too, and counted).  Unsigned MAVLink 2 frames
are packed, and datagrams made only of them decoded, by lean paths that give pymavlink's bytes
and message objects (:func:`pack_plain_v2`, :func:`decode_plain_v2`); every other frame, and
every datagram with anything else in it, goes through pymavlink's own packer and parser.  UDP datagrams are decoded one by one:
a corrupt or truncated datagram is counted (``stats.bad_frames``, by reason) and dropped, and
never desynchronises the next one.  Frames of message ids outside the dialect are bad frames
too (``unknown_id``: their CRC cannot be checked, so random bytes would pass as frames), except
for a decoder asked to keep them (the logger's tlog).  A datagram longer than
``MAX_PARSED_DATAGRAM_BYTES`` is counted ``oversized`` and dropped unparsed.

TCP and serial are byte streams: the decoder resynchronises on the next frame start.  A stream
link that drops (the TCP peer closes, the serial device vanishes) counts it in
``stats.disconnects``, keeps its file descriptor number (callers may ``select`` on it
throughout: while down it is an idle pipe) and retries every ``RETRY_S``; what is sent while it
is down is counted in ``send_errors`` and dropped.

Reading is bounded: one ``receive()`` handles at most ``MAX_DATAGRAMS_PER_READ`` datagrams or
``READ_BUDGET_S`` of wall time, whichever comes first, and leaves the rest queued, so that a
flood cannot starve the caller's loop.  What overflows the kernel's receive queue is counted by
the kernel (SO_RXQ_OVFL, Linux) and reported as ``stats.kernel_drops``.

What the process does with each decoded message is its own business, but it says so in the
link's counters (``LinkStats.count``): ``used``, ``ignored`` (not for it, or a kind it does not
use) or ``rejected`` (a kind it uses, with values it refuses: NaN, out of range, from the
future, from an unknown system), each by reason; so ``used + ignored + rejected ==
messages_in`` on every link whose messages a process classifies.  Each link keeps its own
counters (``LinkStats``).  No module-level state, no environment variables.

Signing (``vehicle_agent.signing``): a link opened with a ``SigningKey`` decodes only frames
signed with it and newer than the last of their stream; every other frame is a decoded message
that the decoder itself counts as ``rejected`` (``unsigned``, ``bad_signature``, ``replay``) and
never hands over, so nothing downstream can forget to check.  A :class:`MavlinkEncoder` with a
key signs every frame it packs.
"""

from __future__ import annotations

import errno
import operator
import os
import re
import select
import socket
import struct
import sys
import termios
import time
from dataclasses import dataclass, field
from typing import Iterable, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.signing import SigningKey, SigningMAVLink, signature_reason

DEFAULT_BAUD = 57600
MAX_DATAGRAM = 65535
#: Longest datagram parsed: 7 maximal MAVLink 2 frames, more than an MTU.  Longer ones are
#: counted ``oversized`` and dropped unparsed (parsing 64 KiB of noise takes ~15 ms).
MAX_PARSED_DATAGRAM_BYTES = 2048
#: One ``receive()`` reads at most this many datagrams ...
MAX_DATAGRAMS_PER_READ = 256
#: ... or for at most this long (wall seconds), whichever comes first.
READ_BUDGET_S = 0.002
#: udpin: a live remote (heard within this many wall seconds) is not replaced by a new sender.
REMOTE_HOLD_S = 2.0
#: Receive queue per UDP link (the kernel caps it at net.core.rmem_max unless we may force it).
RECEIVE_BUFFER_BYTES = 8 << 20
#: A stream link that is down tries again this often (wall seconds).
RETRY_S = 1.0
#: Bytes a stream link queues while the peer is slow to read; beyond, whole writes are dropped.
STREAM_OUT_LIMIT_BYTES = 64 << 10
_LINUX = sys.platform.startswith("linux")
#: SO_TIMESTAMPNS (Linux): the kernel stamps each datagram's arrival (CLOCK_REALTIME, timespec).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if _LINUX else None)
#: SO_RXQ_OVFL (Linux): each datagram carries the socket's count of datagrams dropped so far.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if _LINUX else None)
ANCILLARY_BYTES = 256
#: pymavlink's bad-data reasons (by prefix) -> our bad-frame reasons.
_BAD_REASONS = (("Bad prefix", "prefix"), ("invalid MAVLink prefix", "prefix"), ("invalid MAVLink CRC", "crc"),
                ("invalid incompat_flags", "incompat_flags"), ("invalid MAVLink message length", "length"))


class ConnectionStringError(ValueError):
    """A connection string that no driver accepts; the message is one line."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    kind: str  # "udpin" | "udpout" | "tcp" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_HOST_PORT = re.compile(r"^(?P<host>[^:\s]*):(?P<port>\d{1,5})$")


def parse_connection(text: str) -> Endpoint:
    """Parse a pymavlink-style connection string, or raise :class:`ConnectionStringError`."""
    original = text
    text = text.strip()
    if text.startswith("serial:"):
        rest = text[len("serial:"):]
        device, _, baud = rest.rpartition(":") if ":" in rest else (rest, "", "")
        return _serial(device, baud, original)
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud = text.partition(",")
        return _serial(device, baud, original)
    kind, sep, rest = text.partition(":")
    if not sep:
        raise ConnectionStringError(
            f"connection string {original!r} has no transport; use udpin:HOST:PORT, udpout:HOST:PORT, "
            "tcp:HOST:PORT or a serial device such as /dev/ttyACM0,57600"
        )
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("udpin", "udpout", "tcp"):
        raise ConnectionStringError(
            f"connection string {original!r}: unknown transport {kind!r} (expected udpin, udpout, udp, tcp or a serial device)"
        )
    match = _HOST_PORT.match(rest)
    if not match:
        raise ConnectionStringError(f"connection string {original!r}: expected {kind}:HOST:PORT")
    port = int(match["port"])
    if not 0 < port < 65536:
        raise ConnectionStringError(f"connection string {original!r}: port {port} is out of range 1-65535")
    host = match["host"] or ("0.0.0.0" if kind == "udpin" else "127.0.0.1")
    if kind != "udpin" and host == "0.0.0.0":
        raise ConnectionStringError(f"connection string {original!r}: {kind} needs a destination host, not 0.0.0.0")
    return Endpoint(kind=kind, host=host, port=port)


def _serial(device: str, baud: str, original: str) -> Endpoint:
    if not device:
        raise ConnectionStringError(f"connection string {original!r}: no serial device")
    if baud and not baud.isdigit():
        raise ConnectionStringError(f"connection string {original!r}: baud rate {baud!r} is not a number")
    return Endpoint(kind="serial", device=device, baud=int(baud) if baud else DEFAULT_BAUD)


@dataclass(frozen=True)
class Verdict:
    """What a process did with one decoded message: ``kind`` is ``used``, ``ignored`` (not for
    it, or a kind it does not use) or ``rejected`` (a kind it uses, with values it refuses);
    ``reason`` names the counter (``other_target``, ``non_finite``, ``from_the_future``, ...)."""

    kind: str
    reason: str = ""


USED = Verdict("used")


def ignored(reason: str) -> Verdict:
    return Verdict("ignored", reason)


def rejected(reason: str) -> Verdict:
    return Verdict("rejected", reason)


@dataclass
class LinkStats:
    """Counters of one link.

    Datagrams: ``datagrams_in`` = those yielding at least one message + ``datagrams_unusable``
    (only bad bytes or frames refused for their signature, or ``oversized``: too long to parse); ``kernel_drops`` never reached us (the
    receive queue was full).  Frames: ``messages_in`` decoded (``mavlink1_in`` of them MAVLink 1;
    on a signing link those refused for their signature too, counted ``rejected``) and
    ``bad_frames`` undecodable byte runs (``bad_by_reason``: prefix, crc, length, truncated,
    unknown_id, incompat_flags, payload), dropped.  Messages: ``used + ignored +
    rejected`` as the process counted them (``LinkStats.count``), with reasons.  ``other_senders``
    (udpin): datagrams from a sender other than the live remote, which kept its place."""

    datagrams_in: int = 0
    bytes_in: int = 0
    datagrams_unusable: int = 0
    oversized: int = 0
    kernel_drops: int = 0
    other_senders: int = 0
    messages_in: int = 0
    mavlink1_in: int = 0
    bad_frames: int = 0
    used: int = 0
    ignored: int = 0
    rejected: int = 0
    messages_out: int = 0  # frames sent
    datagrams_out: int = 0  # sends (datagrams, or stream writes), each one or more frames (``send_frames``)
    send_errors: int = 0
    connects: int = 0  # stream links: times (re)connected
    disconnects: int = 0  # stream links: times the connection or device went away
    bad_by_reason: dict[str, int] = field(default_factory=dict)
    ignored_by_reason: dict[str, int] = field(default_factory=dict)
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    by_type_in: dict[str, int] = field(default_factory=dict)

    def count(self, verdict: Verdict) -> None:
        """Count what the process did with one decoded message."""
        if verdict.kind == "used":
            self.used += 1
            return
        table = self.ignored_by_reason if verdict.kind == "ignored" else self.rejected_by_reason
        if verdict.kind == "ignored":
            self.ignored += 1
        else:
            self.rejected += 1
        table[verdict.reason] = table.get(verdict.reason, 0) + 1

    def bad(self, reason: str) -> None:
        """Count one undecodable byte run."""
        self.bad_frames += 1
        self.bad_by_reason[reason] = self.bad_by_reason.get(reason, 0) + 1

    def totals(self) -> dict:
        """The counters without the per-type breakdown (what processes log on exit)."""
        return {k: (dict(v) if isinstance(v, dict) else v) for k, v in vars(self).items() if k != "by_type_in"}


#: The receiving side of ``LinkStats`` (what ``input_summary`` adds up).
INPUT_COUNTERS = ("datagrams_in", "datagrams_unusable", "oversized", "kernel_drops", "other_senders", "messages_in",
                  "mavlink1_in", "bad_frames", "used", "ignored", "rejected")
INPUT_REASONS = ("bad_by_reason", "ignored_by_reason", "rejected_by_reason")


def input_summary(all_stats: Iterable[LinkStats]) -> dict:
    """What a process received on all its links and did with it: the ``INPUT_COUNTERS`` summed,
    the reason tables merged (the ``input`` entry of every process's stats)."""
    summary: dict = {name: 0 for name in INPUT_COUNTERS}
    summary.update({name: {} for name in INPUT_REASONS})
    for stats in all_stats:
        for name in INPUT_COUNTERS:
            summary[name] += getattr(stats, name)
        for name in INPUT_REASONS:
            merged = summary[name]
            for reason, n in getattr(stats, name).items():
                merged[reason] = merged.get(reason, 0) + n
    return summary


def enable_receive_metadata(sock: socket.socket, kernel_stamps: bool = True) -> tuple[bool, bool]:
    """Ask the kernel to attach, to each datagram, its receive stamp (SO_TIMESTAMPNS, if
    ``kernel_stamps``) and the socket's drop count (SO_RXQ_OVFL); ``(stamps, drops)`` granted."""
    granted = []
    for option, wanted in ((SO_TIMESTAMPNS, kernel_stamps), (SO_RXQ_OVFL, True)):
        ok = False
        if wanted and option is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, option, 1)
                ok = True
            except OSError:
                pass
        granted.append(ok)
    return granted[0], granted[1]


def receive_metadata(ancillary) -> tuple[float | None, int | None]:
    """``(kernel receive stamp in UNIX s, cumulative kernel drop count)`` from ``recvmsg``'s
    ancillary data (None for what is not there)."""
    stamp_s = drops = None
    for level, kind, payload in ancillary:
        if level != socket.SOL_SOCKET:
            continue
        if kind == SO_TIMESTAMPNS and len(payload) >= 16:
            seconds, nanoseconds = struct.unpack("qq", payload[:16])
            stamp_s = seconds + nanoseconds * 1e-9
        elif kind == SO_RXQ_OVFL and len(payload) >= 4:
            drops = struct.unpack("I", payload[:4])[0]
    return stamp_s, drops


#: MAVLink 2 framing: magic, header (10 bytes with the magic), checksum (2 bytes).
_V2_HEADER_BYTES = 10
_V2_CHECKSUM_BYTES = 2
_V2_MIN_FRAME_BYTES = _V2_HEADER_BYTES + _V2_CHECKSUM_BYTES
#: CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``(data, initial crc)``: fastcrc's C function,
#: which pymavlink uses when it is installed, else pymavlink's own (slow, pure Python) one.
_mcrf4xx = mavlink2.mcrf4xx if mavlink2.mcrf4xx is not None else \
    (lambda data, crc: _x25crc_from(data, crc))


def _x25crc_from(data, crc: int) -> int:
    accumulator = mavlink2.x25crc()
    accumulator.crc = crc
    accumulator.accumulate(bytes(data))
    return accumulator.crc


@dataclass(frozen=True)
class _PayloadLayout:
    """How pymavlink lays out one message type's payload: its class, ``crc_extra`` (as one
    byte), its unpacker and, per constructor argument in order, ``(index into the unpacked
    tuple, element count)`` (count 1: a scalar or a char array, unpacked as one bytes item).
    For a type without char arrays, whose constructor only stores its arguments, ``names`` (the
    arguments') and ``constants`` (what ``MAVLink_message.__init__`` and the class's constructor
    set besides them) let the decoder fill the message's attributes in one go; None otherwise."""

    message_class: type
    crc_extra: bytes
    unpacker: struct.Struct
    fields: tuple[tuple[int, int], ...]
    names: tuple[str, ...] | None
    constants: dict | None
    #: A type of scalars only (no arrays, no chars): its fields in wire order, which is the order
    #: of the unpacked values (then no per-field work at all); None otherwise.
    wire_names: tuple[str, ...] | None


_LAYOUTS: dict[int, _PayloadLayout | None] = {}


def _layout(msgid: int) -> _PayloadLayout | None:
    """The payload layout of ``msgid`` (cached; None: not in the dialect)."""
    try:
        return _LAYOUTS[msgid]
    except KeyError:
        pass
    message_class = mavlink2.mavlink_map.get(msgid)
    layout = None
    if message_class is not None:
        lengths = message_class.lengths
        fields = tuple((sum(lengths[:order]), lengths[order]) for order in message_class.orders)
        plain = "s" not in message_class.unpacker.format
        constants = {"_fieldnames": message_class.fieldnames, "_type": message_class.msgname, "_signed": False,
                     "_link_id": None, "_instances": None, "_instance_field": message_class.instance_field,
                     "_instance_offset": message_class.instance_offset} if plain else None
        scalars = plain and not any(message_class.array_lengths)
        layout = _PayloadLayout(message_class, bytes([message_class.crc_extra]), message_class.unpacker, fields,
                                tuple(message_class.fieldnames) if plain else None, constants,
                                tuple(message_class.ordered_fieldnames) if scalars else None)
    _LAYOUTS[msgid] = layout
    return layout


def decode_plain_v2(data: bytes) -> list | None:
    """The messages of a datagram made only of unsigned MAVLink 2 frames of message ids in the
    dialect, each whole and with a valid checksum, decoded as pymavlink's ``MAVLink.decode``
    decodes them (same message objects, fields, header, ``_msgbuf`` and ``_crc``); None for any
    other datagram (a MAVLink 1 or signed frame, an unknown id, a bad checksum, stray bytes),
    which only pymavlink's parser may judge and count.

    Why: pymavlink's parser goes through a frame byte-run by byte-run in Python and builds
    several objects per frame; after a 20 ms sleep (an agent between control ticks) the code it
    touches runs ~7x slower than hot (ATTITUDE + LOCAL_POSITION_NED: 29 us hot, ~200 us after
    the sleep), and the agent decodes two telemetry frames every tick (``docs/performance.md``).
    This walks the frames with two checksum calls each (the frame, then ``crc_extra``) and fills
    each message in one go.  (pymavlink's parser also keeps packet counters and sequence-loss
    statistics on its ``MAVLink`` object; nothing here reads them, and this does not keep them.)"""
    messages = []
    view = memoryview(data)
    offset = 0
    size = len(data)
    while offset < size:
        if size - offset < _V2_MIN_FRAME_BYTES or data[offset] != mavlink2.PROTOCOL_MARKER_V2 or data[offset + 2] != 0:
            return None  # (incompat_flags 0: no signature, nothing pymavlink would refuse)
        payload_bytes = data[offset + 1]
        end = offset + _V2_MIN_FRAME_BYTES + payload_bytes
        if end > size:
            return None
        msgid = data[offset + 7] | data[offset + 8] << 8 | data[offset + 9] << 16
        layout = _LAYOUTS.get(msgid) or _layout(msgid)
        if layout is None:
            return None
        crc = data[end - 2] | data[end - 1] << 8
        if _mcrf4xx(layout.crc_extra, _mcrf4xx(view[offset + 1:end - 2], 0xFFFF)) != crc:
            return None
        payload = data[offset + _V2_HEADER_BYTES:end - 2]
        missing = layout.unpacker.size - payload_bytes
        if missing > 0:  # MAVLink 2 drops a payload's trailing zeros
            payload += bytes(missing)
        values = layout.unpacker.unpack_from(payload)
        msgbuf = bytearray(view[offset:end])
        header = mavlink2.MAVLink_header(msgid, 0, data[offset + 3], payload_bytes, data[offset + 4],
                                         data[offset + 5], data[offset + 6])
        if layout.wire_names is not None:  # (scalars: the values are the fields, in wire order)
            attributes = dict(zip(layout.wire_names, values))
        else:
            arguments = []
            for index, count in layout.fields:
                value = values[index]
                if count == 1 or isinstance(value, bytes):
                    arguments.append(value.rstrip(b"\x00") if isinstance(value, bytes) else value)
                else:
                    arguments.append(list(values[index:index + count]))
            attributes = dict(zip(layout.names, arguments)) if layout.names is not None else None
        if attributes is None:
            message = layout.message_class(*arguments)
            message._signed = False
            message._msgbuf, message._payload, message._crc, message._header = msgbuf, msgbuf[6:-2], crc, header
        else:  # (what the constructor would set, without running it)
            message = object.__new__(layout.message_class)
            attributes.update(layout.constants)
            attributes.update(_msgbuf=msgbuf, _payload=msgbuf[6:-2], _crc=crc, _header=header)
            message.__dict__ = attributes
        messages.append(message)
        offset = end
    return messages


class FrameDecoder:
    """MAVLink 2 (and 1) frame decoder around pymavlink's parser, with robust parsing on.
    Unknown message ids are bad frames unless ``keep_unknown_ids`` (then ``UNKNOWN_<id>``).
    With a ``signing`` key only correctly signed, fresh frames come out; the others are counted
    as rejected messages (``unsigned``, ``bad_signature``, ``replay``).  Without one, a datagram
    of well-formed unsigned MAVLink 2 frames is decoded by :func:`decode_plain_v2` (the same
    messages, about half the CPU); every other datagram goes to pymavlink's parser."""

    def __init__(self, keep_unknown_ids: bool = False, signing: SigningKey | None = None) -> None:
        self._mav = mavlink2.MAVLink(None) if signing is None else SigningMAVLink(signing)
        self._mav.robust_parsing = True
        self.keep_unknown_ids = keep_unknown_ids
        self._plain = signing is None

    def decode(self, data: bytes, stats: LinkStats) -> list:
        """Decode bytes from a stream; partial frames wait for the next call."""
        messages = []
        for msg in self._mav.parse_buffer(data) or ():
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                refusal = signature_reason(msg.reason)
                if refusal is None:
                    stats.bad(_bad_reason(msg.reason))
                else:  # a valid frame, refused for its signature
                    stats.messages_in += 1
                    stats.count(rejected(refusal))
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown) and not self.keep_unknown_ids:
                stats.bad("unknown_id")
                continue
            messages.append(msg)
            stats.messages_in += 1
            if msg.get_msgbuf()[0] == mavlink2.PROTOCOL_MARKER_V1:
                stats.mavlink1_in += 1
            name = msg.get_type()
            stats.by_type_in[name] = stats.by_type_in.get(name, 0) + 1
        return messages

    def decode_datagram(self, data: bytes, stats: LinkStats) -> list:
        """Decode one self-contained datagram (counted in ``stats``); leftovers are a truncated
        frame: counted, dropped.  An oversized datagram is counted and not parsed."""
        stats.datagrams_in += 1
        stats.bytes_in += len(data)
        if len(data) > MAX_PARSED_DATAGRAM_BYTES:
            stats.oversized += 1
            stats.datagrams_unusable += 1
            return []
        if self._plain:
            messages = decode_plain_v2(data)
            if messages:
                stats.messages_in += len(messages)
                by_type = stats.by_type_in
                for msg in messages:
                    name = msg._type
                    by_type[name] = by_type.get(name, 0) + 1
                return messages
        messages = self.decode(data, stats)
        if self._mav.buf_len() > 0:
            stats.bad("truncated")
        if not messages:
            stats.datagrams_unusable += 1
        # Reset the parser (pymavlink keeps partial frames across calls; a datagram never
        # continues in the next one).  tests/vehicle_agent/test_links.py guards these names.
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        return messages


def pack_frames(frames: Iterable[bytes], limit_bytes: int = MAX_PARSED_DATAGRAM_BYTES) -> list[list[bytes]]:
    """``frames`` grouped, in order, into as few datagrams as possible of at most ``limit_bytes``
    each (what every receiver here parses; a frame is never split): the frames of each datagram.
    MAVLink over UDP may carry several frames in a datagram (PX4 does so; pymavlink, MAVSDK and
    QGroundControl read them), and each datagram costs a system call and a wake-up at both ends."""
    groups: list[list[bytes]] = []
    pending: list[bytes] = []
    size = 0
    for frame in frames:
        if pending and size + len(frame) > limit_bytes:
            groups.append(pending)
            pending, size = [], 0
        pending.append(frame)
        size += len(frame)
    if pending:
        groups.append(pending)
    return groups


def send_frames(link: "Link", frames: Iterable[bytes]) -> None:
    """Send ``frames`` on ``link`` together, in as few datagrams as they fit (:func:`pack_frames`);
    the link counts the frames (``messages_out``) and the datagrams (``datagrams_out``)."""
    for group in pack_frames(frames):
        link.send_bytes(b"".join(group), frames=len(group))


def _bad_reason(text: str) -> str:
    for prefix, reason in _BAD_REASONS:
        if text.startswith(prefix):
            return reason
    return "payload"


class Link(Protocol):
    """What every driver offers (cflib-style: one interface, a driver per transport)."""

    endpoint: Endpoint
    stats: LinkStats

    def fileno(self) -> int: ...
    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        """Send ``data``, which holds ``frames`` MAVLink frames (counted as such)."""
    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ) -> list: ...
    def close(self) -> None: ...


class UdpLink:
    """``udpin`` (bind, reply to the latest sender of a valid frame; a live one, heard within
    ``REMOTE_HOLD_S``, keeps its place, so a stranger cannot take the link over) or ``udpout``
    (fixed destination)."""

    def __init__(self, endpoint: Endpoint, signing: SigningKey | None = None) -> None:
        if endpoint.kind not in ("udpin", "udpout"):
            raise ConnectionStringError(f"{endpoint} is not a UDP connection string")
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._decoder = FrameDecoder(signing=signing)
        #: One receive buffer for the link's life (``recvmsg`` would allocate 64 KiB a call, and
        #: once more for the call that finds the queue empty).
        self._buffer = memoryview(bytearray(MAX_DATAGRAM))
        self._into = [self._buffer]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        try:  # a deep receive queue rides out a busy receiver; FORCE needs CAP_NET_ADMIN
            self._sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RECEIVE_BUFFER_BYTES)
        except OSError:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        enable_receive_metadata(self._sock, kernel_stamps=False)
        self.kernel_stamps = False
        self._remote_heard_s = -float("inf")
        try:
            if endpoint.kind == "udpin":
                # No SO_REUSEADDR: on Linux it lets a second UDP socket bind a port in use and
                # silently take its traffic; a port in use is an error ("Address already in use").
                self._sock.bind((endpoint.host, endpoint.port))
                self.remote: tuple[str, int] | None = None
            else:
                self._sock.bind(("0.0.0.0" if endpoint.host != "127.0.0.1" else "127.0.0.1", 0))
                self.remote = (socket.gethostbyname(endpoint.host), endpoint.port)
        except socket.gaierror as error:
            self._sock.close()
            raise ConnectionStringError(f"{endpoint}: cannot resolve host {endpoint.host!r} ({error.strerror})") from None
        except OSError as error:
            self._sock.close()
            raise ConnectionStringError(f"{endpoint}: cannot open ({os.strerror(error.errno) if error.errno else error})") from None

    @property
    def local_address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def enable_kernel_stamps(self) -> bool:
        """Have the kernel stamp each datagram's arrival (SO_TIMESTAMPNS, Linux), for
        :meth:`receive`'s ``arrivals``; whether it was granted."""
        self.kernel_stamps, _ = enable_receive_metadata(self._sock, kernel_stamps=True)
        return self.kernel_stamps

    def fileno(self) -> int:
        return self._sock.fileno()

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        if self.remote is None:
            return  # udpin: nobody has spoken to us yet
        try:
            self._sock.sendto(data, self.remote)
            self.stats.messages_out += frames
            self.stats.datagrams_out += 1
        except OSError as error:
            # ECONNREFUSED (nobody listening yet), ENOBUFS, EAGAIN: count, keep going.
            if error.errno not in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN, errno.ENETUNREACH, errno.EPERM):
                raise
            self.stats.send_errors += 1

    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ,
                arrivals: list[float] | None = None) -> list:
        """The messages of the datagrams waiting on the socket (non-blocking): at most
        ``max_datagrams`` datagrams, and no more once ``budget_s`` wall seconds have passed; the
        rest stay queued for the next call.  With ``arrivals``, each message's arrival (UNIX s:
        its datagram's kernel stamp after :meth:`enable_kernel_stamps`, else the read time) is
        appended to it."""
        messages = []
        deadline_s = time.monotonic() + budget_s
        for _ in range(max_datagrams):
            try:
                size, ancillary, _, sender = self._sock.recvmsg_into(self._into, ANCILLARY_BYTES)
            except BlockingIOError:
                break
            except ConnectionRefusedError:
                continue  # an ICMP port-unreachable from an earlier send
            data = self._buffer[:size].tobytes()
            stamp_s, drops = receive_metadata(ancillary)
            if drops is not None:
                self.stats.kernel_drops = drops
            decoded = self._decoder.decode_datagram(data, self.stats)
            if decoded and self.endpoint.kind == "udpin":
                self._follow(sender)
            messages.extend(decoded)
            if arrivals is not None:
                arrivals.extend([stamp_s if stamp_s is not None else time.time()] * len(decoded))
            if time.monotonic() >= deadline_s:
                break
        return messages

    def _follow(self, sender: tuple[str, int]) -> None:
        """udpin: reply to ``sender`` from now on, unless the current remote is still live."""
        now_s = time.monotonic()
        if sender != self.remote and self.remote is not None and now_s - self._remote_heard_s <= REMOTE_HOLD_S:
            self.stats.other_senders += 1
            return
        self.remote = sender
        self._remote_heard_s = now_s

    def close(self) -> None:
        self._sock.close()


class StreamLink:
    """Common part of the byte-stream drivers (TCP, serial): one stable file descriptor number,
    an idle pipe while down, reconnection every :data:`RETRY_S`, an output queue."""

    empty_read_is_eof = True

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._clock = clock
        self._decoder = FrameDecoder(signing=signing)
        self._idle_r, self._idle_w = os.pipe()  # never written: select never wakes on it
        self._fd = os.dup(self._idle_r)
        self.connected = False
        self._out = bytearray()
        self._retry_at = 0.0
        self._try_connect()

    # drivers implement these two
    def _open(self) -> int | None:
        """Start opening; return a connected fd, or None if still in progress (or failed)."""
        raise NotImplementedError

    def _poll_open(self) -> int | None:
        """A connected fd once an in-progress open completes; None meanwhile."""
        return None

    def _hung_up(self) -> bool:
        """The device or peer is gone (POLLHUP/POLLERR on our descriptor)."""
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        return any(events & (select.POLLHUP | select.POLLERR) for _, events in poller.poll(0))

    def _adopt(self, fd: int) -> None:
        os.dup2(fd, self._fd)
        os.close(fd)
        os.set_blocking(self._fd, False)
        self.connected = True
        self.stats.connects += 1

    def _drop(self) -> None:
        if self.connected:
            self.stats.disconnects += 1
        self.connected = False
        os.dup2(self._idle_r, self._fd)
        self._out.clear()
        self._retry_at = self._clock() + RETRY_S

    def _try_connect(self) -> None:
        if self.connected:
            return
        fd = self._poll_open()
        if fd is None and self._clock() >= self._retry_at:
            self._retry_at = self._clock() + RETRY_S
            fd = self._open()
        if fd is not None:
            self._adopt(fd)

    def fileno(self) -> int:
        return self._fd

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        if not self.connected or len(self._out) + len(data) > STREAM_OUT_LIMIT_BYTES:
            self.stats.send_errors += 1
            return
        self._out += data
        self.stats.messages_out += frames
        self.stats.datagrams_out += 1
        self._flush()

    def _flush(self) -> None:
        while self._out and self.connected:
            try:
                written = os.write(self._fd, self._out)
            except BlockingIOError:
                return
            except OSError:
                self._drop()
                return
            del self._out[:written]

    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ) -> list:
        """The messages in the bytes waiting (non-blocking), at most ``max_datagrams`` reads or
        ``budget_s`` of wall time; also where a link that is down retries."""
        self._try_connect()
        if not self.connected:
            return []
        self._flush()
        messages = []
        deadline_s = time.monotonic() + budget_s
        for _ in range(max_datagrams):
            try:
                data = os.read(self._fd, MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError:  # EIO: the USB device went away; ECONNRESET
                self._drop()
                break
            if not data:  # TCP: the peer closed; a tty says 0 both when idle and when hung up
                if self.empty_read_is_eof or self._hung_up():
                    self._drop()
                break
            self.stats.bytes_in += len(data)
            messages.extend(self._decoder.decode(data, self.stats))
            if time.monotonic() >= deadline_s:
                break
        return messages

    def close(self) -> None:
        for fd in (self._fd, self._idle_r, self._idle_w):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpLink(StreamLink):
    """``tcp:HOST:PORT``: a TCP client, as ground stations connect to ArduPilot SITL's 5760."""

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        if endpoint.kind != "tcp":
            raise ConnectionStringError(f"{endpoint} is not a TCP connection string")
        try:
            self._address = (socket.gethostbyname(endpoint.host), endpoint.port)
        except OSError as error:
            raise ConnectionStringError(f"{endpoint}: cannot resolve {endpoint.host!r} ({error})") from None
        self._pending: socket.socket | None = None
        super().__init__(endpoint, clock, signing)

    def _open(self) -> int | None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # MAVLink frames are small
        code = sock.connect_ex(self._address)
        if code == 0:
            return sock.detach()
        if code in (errno.EINPROGRESS, errno.EWOULDBLOCK):
            self._pending = sock
            return None
        sock.close()
        return None

    def _poll_open(self) -> int | None:
        if self._pending is None:
            return None
        _, writable, _ = select.select([], [self._pending], [], 0.0)
        if not writable:
            return None
        sock, self._pending = self._pending, None
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
            sock.close()  # refused: retry later
            return None
        return sock.detach()

    def close(self) -> None:
        if self._pending is not None:
            self._pending.close()
        super().close()


class SerialLink(StreamLink):
    """A serial device (``/dev/ttyACM0,57600``): raw 8N1 at the given baud, non-blocking.  A
    vanished device shows as EIO/ENXIO on read (then it is reopened when it comes back)."""

    empty_read_is_eof = False

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        if endpoint.kind != "serial":
            raise ConnectionStringError(f"{endpoint} is not a serial connection string")
        self._speed = getattr(termios, f"B{endpoint.baud}", None)
        if self._speed is None:
            raise ConnectionStringError(f"{endpoint}: baud rate {endpoint.baud} is not one this system supports")
        if not os.path.exists(endpoint.device):
            raise ConnectionStringError(f"{endpoint}: no such device {endpoint.device!r}")
        self._last_error = ""
        super().__init__(endpoint, clock, signing)
        if not self.connected:
            self.close()
            raise ConnectionStringError(f"{endpoint}: cannot open {endpoint.device!r} ({self._last_error})")

    def _open(self) -> int | None:
        try:
            fd = os.open(self.endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as error:
            self._last_error = os.strerror(error.errno) if error.errno else str(error)
            return None
        try:
            attrs = termios.tcgetattr(fd)
            attrs[0] = 0  # iflag: no translation, no flow control
            attrs[1] = 0  # oflag: raw output
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # 8N1, ignore modem lines
            attrs[3] = 0  # lflag: no echo, not canonical, no signals
            attrs[4] = attrs[5] = self._speed
            attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0  # non-blocking reads say EAGAIN
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as error:
            os.close(fd)
            self._last_error = f"not a terminal: {error}"
            return None
        return fd


def open_link(text_or_endpoint: str | Endpoint, signing: SigningKey | None = None) -> UdpLink | TcpLink | SerialLink:
    """Open a link from a connection string (:func:`parse_connection`); a one-line
    :class:`ConnectionStringError` if it cannot be opened.  With ``signing``, the link decodes
    only frames signed with that key (:class:`FrameDecoder`)."""
    endpoint = text_or_endpoint if isinstance(text_or_endpoint, Endpoint) else parse_connection(text_or_endpoint)
    if endpoint.kind in ("udpin", "udpout"):
        return UdpLink(endpoint, signing)
    if endpoint.kind == "tcp":
        return TcpLink(endpoint, signing=signing)
    return SerialLink(endpoint, signing=signing)


class MavlinkEncoder:
    """Packs messages as one MAVLink 2 system/component (sequence numbers per encoder); with a
    ``signing`` key, signs every frame as link ``link_id`` (timestamps from the wall clock,
    ``vehicle_agent.signing``)."""

    def __init__(self, system_id: int, component_id: int, signing: SigningKey | None = None, link_id: int = 0) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.signed = signing is not None
        if signing is None:
            self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        else:
            self._mav = SigningMAVLink(signing, link_id, srcSystem=system_id, srcComponent=component_id)

    def pack(self, message) -> bytes:
        if self.signed:
            self._mav.stamp_now()
            return message.pack(self._mav)
        return pack_plain_v2(message, self._mav.seq, self.system_id, self.component_id) or message.pack(self._mav)


_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CHECKSUM = struct.Struct("<H")
#: Per message class without char arrays: its fields in wire order, each ``(name, array length)``
#: (0: a scalar), or for a class of scalars only an ``attrgetter`` of them in wire order.  None: a
#: class with char arrays (pymavlink packs their raw bytes, not the field).
_WIRE_FIELDS: dict[type, tuple[tuple[str, int], ...] | operator.attrgetter | None] = {}


def _wire_fields(cls: type) -> tuple[tuple[str, int], ...] | operator.attrgetter | None:
    """``_WIRE_FIELDS`` of ``cls``; for a type of scalars only, one getter of them all."""
    if "s" in cls.unpacker.format:
        return None
    if not any(cls.array_lengths):
        return operator.attrgetter(*cls.ordered_fieldnames) if len(cls.ordered_fieldnames) > 1 else \
            tuple(zip(cls.ordered_fieldnames, cls.array_lengths))
    return tuple(zip(cls.ordered_fieldnames, cls.array_lengths))


def pack_plain_v2(message, seq: int, system_id: int, component_id: int) -> bytes | None:
    """The unsigned MAVLink 2 frame pymavlink's ``message.pack`` makes, byte for byte (payload
    in wire order, trailing zeros dropped, checksum with the type's ``crc_extra``), with one
    checksum call instead of pymavlink's per-frame object building; None for a message type with
    char arrays (then pack it with pymavlink).  Unlike pymavlink it leaves ``message`` as it was
    (pymavlink stores the frame's header, payload and checksum in it)."""
    cls = type(message)
    try:
        wire = _WIRE_FIELDS[cls]
    except KeyError:
        wire = _WIRE_FIELDS[cls] = _wire_fields(cls)
    if wire is None:
        return None
    if type(wire) is operator.attrgetter:
        values = wire(message)
    else:
        values = []
        for name, length in wire:
            if length:
                values.extend(getattr(message, name)[:length])
            else:
                values.append(getattr(message, name))
    payload = cls.unpacker.pack(*values)
    payload = payload.rstrip(b"\x00") or payload[:1]  # (MAVLink 2 drops trailing zeros, keeps one byte)
    msgid = cls.id
    header = _V2_HEADER.pack(mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0, seq, system_id, component_id,
                             msgid & 0xFFFF, msgid >> 16)
    crc = _mcrf4xx(bytes([cls.crc_extra]), _mcrf4xx(header[1:] + payload, 0xFFFF))
    return header + payload + _CHECKSUM.pack(crc)
