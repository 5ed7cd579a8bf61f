"""MAVLink on the wire: the frames of a datagram, decoded to pymavlink's message objects or
forwarded as bytes, and messages packed into frames.

What goes over the wire is MAVLink 2 (pymavlink's ``v20.common`` dialect, with our own
``SWARM_STATE`` registered into it, defines the messages, their layouts and CRCs; MAVLink 1 frames
are decoded too, and counted).

Framing.  :func:`split_frames` walks one datagram exactly as pymavlink's parser does with robust
parsing on a fresh buffer: a run of bytes before the next magic byte (0xFD, 0xFE) is one bad
frame (``prefix``); a frame is as long as its header says (with the 13-byte signature when its
incompat flags say signed) and is judged whole: unknown incompat flags (``incompat_flags``), a
message id outside the dialect (``unknown_id``: its CRC cannot be checked, so random bytes would
pass as frames), a bad checksum (``crc``); the next frame starts where it ends, and bytes left
over at the end are one ``truncated`` frame.  It does so in C: the magic bytes are found with a
regular expression and the checksum by fastcrc (pymavlink's own checksum where fastcrc is not
installed), not byte by byte in Python as pymavlink's parser does (20-35 us a datagram of noise
there; see docs/reliability.md).  The same bytes give the same frames and the same bad frames by
reason (``tests/vehicle_agent/test_mavlink_codec.py`` checks it against pymavlink's parser).

Decoding.  :class:`FrameDecoder` turns each frame into the message object pymavlink's decoder
makes: an unsigned MAVLink 2 frame by a lean path that fills the object in one go
(:func:`decode_plain_v2`), every other frame (MAVLink 1, signed, or any frame on a signing
decoder, which verifies signatures) by pymavlink's ``MAVLink.decode``.  A relay that forwards
frames without reading them takes them as :class:`Frame` bytes (:meth:`FrameDecoder.split`),
counted the same way.  A datagram longer than ``MAX_PARSED_DATAGRAM_BYTES`` is counted
``oversized`` and dropped unparsed.  Byte streams (TCP, serial) go through pymavlink's parser
(:meth:`FrameDecoder.decode`), which keeps partial frames across reads.

Encoding.  :class:`MavlinkEncoder` packs as one system and component; unsigned MAVLink 2 frames
by a lean path that gives pymavlink's bytes (:func:`pack_plain_v2`), signed ones by pymavlink.
"""

from __future__ import annotations

import operator
import re
import struct
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

from vehicle_agent.links.stats import LinkStats, rejected
from vehicle_agent.signing import SigningKey, SigningMAVLink, signature_reason

#: Longest datagram parsed: 7 maximal MAVLink 2 frames, more than an MTU.  Longer ones are
#: counted ``oversized`` and dropped unparsed (parsing 64 KiB of noise took pymavlink ~15 ms).
MAX_PARSED_DATAGRAM_BYTES = 2048
#: pymavlink's bad-data reasons (by prefix) -> our bad-frame reasons.
_BAD_REASONS = (("Bad prefix", "prefix"), ("invalid MAVLink prefix", "prefix"), ("invalid MAVLink CRC", "crc"),
                ("invalid incompat_flags", "incompat_flags"), ("invalid MAVLink message length", "length"))
_MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1  # 0xFE
_MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2  # 0xFD
_MAGIC = re.compile(bytes((ord("["), _MAGIC_V2, _MAGIC_V1, ord("]"))))
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_SIGNATURE_BYTES = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_V1_HEADER_BYTES = mavlink2.HEADER_LEN_V1  # with the magic byte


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


class Frame(NamedTuple):
    """One valid frame of a datagram: its bytes (header to checksum, and the signature if
    signed), message id, sender and type name, and whether it is MAVLink 1."""

    data: bytes
    msgid: int
    sysid: int
    compid: int
    msg_type: str
    mavlink1: bool


#: What :func:`split_frames` says of a valid frame: MAVLink 2 unsigned, MAVLink 2 signed,
#: MAVLink 1, or a message id outside the dialect (only when unknown ids are kept).
PLAIN_V2, SIGNED_V2, V1, UNKNOWN = range(4)


def split_frames(data: bytes, stats: LinkStats, keep_unknown_ids: bool = False) -> list[tuple]:
    """The frames of one datagram as pymavlink's robust parser finds them (module docstring):
    ``(start, end, kind, layout)`` for each whole frame with a known id and a valid checksum
    (``kind`` one of ``PLAIN_V2``, ``SIGNED_V2``, ``V1``, or ``UNKNOWN`` with ``layout`` None for
    an unknown id when ``keep_unknown_ids``), ``end`` exclusive.  Every other byte run is
    counted in ``stats`` as one bad frame, by reason.  Signatures are not checked here."""
    frames = []
    size = len(data)
    offset = 0
    search = _MAGIC.search
    view = None
    while offset < size:
        magic = data[offset]
        if magic != _MAGIC_V2 and magic != _MAGIC_V1:
            found = search(data, offset + 1)
            offset = found.start() if found is not None else size
            stats.bad("prefix")
            continue
        if size - offset < 3:
            stats.bad("truncated")
            break
        if magic == _MAGIC_V2:
            flags = data[offset + 2]
            signature_bytes = _SIGNATURE_BYTES if flags & _SIGNED else 0
            end = offset + _V2_MIN_FRAME_BYTES + data[offset + 1] + signature_bytes
        else:
            flags = signature_bytes = 0
            end = offset + _V1_HEADER_BYTES + 2 + data[offset + 1]
        if end > size:
            stats.bad("truncated")
            break
        if flags & ~_SIGNED:
            stats.bad("incompat_flags")
            offset = end
            continue
        msgid = (data[offset + 7] | data[offset + 8] << 8 | data[offset + 9] << 16) if magic == _MAGIC_V2 \
            else data[offset + 5]
        layout = _LAYOUTS.get(msgid) or _layout(msgid)
        if layout is None:
            if keep_unknown_ids:
                frames.append((offset, end, UNKNOWN, None))
            else:
                stats.bad("unknown_id")
            offset = end
            continue
        crc_at = end - signature_bytes - _V2_CHECKSUM_BYTES
        if view is None:
            view = memoryview(data)
        if _mcrf4xx(layout.crc_extra, _mcrf4xx(view[offset + 1:crc_at], 0xFFFF)) != (data[crc_at] | data[crc_at + 1] << 8):
            stats.bad("crc")
            offset = end
            continue
        frames.append((offset, end, V1 if magic == _MAGIC_V1 else SIGNED_V2 if signature_bytes else PLAIN_V2, layout))
        offset = end
    return frames


def decode_plain_v2(data: bytes) -> list | None:
    """The messages of a datagram made only of unsigned MAVLink 2 frames of message ids in the
    dialect, each whole and with a valid checksum, decoded as pymavlink's ``MAVLink.decode``
    decodes them (same message objects, fields, header, ``_msgbuf`` and ``_crc``); None for any
    other datagram (a MAVLink 1 or signed frame, an unknown id, a bad checksum, stray bytes).

    Why: pymavlink's parser goes through a frame byte-run by byte-run in Python and builds
    several objects per frame; after a 20 ms sleep (an agent between control ticks) the code it
    touches runs ~7x slower than hot (ATTITUDE + LOCAL_POSITION_NED: 29 us hot, ~200 us after
    the sleep), and the agent decodes two telemetry frames every tick (``docs/performance.md``).
    (pymavlink's parser also keeps packet counters and sequence-loss statistics on its
    ``MAVLink`` object; nothing here reads them, and this does not keep them.)"""
    spans = split_frames(data, LinkStats())
    if not spans or any(kind != PLAIN_V2 for _, _, kind, _ in spans) or spans[-1][1] != len(data) or \
            sum(end - start for start, end, _, _ in spans) != len(data):
        return None
    view = memoryview(data)
    return [_plain_v2_message(data, view, start, end, layout) for start, end, _, layout in spans]


def _plain_v2_message(data: bytes, view: memoryview, offset: int, end: int, layout: _PayloadLayout):
    """The message object of the unsigned MAVLink 2 frame ``data[offset:end]``, whose checksum
    :func:`split_frames` has checked, as pymavlink's decoder builds it."""
    payload_bytes = data[offset + 1]
    crc = data[end - 2] | data[end - 1] << 8
    payload = data[offset + _V2_HEADER_BYTES:end - 2]
    missing = layout.unpacker.size - payload_bytes
    if missing > 0:  # MAVLink 2 drops a payload's trailing zeros
        payload += bytes(missing)
    values = layout.unpacker.unpack_from(payload)
    msgbuf = bytearray(view[offset:end])
    header = mavlink2.MAVLink_header(layout.message_class.id, 0, data[offset + 3], payload_bytes, data[offset + 4],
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
        return message
    message = object.__new__(layout.message_class)  # (what the constructor would set, without running it)
    attributes.update(layout.constants)
    attributes.update(_msgbuf=msgbuf, _payload=msgbuf[6:-2], _crc=crc, _header=header)
    message.__dict__ = attributes
    return message


class FrameDecoder:
    """MAVLink 2 (and 1) frames of datagrams (:func:`split_frames`) decoded to pymavlink's message
    objects, or of a byte stream by pymavlink's parser (robust parsing on).  Unknown message ids
    are bad frames unless ``keep_unknown_ids`` (then ``UNKNOWN_<id>``).  With a ``signing`` key
    only correctly signed, fresh frames come out; the others are counted as rejected messages
    (``unsigned``, ``bad_signature``, ``replay``)."""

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
                _count_refusal(msg.reason, stats)
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown) and not self.keep_unknown_ids:
                stats.bad("unknown_id")
                continue
            self._count(msg, stats)
            messages.append(msg)
        return messages

    @staticmethod
    def _count(msg, stats: LinkStats) -> None:
        stats.messages_in += 1
        if msg.get_msgbuf()[0] == _MAGIC_V1:
            stats.mavlink1_in += 1
        name = msg.get_type()
        stats.by_type_in[name] = stats.by_type_in.get(name, 0) + 1

    def _spans(self, data: bytes, stats: LinkStats) -> list[tuple] | None:
        """A datagram counted in ``stats`` and split into frames; None if oversized."""
        stats.datagrams_in += 1
        stats.bytes_in += len(data)
        if len(data) > MAX_PARSED_DATAGRAM_BYTES:
            stats.oversized += 1
            stats.datagrams_unusable += 1
            return None
        return split_frames(data, stats, self.keep_unknown_ids)

    def decode_datagram(self, data: bytes, stats: LinkStats) -> list:
        """The messages of one self-contained datagram (counted in ``stats``): bytes that are not
        a valid frame, and a frame cut short at the end, are counted by reason and dropped; an
        oversized datagram is counted and not parsed."""
        spans = self._spans(data, stats)
        if spans is None:
            return []
        messages = []
        view = memoryview(data)
        for start, end, kind, layout in spans:
            if kind == PLAIN_V2 and self._plain:
                msg = _plain_v2_message(data, view, start, end, layout)
            else:
                try:
                    msg = self._mav.decode(bytearray(view[start:end]))
                except mavlink2.MAVError as error:
                    _count_refusal(error.message, stats)
                    continue
            self._count(msg, stats)
            messages.append(msg)
        if not messages:
            stats.datagrams_unusable += 1
        return messages

    def split(self, data: bytes, stats: LinkStats) -> list[Frame]:
        """The valid frames of one datagram as bytes, counted in ``stats`` as
        :meth:`decode_datagram` counts them, without decoding their payloads or checking
        signatures (what a relay forwards unread)."""
        spans = self._spans(data, stats)
        if not spans:
            if spans is not None:
                stats.datagrams_unusable += 1
            return []
        frames = []
        whole = len(spans) == 1 and spans[0][1] - spans[0][0] == len(data)
        by_type = stats.by_type_in
        for start, end, kind, layout in spans:
            if kind == UNKNOWN:
                msgid = data[start + 5] if data[start] == _MAGIC_V1 else \
                    data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16
                name = f"UNKNOWN_{msgid}"
            else:
                msgid, name = layout.message_class.id, layout.message_class.msgname
            v1 = kind == V1 or data[start] == _MAGIC_V1
            sysid, compid = (data[start + 3], data[start + 4]) if v1 else (data[start + 5], data[start + 6])
            frames.append(Frame(data if whole else data[start:end], msgid, sysid, compid, name, v1))
            stats.messages_in += 1
            if v1:
                stats.mavlink1_in += 1
            by_type[name] = by_type.get(name, 0) + 1
        return frames

    def decode_frame(self, frame: Frame):
        """The message object of one frame :meth:`split` gave (pymavlink's decoder for all but
        unsigned MAVLink 2); None if it does not decode."""
        data = frame.data
        if not frame.mavlink1 and not data[2] & _SIGNED and self._plain:
            layout = _LAYOUTS.get(frame.msgid) or _layout(frame.msgid)
            if layout is not None:
                return _plain_v2_message(data, memoryview(data), 0, len(data), layout)
        try:
            return self._mav.decode(bytearray(data))
        except mavlink2.MAVError:
            return None


def _count_refusal(reason_text: str, stats: LinkStats) -> None:
    """Count what pymavlink refused with ``reason_text``: a valid frame refused for its signature
    (a message, ``rejected``), or bytes that are not a frame (a bad frame, by reason)."""
    refusal = signature_reason(reason_text)
    if refusal is None:
        stats.bad(bad_reason(reason_text))
    else:
        stats.messages_in += 1
        stats.count(rejected(refusal))


def bad_reason(text: str) -> str:
    """Our bad-frame reason for one of pymavlink's bad-data reasons (``payload`` for the rest)."""
    for prefix, reason in _BAD_REASONS:
        if text.startswith(prefix):
            return reason
    return "payload"



class MavlinkEncoder:
    """Packs messages as one MAVLink 2 system/component; with a ``signing`` key, signs every
    frame as link ``link_id`` (timestamps from ``wall_clock``, UNIX s, ``vehicle_agent.signing``).

    Each frame packed takes the encoder's next sequence number (0, 1, ... 255, 0, ...), as
    pymavlink's ``MAVLink.send`` numbers what it sends: ground stations count a link's loss from
    the gaps (pymavlink's ``mav_loss``, which MAVProxy and MAVExplorer show, and QGroundControl's
    link quality).  So one encoder serves one sender on one link, and a frame packed is a frame
    sent."""

    def __init__(self, system_id: int, component_id: int, signing: SigningKey | None = None, link_id: int = 0,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.system_id = system_id
        self.component_id = component_id
        self.signed = signing is not None
        if signing is None:
            self._mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        else:
            self._mav = SigningMAVLink(signing, link_id, srcSystem=system_id, srcComponent=component_id,
                                       wall_clock=wall_clock)

    def pack(self, message) -> bytes:
        """The frame of ``message``, with the next sequence number."""
        mav = self._mav
        if self.signed:
            mav.stamp_now()
            frame = message.pack(mav)
        else:
            frame = pack_plain_v2(message, mav.seq, self.system_id, self.component_id) or message.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return frame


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
